"""Hostile input, one regression test per attack: never a 5xx, the store unchanged.

Most tests go through the ASGI app (no sockets) over a real Zarr store, so "unchanged" can be
checked on disk and in SQLite.  Attacks on the connection itself (slowloris, a body shorter than
its Content-Length, connection floods, keep-alive after errors) use the app under the production
uvicorn configuration in a thread (``tests.support.inprocess``), on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import resource
import socket
import struct
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

import nmp.server.guard
from nmp.contract.api import (
    BATCH_MEDIA_TYPE,
    IDEMPOTENCY_HEADER,
    TILE_MEDIA_TYPE,
    batch_read_path,
    batch_write_path,
    commits_path,
    map_path,
    tile_path,
    tiles_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import BATCH_MAGIC, encode_batch
from nmp.server import tile_service
from nmp.server.app import create_app
from nmp.server.errors import InvalidBatch
from nmp.server.protocol import RepeatFilter, connection_budget, raise_open_file_limit
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore, ZarrTileStore
from tests.support.inprocess import ThreadedServer
from tests.support.store_suite import CONFIG, MAP, tile_bytes

KEY = TileKey(1, -1)
LIMIT = 64 * 1024  # body limit of these tests; a CONFIG tile is 2 KiB
JSON = {"Content-Type": "application/json"}
OCTETS = {"Content-Type": TILE_MEDIA_TYPE}
BATCH = {"Content-Type": BATCH_MEDIA_TYPE}


def hostile_settings(**overrides: Any) -> ServerSettings:
    base: dict[str, Any] = {
        "backend": "memory",
        "max_body_bytes": LIMIT,
        "max_json_body_bytes": 16 * 1024,
        "max_batch_tiles": 16,
        "auth": False,  # these tests are about input, not tokens (a setting only where auth exists)
    }
    return ServerSettings(**{**base, **overrides})


@pytest.fixture(autouse=True)
def short_drain(monkeypatch: pytest.MonkeyPatch) -> None:
    """Refused bodies are dropped for 1 s before the answer; 0.2 s keeps these tests quick."""
    monkeypatch.setattr(nmp.server.guard, "DRAIN_S", 0.2)


@pytest.fixture
def zarr_store(tmp_path: Path) -> Iterator[ZarrTileStore]:
    with ZarrTileStore(tmp_path / "store") as store:
        store.create_map(MAP, CONFIG)
        yield store


@pytest.fixture
async def client(zarr_store: ZarrTileStore) -> AsyncIterator[httpx.AsyncClient]:
    app = create_app(hostile_settings(), store=zarr_store)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as client:
        yield client


def snapshot(store: ZarrTileStore) -> tuple:
    """Everything a request could have changed: files (bar SQLite's own) and every metadata row."""
    files = sorted(
        (str(p.relative_to(store.root)), hashlib.sha256(p.read_bytes()).hexdigest())
        for p in store.root.rglob("*")
        if p.is_file() and not p.name.startswith("nmp-meta.sqlite3")
    )
    rows = tuple(
        tuple(store._query(f"SELECT * FROM {table} ORDER BY 1, 2")) for table in ("maps", "heads", "commits", "intents")
    )
    return tuple(files), rows


def refused(r: httpx.Response, status: int, code: str | None = None) -> dict:
    """A 4xx with our JSON error body that says what was wrong."""
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/json"), r.headers
    body = r.json()
    assert body["detail"], body
    if code is not None:
        assert body["error"] == code, body
    return body


async def created_tile(client: httpx.AsyncClient, key: TileKey = KEY) -> str:
    r = await client.put(tile_path(MAP, key), content=tile_bytes(1), headers={"If-None-Match": "*", **OCTETS})
    assert r.status_code == 201, r.text
    return r.headers["ETag"]


def batch_body(header: bytes, payload: bytes = b"") -> bytes:
    return BATCH_MAGIC + struct.pack("<I", len(header)) + header + payload


# -- 1. map ids that name the store's own files ---------------------------------------------------

RESERVED = [
    "zarr.json",
    "nmp-meta.sqlite3",
    "nmp-meta.sqlite3-journal",
    "nmp-meta.sqlite3-wal",
    "nmp-meta.sqlite3-shm",
    "nmp-anything",
    "c.partial",
    "x.sqlite3",
    "x-wal",
]


@pytest.mark.parametrize("map_id", RESERVED)
async def test_a_map_id_cannot_name_a_store_file(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, map_id: str
) -> None:
    before = snapshot(zarr_store)
    r = await client.put(map_path(map_id), json={"resolution_m": 0.5, "tile_cells": 16, "channels": 4}, headers=JSON)
    assert map_id in refused(r, 422, "invalid_map_id")["detail"]
    assert snapshot(zarr_store) == before
    assert zarr_store.map_ids() == [MAP]


def test_the_store_reopens_after_every_reserved_id(tmp_path: Path) -> None:
    """A map named like one of the store's own files once bricked it at the next start: now it opens, real maps only."""
    root = tmp_path / "store"
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        for map_id in RESERVED:
            with pytest.raises(Exception) as info:
                store.create_map(map_id, CONFIG)
            assert getattr(info.value, "code", None) == "invalid_map_id"
    with ZarrTileStore(root) as store:
        assert store.map_ids() == [MAP]
        assert store.recovery.intents_rolled_forward == 0


def test_every_backend_refuses_the_same_ids() -> None:
    store = MemoryTileStore()
    for map_id in RESERVED:
        with pytest.raises(Exception, match="reserved"):
            store.create_map(map_id, CONFIG)


# -- 2. numbers SQLite (or float) cannot hold ---------------------------------------------------------


@pytest.mark.parametrize("bbox", ["0,0,1e300,1e300", "-1e300,-1e300,1e300,1e300", "-1e308,0,0,1e308"])
async def test_a_huge_bbox_lists_what_exists(client: httpx.AsyncClient, bbox: str) -> None:
    etag = await created_tile(client)
    r = await client.get(tiles_path(MAP), params={"bbox": bbox})
    assert r.status_code == 200, r.text
    assert {(t["tx"], t["ty"]) for t in r.json()["tiles"]} <= {(KEY.tx, KEY.ty)}
    if bbox.startswith("-1e300"):
        assert r.json()["tiles"] == [{"tx": KEY.tx, "ty": KEY.ty, "etag": etag}]


@pytest.mark.parametrize("bbox", ["0,0,1e400,1", "nan,0,1,1", "0,0,inf,1", "1,1,0,0", "a,b,c,d", "1,2,3"])
async def test_a_bbox_that_is_no_box_is_400(client: httpx.AsyncClient, bbox: str) -> None:
    refused(await client.get(tiles_path(MAP), params={"bbox": bbox}), 400, "invalid_request")


async def test_a_commit_log_cursor_past_int64_is_refused(client: httpx.AsyncClient) -> None:
    await created_tile(client)
    refused(await client.get(commits_path(MAP), params={"after": 2**63}), 422, "invalid_request")
    refused(await client.get(commits_path(MAP), params={"after": 10**30}), 422)
    r = await client.get(commits_path(MAP), params={"after": 2**63 - 1})
    assert r.status_code == 200 and r.json()["commits"] == []


@pytest.mark.parametrize("tx, ty", [(2**63, 0), (0, 2**63), (-(2**63) - 1, 0), (10**40, -(10**40))])
async def test_tile_coordinates_past_int64_are_refused(client: httpx.AsyncClient, tx: int, ty: int) -> None:
    refused(await client.get(commits_path(MAP), params={"tx": tx, "ty": ty}), 400, "tile_out_of_range")
    refused(await client.get(f"/v1/maps/{MAP}/tiles/{tx}/{ty}"), 400, "tile_out_of_range")
    headers = {"If-None-Match": "*", **OCTETS}
    r = await client.put(f"/v1/maps/{MAP}/tiles/{tx}/{ty}", content=tile_bytes(1), headers=headers)
    refused(r, 400, "tile_out_of_range")
    r = await client.post(batch_read_path(MAP), json={"tiles": [{"tx": tx, "ty": ty}]}, headers=JSON)
    assert r.status_code == 200  # a batch reports such a tile as absent (404 inside), as before


# -- 3. batch framing ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "header",
    [
        b'{"tiles": [{"tx": 0, "ty": 0, "if_none_match": "*", "length": 1e400}]}',
        b"[" * 50_000,  # a RecursionError in json.loads (the attack sent 100 000; this fits the body limit)
        b'{"tiles": [{"tx": 0, "ty": 0, "if_none_match": "*", "length": 2048.0}]}',
        b'{"tiles": [{"tx": 0, "ty": 0, "if_none_match": "*", "length": "2048"}]}',
        b'{"tiles": [{"tx": 0, "ty": 0, "if_none_match": "*", "length": true}]}',
        b'{"tiles": [{"tx": 0, "ty": 0, "if_none_match": "*", "length": -1}]}',
        b'{"tiles": [{"tx": 0, "ty": 0, "if_none_match": "*", "length": 99999999999999999999999}]}',
        b'{"tiles": {"length": 0}}',
        b'{"tiles": [7]}',
        b"[]",
        b"\xff\xfe",
    ],
)
async def test_a_malformed_batch_header_is_400(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, header: bytes
) -> None:
    before = snapshot(zarr_store)
    r = await client.post(batch_write_path(MAP), content=batch_body(header, tile_bytes(1)), headers=BATCH)
    refused(r, 400, "invalid_batch")
    assert snapshot(zarr_store) == before


@pytest.mark.parametrize(
    "item",
    [{"tx": "0"}, {"ty": 0.0}, {"tx": True}, {"if_match": 7}, {"idempotency_key": 5}],
)
async def test_batch_items_are_not_coerced(client: httpx.AsyncClient, zarr_store: ZarrTileStore, item: dict) -> None:
    before = snapshot(zarr_store)
    body = encode_batch([{"tx": 0, "ty": 0, "if_none_match": "*", **item}], [tile_bytes(1)])
    refused(await client.post(batch_write_path(MAP), content=body, headers=BATCH), 400, "invalid_batch")
    assert snapshot(zarr_store) == before


@pytest.mark.parametrize("key", ["", " lead", "trail ", "a\nb", "tab\t", "é", "x" * 256, "\x00"])
async def test_batch_idempotency_keys_follow_the_header_rules(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, key: str
) -> None:
    before = snapshot(zarr_store)
    body = encode_batch([{"tx": 0, "ty": 0, "if_none_match": "*", "idempotency_key": key}], [tile_bytes(1)])
    r = await client.post(batch_write_path(MAP), content=body, headers=BATCH)
    assert "idempotency_key" in refused(r, 400, "invalid_batch")["detail"]
    assert snapshot(zarr_store) == before


async def test_the_header_refuses_the_same_keys(client: httpx.AsyncClient) -> None:
    for key in ("x" * 256, "\x7f"):
        headers = {"If-None-Match": "*", IDEMPOTENCY_HEADER: key, **OCTETS}
        refused(await client.put(tile_path(MAP, KEY), content=tile_bytes(1), headers=headers), 400, "invalid_request")


async def test_a_valid_batch_idempotency_key_still_works(client: httpx.AsyncClient) -> None:
    body = encode_batch([{"tx": 0, "ty": 0, "if_none_match": "*", "idempotency_key": "car-7/0/0/1"}], [tile_bytes(1)])
    first = await client.post(batch_write_path(MAP), content=body, headers=BATCH)
    again = await client.post(batch_write_path(MAP), content=body, headers=BATCH)
    assert first.json()["tiles"][0]["status"] == 201
    assert again.json()["tiles"][0] == first.json()["tiles"][0]  # the replay, not a 412


# -- 4. map configs ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "config",
    [
        {"resolution_m": 0.5, "tile_cells": "16", "channels": 4},
        {"resolution_m": "0.5", "tile_cells": 16, "channels": 4},
        {"resolution_m": 0.5, "tile_cells": 16.0, "channels": 4},
        {"resolution_m": 0.5, "tile_cells": 16, "channels": True},
        {"resolution_m": 0.5, "tile_cells": 16, "channels": 4, "dtype": "float32"},
        {"resolution_m": 0.5, "tile_cells": 16, "channels": 4, "extra": 1},
    ],
)
async def test_map_configs_are_strictly_typed(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, config: dict
) -> None:
    before = snapshot(zarr_store)
    refused(await client.put(map_path("other"), json=config, headers=JSON), 422, "invalid_request")
    assert snapshot(zarr_store) == before and not (zarr_store.root / "other").exists()


async def test_a_map_whose_every_write_would_be_413_is_refused(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore
) -> None:
    before = snapshot(zarr_store)
    huge = {"resolution_m": 0.1, "tile_cells": 1024, "channels": 1024}  # 2 GiB a tile
    assert "bytes" in refused(await client.put(map_path("huge"), json=huge, headers=JSON), 422)["detail"]
    just_over = {"resolution_m": 0.5, "tile_cells": 128, "channels": 2}  # 64 KiB: no room for a batch header
    refused(await client.put(map_path("over"), json=just_over, headers=JSON), 422)
    assert snapshot(zarr_store) == before
    fits = {"resolution_m": 0.5, "tile_cells": 64, "channels": 4}
    assert (await client.put(map_path("fits"), json=fits, headers=JSON)).status_code == 201


async def test_batch_reads_are_strictly_typed(client: httpx.AsyncClient) -> None:
    for tiles in ([{"tx": "0", "ty": 0}], [{"tx": 0, "ty": 0.0}], [{"tx": 0, "ty": 0, "x": 1}], "tiles"):
        refused(await client.post(batch_read_path(MAP), json={"tiles": tiles}, headers=JSON), 422)
    refused(await client.post(batch_read_path(MAP), content=b"[" * 10_000, headers=JSON), 422)
    refused(await client.post(batch_read_path(MAP), content=b'{"tiles": []}', headers=BATCH), 415)


# -- 5. body limits, per endpoint, before the body is read -------------------------------------------


class Exchange:
    """A raw ASGI request: the messages the app sent, and how much of the body it pulled."""

    def __init__(
        self, chunks: list[bytes], *, then_block: bool = False, disconnect: bool = False, pace_s: float = 0.0
    ) -> None:
        self.chunks = list(chunks)
        self.then_block = then_block
        self.disconnect = disconnect
        self.pace_s = pace_s  # a client on a slow link: one chunk per pace_s
        self.pulled = 0
        self.sent: list[dict] = []
        self.release = asyncio.Event()

    async def receive(self) -> dict:
        if self.chunks:
            await asyncio.sleep(self.pace_s)
            chunk = self.chunks.pop(0)
            self.pulled += len(chunk)
            more = bool(self.chunks) or self.then_block or self.disconnect
            return {"type": "http.request", "body": chunk, "more_body": more}
        if self.disconnect:
            return {"type": "http.disconnect"}
        await self.release.wait()  # a client that stopped sending
        return {"type": "http.disconnect"}

    async def send(self, message: dict) -> None:
        self.sent.append(message)

    @property
    def status(self) -> int | None:
        return next((m["status"] for m in self.sent if m["type"] == "http.response.start"), None)

    @property
    def headers(self) -> dict[str, str]:
        start = next(m for m in self.sent if m["type"] == "http.response.start")
        return {k.decode().lower(): v.decode() for k, v in start["headers"]}

    @property
    def json(self) -> dict:
        return json.loads(b"".join(m.get("body", b"") for m in self.sent if m["type"] == "http.response.body"))


def scope(method: str, path: str, headers: dict[str, str] | None = None) -> dict:
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
        "state": {},
    }


@pytest.fixture
def app(zarr_store: ZarrTileStore) -> Any:
    return create_app(hostile_settings(), store=zarr_store)


@pytest.mark.parametrize(
    "method, path, limit",
    [
        ("POST", batch_read_path(MAP), 16 * 1024),
        ("PUT", map_path("new-map"), 16 * 1024),
        ("PUT", tile_path(MAP, KEY), LIMIT),
        ("POST", batch_write_path(MAP), LIMIT),
        ("GET", tiles_path(MAP), 16 * 1024),
    ],
)
async def test_a_declared_oversize_body_is_refused_unread(app: Any, method: str, path: str, limit: int) -> None:
    """A 100 MB tiles:read once took 12.9 s and 1.6 GB: now it is refused on its Content-Length.

    The body is never buffered: what arrives within the drain time is dropped (so that the client,
    which sends before it reads, sees the 413); one that keeps coming gets ``Connection: close``.
    """
    headers = {"content-length": str(100 << 20), "content-type": "application/json"}
    endless = Exchange([b"x" * 65536] * 4, then_block=True)
    start = time.monotonic()
    await app(scope(method, path, headers), endless.receive, endless.send)
    assert endless.status == 413 and endless.json["error"] == "payload_too_large"
    assert str(limit) in endless.json["detail"] and endless.headers["connection"] == "close"
    assert time.monotonic() - start < 3
    short = Exchange([b"x" * 65536] * 4)  # a client whose (lying) body ends: the connection stays
    await app(scope(method, path, headers), short.receive, short.send)
    assert short.status == 413 and "connection" not in short.headers


@pytest.mark.parametrize("path", [batch_read_path(MAP), map_path("new-map"), tile_path(MAP, KEY)])
async def test_a_streamed_oversize_body_is_cut_at_the_limit(app: Any, zarr_store: ZarrTileStore, path: str) -> None:
    before = snapshot(zarr_store)
    exchange = Exchange([b"[" * 8192] * 1000, pace_s=0.002)  # 8 MB without Content-Length (chunked), slowly
    method = "POST" if path.endswith(":read") else "PUT"
    media = TILE_MEDIA_TYPE if "/tiles/" in path else "application/json"
    start = time.monotonic()
    await app(scope(method, path, {"content-type": media, "if-none-match": "*"}), exchange.receive, exchange.send)
    assert exchange.status == 413 and exchange.json["error"] == "payload_too_large"
    assert exchange.headers["connection"] == "close"  # still sending after the drain time: cut off
    assert exchange.pulled < 4 << 20 and time.monotonic() - start < 4  # not read to its end
    assert snapshot(zarr_store) == before


async def test_batch_read_json_is_parsed_off_the_event_loop(
    client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    import nmp.server.routes.tiles as routes

    threads: list[str] = []
    parse = routes.parse_json_body

    def recording(model: Any, body: bytes) -> Any:
        threads.append(threading.current_thread().name)
        return parse(model, body)

    monkeypatch.setattr(routes, "parse_json_body", recording)
    r = await client.post(batch_read_path(MAP), json={"tiles": [{"tx": 0, "ty": 0}]}, headers=JSON)
    assert r.status_code == 200 and threads and threads[0] != threading.main_thread().name


async def test_uploads_past_the_cap_get_503_before_their_body_is_read(zarr_store: ZarrTileStore) -> None:
    app = create_app(hostile_settings(max_concurrent_uploads=2, upload_wait_s=0.2), store=zarr_store)
    headers = {"content-type": TILE_MEDIA_TYPE, "if-none-match": "*"}
    stalled = [Exchange([tile_bytes(1)[:100]], then_block=True) for _ in range(2)]
    tasks = [
        asyncio.create_task(app(scope("PUT", tile_path(MAP, TileKey(i, 0)), headers), e.receive, e.send))
        for i, e in enumerate(stalled)
    ]
    await asyncio.sleep(0.05)
    third = Exchange([tile_bytes(1)])
    await app(scope("PUT", tile_path(MAP, TileKey(9, 0)), headers), third.receive, third.send)
    assert third.status == 503 and third.json["error"] == "server_busy"
    assert third.headers["retry-after"] == "1" and "connection" not in third.headers  # its body was dropped
    assert zarr_store.head(MAP, TileKey(9, 0)) is None
    for e in stalled:
        e.release.set()
    await asyncio.gather(*tasks)
    # the slots are free again
    fourth = Exchange([tile_bytes(1)])
    await app(scope("PUT", tile_path(MAP, TileKey(9, 0)), headers), fourth.receive, fourth.send)
    assert fourth.status == 201


async def test_a_stalled_body_gets_408(zarr_store: ZarrTileStore) -> None:
    app = create_app(hostile_settings(body_timeout_s=0.2), store=zarr_store)
    before = snapshot(zarr_store)
    exchange = Exchange([tile_bytes(1)[:100]], then_block=True)
    headers = {"content-type": TILE_MEDIA_TYPE, "if-none-match": "*", "content-length": "2048"}
    await asyncio.wait_for(app(scope("PUT", tile_path(MAP, KEY), headers), exchange.receive, exchange.send), 5)
    assert exchange.status == 408 and exchange.json["error"] == "request_timeout"
    assert exchange.headers["connection"] == "close"
    assert snapshot(zarr_store) == before


# -- 6. metrics and logs -------------------------------------------------------------------------------


async def test_unknown_methods_share_one_metrics_label(client: httpx.AsyncClient) -> None:
    for method in ("BREW", "XYZZY", "M" * 200):
        r = await client.request(method, "/healthz")
        assert r.status_code == 405
    text = (await client.get("/metrics")).text
    assert 'method="other"' in text and "BREW" not in text and "XYZZY" not in text


async def test_a_client_disconnect_is_no_500_and_no_error_log(
    app: Any, zarr_store: ZarrTileStore, caplog: pytest.LogCaptureFixture
) -> None:
    before = snapshot(zarr_store)
    caplog.set_level(logging.INFO)
    for path, method in ((tile_path(MAP, KEY), "PUT"), (batch_write_path(MAP), "POST"), (map_path("m2"), "PUT")):
        exchange = Exchange([b"\0" * 100], disconnect=True)
        headers = {"content-type": TILE_MEDIA_TYPE, "if-none-match": "*", "content-length": "2048"}
        await app(scope(method, path, headers), exchange.receive, exchange.send)
        assert exchange.sent == []  # nobody to answer
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    metrics = Exchange([])
    await app(scope("GET", "/metrics"), metrics.receive, metrics.send)
    text = b"".join(m.get("body", b"") for m in metrics.sent).decode()
    assert 'status="499"' in text and 'status="500"' not in text
    assert snapshot(zarr_store) == before


class _BrokenStore(MemoryTileStore):
    def list_tiles(self, map_id: str, bbox: Any = None) -> Any:
        raise RuntimeError("a bug")


def test_an_unexpected_error_is_one_json_500_and_keeps_the_connection(caplog: pytest.LogCaptureFixture) -> None:
    store = _BrokenStore()
    store.create_map(MAP, CONFIG)
    settings = hostile_settings()
    caplog.set_level(logging.INFO)
    with ThreadedServer(create_app(settings, store=store), settings) as server:
        with httpx.Client(base_url=server.url) as http:
            r = http.get(tiles_path(MAP))
            assert r.status_code == 500 and r.json()["error"] == "internal_error" and "a bug" in r.json()["detail"]
            assert "close" not in r.headers.get("connection", "")
            again = http.get("/healthz")  # the same keep-alive connection
            assert again.status_code == 200
            assert r.extensions["network_stream"] is again.extensions["network_stream"]
    errors = [rec for rec in caplog.records if rec.levelno >= logging.ERROR]
    assert len(errors) == 1 and errors[0].exc_info is not None  # ours, once; uvicorn's second one is gone
    assert "Exception in ASGI application" not in caplog.text


# -- 7. the connection layer ---------------------------------------------------------------------------


def _recv_all(sock: socket.socket, timeout_s: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes, and how long that took."""
    sock.settimeout(timeout_s)
    start, data = time.monotonic(), b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return data, time.monotonic() - start


@pytest.fixture
def served() -> Iterator[ThreadedServer]:
    store = MemoryTileStore()
    store.create_map(MAP, CONFIG)
    settings = hostile_settings(header_timeout_s=0.5, body_timeout_s=0.5, keepalive_timeout_s=5)
    with ThreadedServer(create_app(settings, store=store), settings, max_connections=64) as server:
        yield server


def test_slowloris_heads_are_cut_off(served: ThreadedServer) -> None:
    """Half a request head, then silence, or a byte at a time: both closed within the head timeout."""
    silent = socket.create_connection(("127.0.0.1", served.port))
    silent.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    data, took = _recv_all(silent, 5)
    assert data.startswith(b"HTTP/1.1 408") and b'"request_timeout"' in data and took < 2
    trickle = socket.create_connection(("127.0.0.1", served.port))
    start = time.monotonic()
    try:
        for byte in b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 100:
            trickle.sendall(bytes([byte]))
            time.sleep(0.05)
    except (BrokenPipeError, ConnectionResetError):
        pass
    assert time.monotonic() - start < 3  # cut off mid-trickle (uvicorn's keep-alive timer reset on each byte)
    silent.close()
    trickle.close()


def test_a_body_shorter_than_its_content_length_does_not_hang(served: ThreadedServer) -> None:
    sock = socket.create_connection(("127.0.0.1", served.port))
    head = f"PUT {tile_path(MAP, KEY)} HTTP/1.1\r\nHost: x\r\nContent-Type: {TILE_MEDIA_TYPE}\r\n"
    sock.sendall((head + "If-None-Match: *\r\nContent-Length: 2048\r\n\r\n").encode() + b"\0" * 10)
    data, took = _recv_all(sock, 5)
    assert data.startswith(b"HTTP/1.1 408") and b'"request_timeout"' in data and took < 3
    sock.close()


@pytest.mark.parametrize("pause", [False, True])
def test_an_oversize_head_is_refused(served: ThreadedServer, pause: bool) -> None:
    """In one piece (h11 alone would take it) or still arriving (h11's incomplete-event limit)."""
    sock = socket.create_connection(("127.0.0.1", served.port))
    big = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (64 * 1024)
    if pause:
        sock.sendall(big)
        time.sleep(0.1)
    try:
        sock.sendall(b"" if pause else big + b"\r\n\r\n")
    except (BrokenPipeError, ConnectionResetError):
        pass
    data, _ = _recv_all(sock, 5)
    head, _, body = data.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 431") and json.loads(body)["error"] == "request_header_too_large"
    sock.close()


def test_a_head_within_the_limit_is_served(served: ThreadedServer) -> None:
    r = httpx.get(served.url + "/healthz", headers={"X-Fill": "a" * 15_000})
    assert r.status_code == 200


def test_errors_keep_the_connection(served: ThreadedServer) -> None:
    with httpx.Client(base_url=served.url) as http:
        first = http.get(tile_path("nope", KEY))
        second = http.get(f"/v1/maps/{MAP}/tiles/x/0")
        third = http.get(tiles_path(MAP), params={"bbox": "0,0,1e300,1e300"})
        assert (first.status_code, second.status_code, third.status_code) == (404, 422, 200)
        streams = {id(r.extensions["network_stream"]) for r in (first, second, third)}
        assert len(streams) == 1


def test_a_connection_flood_evicts_idle_connections_and_healthz_answers(caplog: pytest.LogCaptureFixture) -> None:
    """2000 half-sent requests against a server capped at 256 connections: /healthz still answers."""
    store = MemoryTileStore()
    settings = hostile_settings(header_timeout_s=30)
    caplog.set_level(logging.WARNING)
    with ThreadedServer(create_app(settings, store=store), settings, max_connections=256) as server:
        socks = []
        try:
            for _ in range(2000):
                s = socket.create_connection(("127.0.0.1", server.port))
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                socks.append(s)
            time.sleep(0.3)
            start = time.monotonic()
            r = httpx.get(server.url + "/healthz", timeout=5)
            took = time.monotonic() - start
            assert r.status_code == 200 and took < 1.0, took
            assert server.protocol.evicted[0] >= 2000 - 256
            assert len(server.protocol.idle) <= 256
        finally:
            for s in socks:
                s.close()
    assert "Traceback" not in caplog.text and not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_with_every_connection_busy_a_new_one_gets_503() -> None:
    store = MemoryTileStore()
    store.create_map(MAP, CONFIG)
    settings = hostile_settings(body_timeout_s=30, max_concurrent_uploads=64)
    with ThreadedServer(create_app(settings, store=store), settings, max_connections=16) as server:
        busy = []
        try:
            for i in range(16):  # each sends a whole head, then stalls in its body: busy, not idle
                s = socket.create_connection(("127.0.0.1", server.port))
                head = f"PUT {tile_path(MAP, TileKey(i, 0))} HTTP/1.1\r\nHost: x\r\nContent-Type: {TILE_MEDIA_TYPE}\r\n"
                s.sendall((head + "If-None-Match: *\r\nContent-Length: 2048\r\n\r\n").encode())
                busy.append(s)
            time.sleep(0.3)
            extra = socket.create_connection(("127.0.0.1", server.port))
            extra.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            data, _ = _recv_all(extra, 5)
            assert data.startswith(b"HTTP/1.1 503") and b'"server_busy"' in data and b"retry-after: 1" in data
            extra.close()
        finally:
            for s in busy:
                s.close()


def test_repeated_log_lines_are_collapsed() -> None:
    records = [logging.LogRecord("uvicorn.error", logging.ERROR, __file__, 1, "accept failed: %s", ("EMFILE",), None)]
    records += [logging.makeLogRecord(vars(records[0])) for _ in range(999)]
    flt = RepeatFilter(interval_s=60)
    assert sum(flt.filter(r) for r in records) == 1
    other = logging.LogRecord("server", logging.WARNING, __file__, 1, "another message", (), None)
    assert flt.filter(other)


def test_connections_leave_descriptors_for_the_store() -> None:
    assert connection_budget(4096, 20_000, 64) == 4096
    assert connection_budget(4096, 1024, 64) == 1024 - 256
    assert connection_budget(4096, 100, 64) == 16  # never below a usable minimum
    assert raise_open_file_limit() == resource.getrlimit(resource.RLIMIT_NOFILE)[0]


def test_a_deeply_nested_batch_header_is_invalid_not_a_recursion_error() -> None:
    with pytest.raises(InvalidBatch, match="not valid JSON"):
        tile_service.parse_batch_write(batch_body(b"[" * 100_000), 16)


# -- 8. the CLIs ---------------------------------------------------------------------------------------


def test_nmp_server_help_shows_the_limits(capsys: pytest.CaptureFixture[str]) -> None:
    from nmp.server.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    shown = capsys.readouterr().out
    for option in (
        "--max-body-bytes",
        "--max-batch-body-bytes",
        "--max-json-body-bytes",
        "--max-concurrent-uploads",
        "--header-timeout-s",
        "--body-timeout-s",
        "--keepalive-timeout-s",
        "--max-connections",
        "--write-timeout-s",
    ):
        assert option in shown


def test_limits_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NMP_SERVER_MAX_CONNECTIONS", "100")
    monkeypatch.setenv("NMP_SERVER_MAX_JSON_BODY_BYTES", "2048")
    settings = ServerSettings()
    assert (settings.max_connections, settings.max_json_body_bytes) == (100, 2048)
    assert settings.batch_body_limit == settings.max_body_bytes
