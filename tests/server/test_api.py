"""The REST contract through the ASGI app (no sockets): status codes, headers, JSON errors, batches."""

from __future__ import annotations

import hashlib
from collections.abc import AsyncIterator

import httpx
import numpy as np
import pytest
import zstandard

from nmp.contract.api import (
    BATCH_MEDIA_TYPE,
    IDEMPOTENCY_HEADER,
    TILE_MEDIA_TYPE,
    WRITER_HEADER,
    BatchReadItem,
    BatchWriteResponse,
    CommitLog,
    ErrorBody,
    MapInfo,
    MapList,
    TileListing,
    batch_read_path,
    batch_write_path,
    commits_path,
    map_path,
    tile_path,
    tiles_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import compress, decode_batch, encode_batch
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore
from tests.support.auth import auth_settings, bearer
from tests.support.store_suite import CONFIG, MAP, tile_bytes

KEY = TileKey(-2, 3)
URL = tile_path(MAP, KEY)
IDENTITY = {"Accept-Encoding": "identity"}

SMALL_LIMIT = 64 * 1024  # bytes; a C=4, T=16 tile is 2 KiB


@pytest.fixture
def api_store() -> MemoryTileStore:
    store = MemoryTileStore()
    store.create_map(MAP, CONFIG)
    return store


async def _as_our_clients_do(request: httpx.Request) -> None:
    # Writes need a Content-Type (a browser's form post has none): our clients always send one, and
    # these tests send bare bytes.  Refusing the missing one is tested in test_auth.py.
    if request.method in ("PUT", "POST") and "content-type" not in request.headers:
        request.headers["Content-Type"] = TILE_MEDIA_TYPE


@pytest.fixture
async def client(api_store: MemoryTileStore, tmp_path) -> AsyncIterator[httpx.AsyncClient]:
    """The app over an in-memory store, reached through httpx's ASGI transport (no sockets), with a write token."""
    settings = ServerSettings(
        backend="memory", max_body_bytes=SMALL_LIMIT, max_batch_tiles=16, **auth_settings(tmp_path / "revoked.json")
    )
    transport = httpx.ASGITransport(app=create_app(settings, store=api_store))
    async with httpx.AsyncClient(
        transport=transport,
        base_url="http://nmp.test",
        headers=bearer("anonymous", "write"),
        event_hooks={"request": [_as_our_clients_do]},
    ) as client:
        yield client


def error(r: httpx.Response, status: int, code: str | None = None) -> ErrorBody:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body = ErrorBody.model_validate(r.json())
    if code is not None:
        assert body.error == code
    assert body.detail
    return body


async def create(client: httpx.AsyncClient, value: float = 1.0, url: str = URL) -> str:
    r = await client.put(url, content=tile_bytes(value), headers={"If-None-Match": "*"})
    assert r.status_code == 201, r.text
    return r.headers["ETag"]


# -- maps ----------------------------------------------------------------------------------------


async def test_create_map_is_idempotent_and_conflicts_on_other_config(client: httpx.AsyncClient) -> None:
    config = {"resolution_m": 0.6, "tile_cells": 32, "channels": 8}
    r = await client.put(map_path("berlin-se"), json=config)
    assert r.status_code == 201 and r.headers["Location"] == map_path("berlin-se")
    assert MapInfo.model_validate(r.json()).config.tile_cells == 32
    r = await client.put(map_path("berlin-se"), json=config)
    assert r.status_code == 200
    error(await client.put(map_path("berlin-se"), json={**config, "channels": 16}), 409, "map_config_conflict")
    assert (await client.get(map_path("berlin-se"))).json()["config"]["channels"] == 8


async def test_map_ids_and_bodies_are_validated(client: httpx.AsyncClient) -> None:
    error(await client.put(map_path("Berlin!"), json={}), 422, "invalid_request")
    error(await client.put(map_path("ok"), json={"tile_cells": 2}), 422)
    error(await client.put(map_path("ok"), json={"bogus": 1}), 422)
    error(await client.get(map_path("missing")), 404, "map_not_found")


async def test_list_maps_with_stats(client: httpx.AsyncClient) -> None:
    await create(client)
    maps = MapList.model_validate((await client.get("/v1/maps")).json()).maps
    assert [(m.map_id, m.tiles, m.bytes, m.commits) for m in maps] == [(MAP, 1, CONFIG.grid().tile_nbytes, 1)]


# -- single-tile reads ---------------------------------------------------------------------------


async def test_get_never_written_tile_is_404_json(client: httpx.AsyncClient) -> None:
    error(await client.get(URL), 404, "tile_not_found")
    error(await client.get(tile_path("missing", KEY)), 404, "map_not_found")


async def test_get_returns_bytes_and_strong_etag(client: httpx.AsyncClient) -> None:
    etag = await create(client, 2.0)
    r = await client.get(URL, headers=IDENTITY)
    assert r.status_code == 200 and r.content == tile_bytes(2.0)
    assert r.headers["ETag"] == etag and not etag.startswith("W/")
    assert r.headers["content-type"] == TILE_MEDIA_TYPE
    assert "content-encoding" not in r.headers and r.headers["Vary"] == "Accept-Encoding"


async def test_get_offers_zstd_with_its_own_etag(client: httpx.AsyncClient) -> None:
    etag = await create(client, 3.0)
    r = await client.get(URL, headers={"Accept-Encoding": "zstd"})  # httpx decodes zstd transparently
    assert r.headers["Content-Encoding"] == "zstd" and r.content == tile_bytes(3.0)
    zstd_etag = r.headers["ETag"]
    assert zstd_etag != etag and zstd_etag.endswith('-zstd"')  # RFC 9110 §8.8.3: distinct representations
    # either representation's tag validates the same version
    assert (await client.get(URL, headers={"If-None-Match": zstd_etag, **IDENTITY})).status_code == 304
    assert (await client.get(URL, headers={"If-None-Match": etag, "Accept-Encoding": "zstd"})).status_code == 304
    r = await client.put(URL, content=tile_bytes(4.0), headers={"If-Match": zstd_etag})
    assert r.status_code == 200
    for refused in ("zstd;q=0", "gzip, deflate", ""):
        r = await client.get(URL, headers={"Accept-Encoding": refused})
        assert "content-encoding" not in r.headers and r.content == tile_bytes(4.0)
    assert (await client.get(URL, headers={"Accept-Encoding": "gzip;q=0.5, *"})).headers["Content-Encoding"] == "zstd"


async def test_if_none_match_gives_304(client: httpx.AsyncClient) -> None:
    etag = await create(client)
    for value in (etag, f"W/{etag}", f'"nope", {etag}', "*"):
        r = await client.get(URL, headers={"If-None-Match": value, **IDENTITY})
        assert r.status_code == 304 and r.content == b"" and r.headers["ETag"] == etag, value
    r = await client.get(URL, headers={"If-None-Match": '"1-0000000000000000"', **IDENTITY})
    assert r.status_code == 200 and r.content == tile_bytes(1.0)


async def test_get_with_failing_if_match_is_412(client: httpx.AsyncClient) -> None:
    etag = await create(client)
    assert (await client.get(URL, headers={"If-Match": etag, **IDENTITY})).status_code == 200
    body = error(await client.get(URL, headers={"If-Match": '"9-ffff"', **IDENTITY}), 412, "precondition_failed")
    assert body.etag == etag


async def test_head_is_get_without_body(client: httpx.AsyncClient) -> None:
    etag = await create(client)
    r = await client.head(URL, headers=IDENTITY)
    assert r.status_code == 200 and r.content == b"" and r.headers["ETag"] == etag
    assert int(r.headers["content-length"]) == CONFIG.grid().tile_nbytes
    assert (await client.head(URL, headers={"If-None-Match": etag})).status_code == 304
    assert (await client.head(tile_path(MAP, TileKey(0, 0)))).status_code == 404


# -- single-tile writes --------------------------------------------------------------------------


async def test_conditional_writes(client: httpx.AsyncClient) -> None:
    r = await client.put(URL, content=tile_bytes(1))
    assert error(r, 428, "precondition_required")
    r = await client.put(URL, content=tile_bytes(1), headers={"If-Match": "*"})
    assert error(r, 412).etag is None
    v1 = await create(client)
    body = error(await client.put(URL, content=tile_bytes(2), headers={"If-None-Match": "*"}), 412)
    assert body.etag == v1
    r = await client.put(URL, content=tile_bytes(2), headers={"If-Match": v1})
    assert r.status_code == 200 and r.json()["status"] == 200
    v2 = r.headers["ETag"]
    assert v2 != v1 and r.json()["etag"] == v2
    r = await client.put(URL, content=tile_bytes(3), headers={"If-Match": v1})
    assert error(r, 412, "precondition_failed").etag == v2 and r.headers["ETag"] == v2
    assert (await client.get(URL, headers=IDENTITY)).content == tile_bytes(2)
    error(await client.put(URL, content=tile_bytes(3), headers={"If-Match": "no-quotes"}), 400, "invalid_precondition")


async def test_create_returns_201_with_location(client: httpx.AsyncClient) -> None:
    r = await client.put(URL, content=tile_bytes(1), headers={"If-None-Match": "*", **bearer("car-7", "write")})
    assert r.status_code == 201 and r.headers["Location"] == URL and r.json()["etag"] == r.headers["ETag"]
    log = CommitLog.model_validate((await client.get(commits_path(MAP))).json())
    assert [(c.writer, c.base_etag, c.etag) for c in log.commits] == [("car-7", None, r.headers["ETag"])]
    assert log.commits[0].sha256 == hashlib.sha256(tile_bytes(1)).hexdigest()


@pytest.mark.parametrize(
    ("body", "code"),
    [
        (tile_bytes(1)[:-2], "invalid_tile"),
        (tile_bytes(1) + b"\0\0", "invalid_tile"),
        (b"", "invalid_tile"),
        (np.full(CONFIG.grid().tile_shape, np.nan, "<f2").tobytes(), "invalid_tile"),
        (np.full(CONFIG.grid().tile_shape, -np.inf, "<f2").tobytes(), "invalid_tile"),
    ],
    ids=["short", "long", "empty", "nan", "inf"],
)
async def test_invalid_payload_is_400_and_tile_untouched(client: httpx.AsyncClient, body: bytes, code: str) -> None:
    etag = await create(client, 5.0)
    body_err = error(await client.put(URL, content=body, headers={"If-Match": etag}), 400, code)
    assert "bytes" in body_err.detail or "NaN" in body_err.detail
    r = await client.get(URL, headers=IDENTITY)
    assert r.headers["ETag"] == etag and r.content == tile_bytes(5.0)


async def test_bad_coordinates_and_unknown_map(client: httpx.AsyncClient) -> None:
    for path in (f"/v1/maps/{MAP}/tiles/1.5/2", f"/v1/maps/{MAP}/tiles/a/2", f"/v1/maps/{MAP}/tiles/1/0x2"):
        error(await client.put(path, content=tile_bytes(1), headers={"If-None-Match": "*"}), 422, "invalid_request")
        error(await client.get(path), 422)
    far = f"/v1/maps/{MAP}/tiles/0/{10**9}"
    error(await client.put(far, content=tile_bytes(1), headers={"If-None-Match": "*"}), 400, "tile_out_of_range")
    error(await client.get(far), 400, "tile_out_of_range")
    error(await client.put(tile_path("missing", KEY), content=tile_bytes(1), headers={"If-None-Match": "*"}), 404)
    assert (await client.get(tiles_path(MAP))).json()["tiles"] == []


async def test_oversize_and_media_types(client: httpx.AsyncClient) -> None:
    etag = await create(client)
    r = await client.put(URL, content=b"\0" * (SMALL_LIMIT + 2), headers={"If-Match": etag})
    error(r, 413, "payload_too_large")
    bomb = zstandard.ZstdCompressor().compress(b"\0" * (SMALL_LIMIT * 4))
    r = await client.put(URL, content=bomb, headers={"If-Match": etag, "Content-Encoding": "zstd"})
    error(r, 413, "payload_too_large")
    r = await client.put(URL, content=b"not zstd", headers={"If-Match": etag, "Content-Encoding": "zstd"})
    error(r, 400)
    r = await client.put(URL, content=tile_bytes(2), headers={"If-Match": etag, "Content-Encoding": "gzip"})
    error(r, 415, "unsupported_media_type")
    r = await client.put(URL, content=tile_bytes(2), headers={"If-Match": etag, "Content-Type": "image/png"})
    error(r, 415)
    assert (await client.get(URL, headers=IDENTITY)).headers["ETag"] == etag


async def test_zstd_request_body(client: httpx.AsyncClient) -> None:
    etag = await create(client)
    r = await client.put(
        URL,
        content=compress(tile_bytes(6)),
        headers={"If-Match": etag, "Content-Encoding": "zstd", "Content-Type": TILE_MEDIA_TYPE},
    )
    assert r.status_code == 200
    assert (await client.get(URL, headers=IDENTITY)).content == tile_bytes(6)


async def test_idempotency_key(client: httpx.AsyncClient) -> None:
    headers = {"If-None-Match": "*", IDEMPOTENCY_HEADER: "frame-17/tile-a"}
    first = await client.put(URL, content=tile_bytes(1), headers=headers)
    again = await client.put(URL, content=tile_bytes(1), headers=headers)  # a retry whose response was lost
    assert first.status_code == again.status_code == 201 and first.headers["ETag"] == again.headers["ETag"]
    r = await client.put(URL, content=tile_bytes(2), headers=headers)
    assert error(r, 422, "idempotency_key_reused").etag == first.headers["ETag"]
    assert len((await client.get(commits_path(MAP))).json()["commits"]) == 1


async def test_writer_header_is_checked(client: httpx.AsyncClient) -> None:
    r = await client.put(URL, content=tile_bytes(1), headers={"If-None-Match": "*", WRITER_HEADER: "x" * 300})
    error(r, 400)


# -- listing and commit log ----------------------------------------------------------------------


async def test_listing_by_bbox_in_metres(client: httpx.AsyncClient) -> None:
    # 8 m tiles (16 cells × 0.5 m)
    etags = {k: await create(client, 1, tile_path(MAP, k)) for k in (TileKey(0, 0), TileKey(1, 0), TileKey(-1, -1))}
    listing = TileListing.model_validate((await client.get(tiles_path(MAP), params={"bbox": "0,0,15.9,7"})).json())
    assert {(t.tx, t.ty): t.etag for t in listing.tiles} == {(0, 0): etags[TileKey(0, 0)], (1, 0): etags[TileKey(1, 0)]}
    assert len((await client.get(tiles_path(MAP))).json()["tiles"]) == 3
    for bad in ("1,2,3", "a,b,c,d", "5,0,1,1", "nan,0,1,1"):
        error(await client.get(tiles_path(MAP), params={"bbox": bad}), 400)
    error(await client.get(tiles_path("missing")), 404)


async def test_commit_log_pages_and_filters(client: httpx.AsyncClient) -> None:
    etag = await create(client)
    for i in range(4):
        r = await client.put(URL, content=tile_bytes(i), headers={"If-Match": etag, **bearer(f"w{i % 2}", "write")})
        etag = r.headers["ETag"]
    await create(client, 1, tile_path(MAP, TileKey(7, 7)))
    page = CommitLog.model_validate((await client.get(commits_path(MAP), params={"limit": 2})).json())
    assert len(page.commits) == 2 and page.next_after == page.commits[-1].seq
    rest = CommitLog.model_validate((await client.get(commits_path(MAP), params={"after": page.next_after})).json())
    assert len(rest.commits) == 4 and rest.next_after is None
    one = (await client.get(commits_path(MAP), params={"tx": KEY.tx, "ty": KEY.ty})).json()["commits"]
    assert len(one) == 5 and all(c["base_etag"] == p["etag"] for p, c in zip(one, one[1:]))
    assert {c["writer"] for c in (await client.get(commits_path(MAP), params={"writer": "w1"})).json()["commits"]} == {
        "w1"
    }
    error(await client.get(commits_path(MAP), params={"tx": 1}), 400)


# -- batches -------------------------------------------------------------------------------------


async def test_batch_read(client: httpx.AsyncClient) -> None:
    a, b, missing = TileKey(0, 0), TileKey(1, 0), TileKey(2, 0)
    etag_a = await create(client, 1, tile_path(MAP, a))
    etag_b = await create(client, 2, tile_path(MAP, b))
    request = {"tiles": [{"tx": 1, "ty": 0}, {"tx": 2, "ty": 0}, {"tx": 0, "ty": 0, "if_none_match": etag_a}]}
    r = await client.post(batch_read_path(MAP), json=request, headers=IDENTITY)
    assert r.status_code == 200 and r.headers["content-type"] == BATCH_MEDIA_TYPE
    raw_items, payloads = decode_batch(r.content)
    items = [BatchReadItem.model_validate(i) for i in raw_items]
    assert [(i.tx, i.ty, i.status, i.etag) for i in items] == [
        (b.tx, b.ty, 200, etag_b),
        (missing.tx, missing.ty, 404, None),
        (a.tx, a.ty, 304, etag_a),
    ]
    assert payloads == [tile_bytes(2), b"", b""]
    zr = await client.post(batch_read_path(MAP), json=request, headers={"Accept-Encoding": "zstd"})
    assert zr.headers["Content-Encoding"] == "zstd" and zr.content == r.content


async def test_batch_read_errors(client: httpx.AsyncClient) -> None:
    error(await client.post(batch_read_path("missing"), json={"tiles": []}), 404)
    error(await client.post(batch_read_path(MAP), json={"tiles": [{"tx": "x", "ty": 0}]}), 422)
    too_many = {"tiles": [{"tx": i, "ty": 0} for i in range(17)]}
    error(await client.post(batch_read_path(MAP), json=too_many), 400)
    bad_tag = {"tiles": [{"tx": 0, "ty": 0, "if_none_match": "unquoted"}]}
    error(await client.post(batch_read_path(MAP), json=bad_tag), 400, "invalid_precondition")


async def test_batch_write_per_tile_results(client: httpx.AsyncClient, api_store: MemoryTileStore) -> None:
    existing = await create(client, 1, tile_path(MAP, TileKey(1, 1)))
    items = [
        {"tx": 0, "ty": 0, "if_none_match": "*"},  # created
        {"tx": 1, "ty": 1, "if_match": existing, "idempotency_key": "k"},  # replaced
        {"tx": 1, "ty": 1, "if_match": existing},  # now stale
        {"tx": 2, "ty": 2},  # no condition
        {"tx": 3, "ty": 3, "if_none_match": "*"},  # wrong size
    ]
    payloads = [tile_bytes(1), tile_bytes(2), tile_bytes(3), tile_bytes(4), b"\0" * 10]
    r = await client.post(
        batch_write_path(MAP),
        content=encode_batch(items, payloads),
        headers={"Content-Type": BATCH_MEDIA_TYPE, **bearer("batcher", "write")},
    )
    assert r.status_code == 200, r.text
    results = BatchWriteResponse.model_validate(r.json()).tiles
    assert [x.status for x in results] == [201, 200, 412, 428, 400]
    assert results[2].etag == results[1].etag == api_store.head(MAP, TileKey(1, 1))
    assert results[4].error and "invalid_tile" in results[4].error
    assert api_store.get(MAP, TileKey(3, 3)) is None and api_store.get(MAP, TileKey(2, 2)) is None
    assert {c.writer for c in api_store.commits(MAP)[1:]} == {"batcher"}
    # a zstd-coded batch body, and the idempotent replay of item 1 (by its writer: keys are the writer's own)
    body = compress(encode_batch(items[1:2], payloads[1:2]))
    headers = {"Content-Encoding": "zstd", **bearer("batcher", "write")}
    r = await client.post(batch_write_path(MAP), content=body, headers=headers)
    assert r.json()["tiles"][0]["status"] == 200 and r.json()["tiles"][0]["etag"] == results[1].etag


async def test_batch_write_errors(client: httpx.AsyncClient) -> None:
    good = encode_batch([{"tx": 0, "ty": 0, "if_none_match": "*"}], [tile_bytes(1)])
    error(await client.post(batch_write_path("missing"), content=good), 404)
    error(await client.post(batch_write_path(MAP), content=b"garbage"), 400, "invalid_batch")
    bad_item = encode_batch([{"tx": "a", "ty": 0}], [tile_bytes(1)])
    error(await client.post(batch_write_path(MAP), content=bad_item), 400, "invalid_batch")
    too_many = encode_batch([{"tx": i, "ty": 0, "if_none_match": "*"} for i in range(17)], [b""] * 17)
    error(await client.post(batch_write_path(MAP), content=too_many), 400, "invalid_batch")
    error(await client.post(batch_write_path(MAP), content=good, headers={"Content-Type": "application/json"}), 415)
    error(await client.post(batch_write_path(MAP), content=b"\0" * (SMALL_LIMIT + 1)), 413)


# -- ops -----------------------------------------------------------------------------------------


async def test_healthz_metrics_docs(client: httpx.AsyncClient) -> None:
    health = (await client.get("/healthz")).json()
    assert health["status"] == "ok" and health["maps"] == 1 and health["durable"] is False
    etag = await create(client)
    await client.put(URL, content=tile_bytes(2), headers={"If-None-Match": "*"})  # a conflict
    await client.get(URL, headers=IDENTITY)
    text = (await client.get("/metrics")).text
    assert 'nmp_http_requests_total{method="PUT",route="/v1/maps/{map_id}/tiles/{tx}/{ty}",status="412"} 1.0' in text
    assert "nmp_tile_conflicts_total 1.0" in text
    assert f"nmp_tile_bytes_in_total {float(CONFIG.grid().tile_nbytes)}" in text
    assert f"nmp_tile_bytes_out_total {float(CONFIG.grid().tile_nbytes)}" in text
    assert "nmp_tile_write_seconds_count 1.0" in text
    assert (await client.get("/docs")).status_code == 200
    paths = (await client.get("/openapi.json")).json()["paths"]
    assert {"/v1/maps/{map_id}/tiles/{tx}/{ty}", "/v1/maps/{map_id}/tiles:read", "/v1/maps/{map_id}/tiles"} <= set(
        paths
    )
    assert etag
    error(await client.get("/no/such/route"), 404, "not_found")
    error(await client.delete(URL), 405, "method_not_allowed")
