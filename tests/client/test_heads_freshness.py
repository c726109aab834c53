"""Freshness in one request per area: the cache revalidates its tiles with one ``…/heads`` request and
fetches only the changed ones, each from its immutable version URL, checked against its SHA-256."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from starlette.responses import JSONResponse

from nmp.client.cache import TileCache
from nmp.client.errors import RequestRejected, ServerUnavailable
from nmp.client.tiles import TileClient, TileWrite
from nmp.contract import api, wire
from nmp.contract.geometry import TileKey
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import ZarrTileStore

from .conftest import TINY_GRID

KEYS = [TileKey(tx, ty) for ty in range(2) for tx in range(3)]


def tile(value: float) -> np.ndarray:
    return np.full(TINY_GRID.tile_shape, value, np.float32)


@pytest.fixture(params=[False, True], ids=["embedded", "front-urls"])
async def client(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[TileClient]:
    with ZarrTileStore(tmp_path / "store", front=request.param) as store:
        app = create_app(ServerSettings(backend="memory", auth=False), store=store)
        requests: list[str] = []

        async def log(req: httpx.Request) -> None:
            requests.append(f"{req.method} {req.url.path}")

        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(
            transport=transport, base_url="http://nmp.test", event_hooks={"request": [log]}
        ) as http:
            c = TileClient(http, "m", TINY_GRID, freshness="heads")
            c.requests = requests  # type: ignore[attr-defined]
            await c.ensure_map()
            yield c


async def test_one_request_revalidates_the_area_and_only_changed_tiles_travel(client: TileClient) -> None:
    await client.write([TileWrite(k, tile(i), None) for i, k in enumerate(KEYS[:4])])
    cache = TileCache(client)
    await cache.ensure(KEYS)
    assert [cache.get(k).etag is not None for k in KEYS] == [True] * 4 + [False] * 2
    for i, k in enumerate(KEYS[:4]):
        assert (cache.get(k).view == i).all()
    etag1 = cache.get(KEYS[1]).etag
    await client.write([TileWrite(KEYS[1], tile(9), etag1)])  # another vehicle's update
    client.requests.clear()  # type: ignore[attr-defined]
    assert cache.revalidate() == 6
    await cache.ensure(KEYS)
    changed = api.version_path("m", KEYS[1], cache.get(KEYS[1]).etag)
    assert client.requests == ["POST /v1/maps/m/heads", f"GET {changed}"]  # type: ignore[attr-defined]
    assert (cache.get(KEYS[1]).view == 9).all() and cache.get(KEYS[1]).etag != etag1
    assert client.traffic.tiles_not_modified == 3


async def test_the_per_tile_get_still_works_with_or_without_a_front(client: TileClient) -> None:
    await client.write([TileWrite(KEYS[0], tile(3), None)])
    data, etag = await client.get_bytes(KEYS[0])
    assert data == wire.encode_tile(tile(3)) and etag.startswith('"1-')
    client.freshness = "batch"
    fetched = await client.fetch(KEYS[:1], {})
    assert (fetched[KEYS[0]].tile == 3).all()


async def test_a_version_whose_bytes_do_not_hash_right_is_not_used() -> None:
    good = wire.encode_tile(tile(1))
    entry = api.TileHeadEntry(tx=0, ty=0, etag='"1-0"', sha256="0" * 64, url="/v1/x", url_zstd="/v1/x.zst")

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == api.heads_path("m"):
            return httpx.Response(200, content=api.TileHeads(map_id="m", tiles=[entry]).model_dump_json())
        return httpx.Response(200, content=good)

    async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://t") as http:
        c = TileClient(http, "m", TINY_GRID, freshness="heads", token="secret")
        with pytest.raises(ServerUnavailable, match="SHA-256"):
            await c.fetch([TileKey(0, 0)])


async def test_a_foreign_version_url_gets_no_token() -> None:
    data = wire.encode_tile(tile(2))
    import hashlib

    url = "https://bucket.example/v?X-Amz-Signature=abc"
    entry = api.TileHeadEntry(tx=0, ty=0, etag='"1-0"', sha256=hashlib.sha256(data).hexdigest(), url=url, url_zstd=url)
    seen: dict[str, str | None] = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen[request.url.host] = request.headers.get("Authorization")
        if request.url.path == api.heads_path("m"):
            return httpx.Response(200, content=api.TileHeads(map_id="m", tiles=[entry]).model_dump_json())
        return httpx.Response(200, content=data)

    async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://t") as http:
        c = TileClient(http, "m", TINY_GRID, freshness="heads", token="secret")
        got = await c.fetch([TileKey(0, 0)])
    assert (got[TileKey(0, 0)].tile == 2).all()
    assert seen == {"t": "Bearer secret", "bucket.example": None}


async def test_a_server_without_the_heads_request_is_read_by_batch(tmp_path: Path) -> None:
    """An older server answers the heads request 404 (no such route): the client turns to batch reads for good."""
    with ZarrTileStore(tmp_path / "store") as store:
        app = create_app(ServerSettings(backend="memory", auth=False), store=store)
        paths: list[str] = []

        async def older_server(scope, receive, send) -> None:  # today's app less its heads route
            if scope["type"] == "http" and scope["path"].endswith("/heads"):
                await JSONResponse({"error": "not_found", "detail": "Not Found"}, 404)(scope, receive, send)
            else:
                await app(scope, receive, send)

        async def log(req: httpx.Request) -> None:
            paths.append(req.url.path)

        transport = httpx.ASGITransport(app=older_server)
        async with httpx.AsyncClient(
            transport=transport, base_url="http://old", event_hooks={"request": [log]}
        ) as http:
            c = TileClient(http, "m", TINY_GRID, freshness="heads")
            await c.ensure_map()
            await c.write([TileWrite(KEYS[0], tile(4), None)])
            paths.clear()
            got = await c.fetch(KEYS[:2])
            assert (got[KEYS[0]].tile == 4).all() and got[KEYS[1]].etag is None
            assert c.freshness == "batch"
            again = await c.fetch(KEYS[:2], {KEYS[0]: got[KEYS[0]].etag})
            assert again[KEYS[0]].not_modified
    read = api.batch_read_path("m")
    assert paths == [api.heads_path("m"), read, read]  # asked once, then batch reads only


async def test_a_missing_map_is_not_taken_for_an_older_server() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(404, json={"error": "map_not_found", "detail": "map 'm' does not exist"})

    async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://t") as http:
        c = TileClient(http, "m", TINY_GRID, freshness="heads")
        with pytest.raises(RequestRejected) as caught:
            await c.fetch([TileKey(0, 0)])
    assert caught.value.status == 404 and c.freshness == "heads"


async def test_a_version_dropped_after_the_heads_answer_is_read_by_batch() -> None:
    """Newer writes can push the named version out of the kept history before its GET: 404, then the batch read."""
    import hashlib

    old, new = wire.encode_tile(tile(1)), wire.encode_tile(tile(5))
    entry = api.TileHeadEntry(
        tx=0, ty=0, etag='"1-0"', sha256=hashlib.sha256(old).hexdigest(), url="/v1/gone", url_zstd="/v1/gone.zst"
    )
    item = api.BatchReadItem(tx=0, ty=0, status=200, etag='"9-1"').model_dump()

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == api.heads_path("m"):
            return httpx.Response(200, content=api.TileHeads(map_id="m", tiles=[entry]).model_dump_json())
        if request.url.path == api.batch_read_path("m"):
            return httpx.Response(200, content=wire.encode_batch([item], [new]))
        return httpx.Response(404, json={"error": "not_found", "detail": "version is not kept"})

    async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://t") as http:
        c = TileClient(http, "m", TINY_GRID, freshness="heads")
        got = await c.fetch([TileKey(0, 0)])
    assert got[TileKey(0, 0)].etag == '"9-1"' and (got[TileKey(0, 0)].tile == 5).all()
    assert c.freshness == "heads"  # the server has the heads request: it stays the way
