"""Immutable version URLs, the 307 to them where a front serves them, and freshness of an area in one request."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest

from nmp.contract.api import MAX_HEADS_TILES, heads_path, tile_path, version_path
from nmp.contract.geometry import TileKey
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import ZarrTileStore
from tests.support.store_suite import CONFIG, KEY, MAP, tile_bytes

IDENTITY = {"Accept-Encoding": "identity"}


async def _client(store: ZarrTileStore, **settings: object) -> AsyncIterator[httpx.AsyncClient]:
    app = create_app(ServerSettings(backend="memory", auth=False, **settings), store=store)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as c:
        yield c


@pytest.fixture(params=[False, True], ids=["embedded", "front"])
async def setup(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[tuple[httpx.AsyncClient, bool]]:
    with ZarrTileStore(tmp_path / "store", front=request.param) as store:
        store.create_map(MAP, CONFIG)
        for i, key in enumerate([KEY, TileKey(0, 0), TileKey(1, 0)]):
            store.put(MAP, key, tile_bytes(i + 1), if_none_match=True)
        async for c in _client(store):
            yield c, request.param


async def test_a_version_url_serves_its_bytes_for_good(setup: tuple[httpx.AsyncClient, bool]) -> None:
    client, _ = setup
    etag = (await client.head(tile_path(MAP, KEY), headers=IDENTITY)).headers["ETag"]
    r = await client.get(version_path(MAP, KEY, etag))
    assert r.status_code == 200 and r.content == tile_bytes(1)
    assert r.headers["ETag"] == etag and "immutable" in r.headers["Cache-Control"]
    async with client.stream("GET", version_path(MAP, KEY, etag, zstd=True)) as z:
        raw = b"".join([part async for part in z.aiter_raw()])
    assert z.headers["Content-Encoding"] == "zstd" and z.headers["ETag"] == etag[:-1] + '-zstd"'
    import zstandard

    assert zstandard.ZstdDecompressor().decompress(raw) == tile_bytes(1)
    assert (await client.get(version_path(MAP, KEY, etag), headers={"If-None-Match": etag})).status_code == 304
    head = await client.head(version_path(MAP, KEY, etag))  # what a plain HTTP client asks first
    assert head.status_code == 200 and head.content == b"" and head.headers["ETag"] == etag
    assert int(head.headers["Content-Length"]) == len(tile_bytes(1))
    missing = await client.get(version_path(MAP, KEY, '"9-0123456789abcdef"'))
    assert missing.status_code == 404 and missing.json()["error"] == "not_found"
    bad = await client.get(tile_path(MAP, KEY) + "/versions/..%2F..%2Fetc")
    assert bad.status_code == 404


async def test_a_tile_get_redirects_to_its_version_only_where_a_front_serves_it(
    setup: tuple[httpx.AsyncClient, bool],
) -> None:
    client, front = setup
    for coding, zstd in (("identity", False), ("zstd", True)):
        for method in ("GET", "HEAD"):
            r = await client.request(method, tile_path(MAP, KEY), headers={"Accept-Encoding": coding})
            if not front:  # the embedded default keeps serving bytes
                assert r.status_code == 200
                continue
            assert r.status_code == 307, r.text
            etag = r.headers["ETag"].removesuffix('-zstd"') + '"' if zstd else r.headers["ETag"]
            assert r.headers["Location"] == version_path(MAP, KEY, etag, zstd=zstd)
            followed = await client.get(r.headers["Location"], headers={"Accept-Encoding": coding})
            assert followed.status_code == 200
    r = await client.get(tile_path(MAP, KEY), headers={"If-None-Match": "*", **IDENTITY})
    assert r.status_code == 304  # a revalidation is answered, not redirected
    assert (await client.get(tile_path(MAP, TileKey(5, 5)), headers=IDENTITY)).status_code == 404


async def test_heads_of_an_area_in_one_request(setup: tuple[httpx.AsyncClient, bool]) -> None:
    client, _ = setup
    size = CONFIG.tile_cells * CONFIG.resolution_m
    r = await client.get(heads_path(MAP), params={"bbox": f"0,0,{2 * size - 1},{size - 1}"})
    assert r.status_code == 200, r.text
    tiles = r.json()["tiles"]
    assert [(t["tx"], t["ty"]) for t in tiles] == [(0, 0), (1, 0)]
    for t, value in zip(tiles, (2, 3)):
        got = await client.get(t["url"])
        assert got.content == tile_bytes(value) and got.headers["ETag"] == t["etag"]
    listed = [{"tx": KEY.tx, "ty": KEY.ty}, {"tx": 7, "ty": 7}, {"tx": 0, "ty": 0}]
    r = await client.post(heads_path(MAP), json={"tiles": listed})
    assert r.status_code == 200, r.text
    assert sorted((t["tx"], t["ty"]) for t in r.json()["tiles"]) == [(KEY.tx, KEY.ty), (0, 0)]  # (7, 7): empty
    far = [{"tx": -4000, "ty": -4000}, {"tx": 4000, "ty": 4000}, {"tx": KEY.tx, "ty": KEY.ty}]
    r = await client.post(heads_path(MAP), json={"tiles": far})
    assert [(t["tx"], t["ty"]) for t in r.json()["tiles"]] == [(KEY.tx, KEY.ty)]


async def test_heads_requests_are_bounded(setup: tuple[httpx.AsyncClient, bool]) -> None:
    client, _ = setup
    size = CONFIG.tile_cells * CONFIG.resolution_m
    r = await client.get(heads_path(MAP), params={"bbox": f"0,0,{40 * size},{40 * size}"})
    assert r.status_code == 400 and str(MAX_HEADS_TILES) in r.json()["detail"]
    too_many = [{"tx": i % 64, "ty": i // 64} for i in range(MAX_HEADS_TILES + 1)]
    r = await client.post(heads_path(MAP), json={"tiles": too_many})
    assert r.status_code in (413, 422)
    r = await client.post(heads_path(MAP), json={"tiles": [{"tx": 1 << 20, "ty": 0}]})
    assert 400 <= r.status_code < 500 and r.json()["detail"]
    r = await client.get(heads_path(MAP), params={"bbox": "0,0,nan,1"})
    assert r.status_code == 400
    r = await client.get(heads_path("no-such-map"), params={"bbox": "0,0,1,1"})
    assert r.status_code == 404


async def test_the_front_authorization_answers_per_token(tmp_path: Path) -> None:
    with ZarrTileStore(tmp_path / "store") as store:
        async for client in _client(store):
            assert (await client.get("/v1/front/authorize")).status_code == 204
        app = create_app(ServerSettings(backend="memory", auth=True, auth_dir=tmp_path / "auth"), store=store)
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as c:
            assert (await c.get("/v1/front/authorize")).status_code == 401
            assert (await c.get(heads_path(MAP), params={"bbox": "0,0,1,1"})).status_code == 401
