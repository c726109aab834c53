"""Freshness in one request per area: the cache revalidates its tiles with one ``…/heads`` request and
fetches only the changed ones, each from its immutable version URL, checked against its SHA-256."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from nmp.client.cache import TileCache
from nmp.client.errors import ServerUnavailable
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
