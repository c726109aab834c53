"""Memory and slots within fixed budgets: one regression test per attack of the hostile-memory review.

Each test names the attack it replays.  Budgets are set small so that the attacks are cheap here;
``benchmarks/hostile_memory.py`` replays them against a real server at the defaults and measures RSS.
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import threading
import time
import tracemalloc
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zstandard

import nmp.server.guard
from nmp.contract.api import (
    ADMIN_PREFIX,
    BATCH_MEDIA_TYPE,
    TILE_MEDIA_TYPE,
    batch_read_path,
    batch_write_path,
    map_path,
    tile_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import BATCH_MAGIC, WireError, compress, decode_batch, decompress_batch, encode_batch
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore
from tests.support.auth import auth_settings, bearer
from tests.support.inprocess import ThreadedServer
from tests.support.store_suite import CONFIG, MAP, tile_bytes

KEY = TileKey(1, -1)
TILE = CONFIG.grid().tile_nbytes  # 2 KiB
JSON = {"Content-Type": "application/json"}
OCTETS = {"Content-Type": TILE_MEDIA_TYPE}
BATCH = {"Content-Type": BATCH_MEDIA_TYPE}


@pytest.fixture(autouse=True)
def short_drain(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nmp.server.guard, "DRAIN_S", 0.2)


@pytest.fixture
def store() -> MemoryTileStore:
    store = MemoryTileStore()
    store.create_map(MAP, CONFIG)
    return store


def settings(tmp_path: Path, **overrides: Any) -> ServerSettings:
    base: dict[str, Any] = {
        "backend": "memory",
        "max_body_bytes": 8 << 20,
        "max_batch_tiles": 256,
        **auth_settings(tmp_path / "revoked.json"),
    }
    return ServerSettings(**{**base, **overrides})


def make_client(app: Any, **headers: str) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test", headers=headers)


@pytest.fixture
async def client(store: MemoryTileStore, tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    async with make_client(create_app(settings(tmp_path), store=store), **bearer("car-1", "write")) as client:
        yield client


def refused(r: httpx.Response, status: int, code: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert body["error"] == code and body["detail"], body
    return body


class Exchange:
    """A raw ASGI request whose body arrives as ``chunks``, one per ``pace_s``; then it stalls if ``then_block``."""

    def __init__(self, chunks: list[bytes], *, pace_s: float = 0.0, then_block: bool = False) -> None:
        self.chunks, self.pace_s, self.then_block = list(chunks), pace_s, then_block
        self.sent: list[dict] = []
        self.release = asyncio.Event()

    async def receive(self) -> dict:
        if self.chunks:
            await asyncio.sleep(self.pace_s)
            chunk = self.chunks.pop(0)
            return {"type": "http.request", "body": chunk, "more_body": bool(self.chunks) or self.then_block}
        await self.release.wait()
        return {"type": "http.disconnect"}

    async def send(self, message: dict) -> None:
        self.sent.append(message)

    @property
    def status(self) -> int | None:
        return next((m["status"] for m in self.sent if m["type"] == "http.response.start"), None)

    @property
    def json(self) -> dict:
        return json.loads(b"".join(m.get("body", b"") for m in self.sent if m["type"] == "http.response.body"))


def scope(method: str, path: str, headers: dict[str, str]) -> dict:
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
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
        "state": {},
    }


def tiny_items_header(nbytes: int) -> bytes:
    """A batch header of ``nbytes`` of ``{"length": 0}`` items: tiny to send zstd-coded, huge to parse."""
    item = b'{"length":0},'
    count = nbytes // len(item)
    return b'{"tiles":[' + item * (count - 1) + b'{"length":0}]}'


def batch_body(header: bytes, payload: bytes = b"") -> bytes:
    return BATCH_MAGIC + struct.pack("<I", len(header)) + header + payload


# -- 1. a zstd batch body whose header decodes to megabytes of tiny items ---------------------------


async def test_a_zstd_header_bomb_is_refused_before_it_is_decoded_or_parsed(client: httpx.AsyncClient) -> None:
    """1.4 kB of zstd decoding to 16 MiB of ``{}`` items once cost +461 MiB and 2 s: now a few kB, at once."""
    bomb = zstandard.ZstdCompressor(level=19).compress(batch_body(tiny_items_header(8 << 20)))
    assert len(bomb) < 4096
    tracemalloc.start()
    try:
        start = time.monotonic()
        r = await client.post(batch_write_path(MAP), content=bomb, headers={"Content-Encoding": "zstd", **BATCH})
        elapsed = time.monotonic() - start
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    refused(r, 400, "invalid_batch")
    assert "header" in r.json()["detail"]
    assert peak < 4 << 20, f"decoding the refused body allocated {peak} bytes"  # was ~300 MiB
    assert elapsed < 2


def test_the_header_parse_stops_at_the_item_budget() -> None:
    """A header within its byte budget but of 100 000 ``{}`` is not built into 100 000 dicts."""
    header = b'{"tiles":[' + b"{}," * 100_000 + b"{}]}"
    body = batch_body(header)
    tracemalloc.start()
    try:
        with pytest.raises(WireError, match="at most 16 tiles"):
            decode_batch(body, max_items=16, max_header_bytes=1 << 20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 3 * len(header), peak  # the header sliced and decoded to text, not 64 bytes a dict


def test_declared_payload_sizes_are_checked_before_a_payload_is_decoded() -> None:
    header = json.dumps({"tiles": [{"length": 1 << 30}]}).encode()
    body = zstandard.ZstdCompressor().compress(batch_body(header, b"\0" * (1 << 20)))
    with pytest.raises(WireError, match="declare"):
        decompress_batch(body, 1 << 20, max_items=4, max_header_bytes=1 << 16)


# -- 2. batch reads that multiply one tile ------------------------------------------------------------


async def test_a_batch_read_naming_one_tile_256_times_answers_it_once(store: MemoryTileStore, tmp_path: Path) -> None:
    """A 5 kB tiles:read naming one tile 256 times returned 256 copies (512 MiB of a 2 MiB tile)."""
    async with make_client(create_app(settings(tmp_path), store=store), **bearer("reader", "read")) as client:
        store.put(MAP, KEY, tile_bytes(1), if_none_match="*")
        request = {"tiles": [{"tx": KEY.tx, "ty": KEY.ty}] * 256}
        r = await client.post(batch_read_path(MAP), json=request, headers={"Accept-Encoding": "identity"})
        assert r.status_code == 200, r.text
        items, payloads = decode_batch(r.content)
        assert len(items) == 1 and payloads == [tile_bytes(1)]
        assert len(r.content) < 2 * TILE


async def test_a_batch_read_whose_answer_could_pass_the_cap_is_413(store: MemoryTileStore, tmp_path: Path) -> None:
    app = create_app(settings(tmp_path, max_batch_read_bytes=8 * TILE), store=store)
    async with make_client(app, **bearer("reader", "read")) as client:
        fits = {"tiles": [{"tx": i, "ty": 0} for i in range(4)]}
        assert (await client.post(batch_read_path(MAP), json=fits)).status_code == 200
        over = {"tiles": [{"tx": i, "ty": 0} for i in range(9)]}
        body = refused(await client.post(batch_read_path(MAP), json=over), 413, "response_too_large")
        assert "fewer tiles" in body["detail"]


async def test_reads_in_flight_are_bounded_by_bytes_and_shed_with_503(
    store: MemoryTileStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store.put(MAP, KEY, tile_bytes(1), if_none_match="*")
    app = create_app(settings(tmp_path, max_read_bytes_in_flight=4 * TILE, read_wait_s=0.2), store=store)
    entered, unblock = threading.Event(), threading.Event()
    get = store.get

    def slow_get(*args: Any, **kwargs: Any) -> Any:
        entered.set()
        unblock.wait(10)
        return get(*args, **kwargs)

    monkeypatch.setattr(store, "get", slow_get)
    request = {"tiles": [{"tx": KEY.tx, "ty": KEY.ty}, {"tx": 5, "ty": 5}, {"tx": 6, "ty": 6}]}
    headers = {"Accept-Encoding": "identity"}
    async with make_client(app, **bearer("reader", "read")) as client:
        first = asyncio.create_task(client.post(batch_read_path(MAP), json=request, headers=headers))
        await asyncio.to_thread(entered.wait, 5)
        second = await client.post(batch_read_path(MAP), json=request, headers=headers)
        refused(second, 503, "server_busy")
        assert second.headers["Retry-After"] == "1"
        unblock.set()
        assert (await first).status_code == 200
        assert (await client.post(batch_read_path(MAP), json=request, headers=headers)).status_code == 200  # freed


async def test_a_map_with_tiles_over_the_tile_limit_is_refused(store: MemoryTileStore, tmp_path: Path) -> None:
    """Maps with tiles up to ~64 MiB were accepted (each read of one tile a 64 MiB answer)."""
    app = create_app(settings(tmp_path, max_body_bytes=64 << 20), store=store)
    async with make_client(app, **bearer("car-1", "write")) as client:
        huge = {"resolution_m": 0.5, "tile_cells": 512, "channels": 64}  # 32 MiB a tile: under the body limit
        r = await client.put(map_path("huge"), json=huge, headers=JSON)
        assert r.status_code == 422 and "bytes" in r.json()["detail"], r.text
        largest = {"resolution_m": 0.5, "tile_cells": 256, "channels": 128}  # 16 MiB: max_tile_bytes exactly
        assert (await client.put(map_path("largest"), json=largest, headers=JSON)).status_code == 201


# -- 3. slow drips that hold upload slots ---------------------------------------------------------------


async def test_a_dripping_body_is_cut_at_the_minimum_rate(store: MemoryTileStore, tmp_path: Path) -> None:
    """One byte every 2 s held an upload slot for as long as the client liked (the stall timeout never fired)."""
    app = create_app(settings(tmp_path, auth=False, min_body_rate_bytes_s=1000, body_rate_grace_s=0.3), store=store)
    drip = Exchange([b"\0"] * 1000, pace_s=0.05)
    headers = {"content-type": TILE_MEDIA_TYPE, "if-none-match": "*", "content-length": str(TILE)}
    start = time.monotonic()
    await asyncio.wait_for(app(scope("PUT", tile_path(MAP, KEY), headers), drip.receive, drip.send), 10)
    assert drip.status == 408 and drip.json["error"] == "request_timeout" and "slower" in drip.json["detail"]
    assert time.monotonic() - start < 3
    assert store.head(MAP, KEY) is None


async def test_a_body_must_arrive_whole_within_the_deadline(store: MemoryTileStore, tmp_path: Path) -> None:
    app = create_app(settings(tmp_path, auth=False, min_body_rate_bytes_s=0, body_deadline_s=0.5), store=store)
    steady = Exchange([b"\0" * 16] * 1000, pace_s=0.01)  # never stalls, never ends in time
    headers = {"content-type": TILE_MEDIA_TYPE, "if-none-match": "*"}
    await asyncio.wait_for(app(scope("PUT", tile_path(MAP, KEY), headers), steady.receive, steady.send), 10)
    assert steady.status == 408 and "whole within" in steady.json["detail"]


async def test_one_subject_cannot_hold_every_upload_slot(store: MemoryTileStore, tmp_path: Path) -> None:
    """Two write-token connections dripping bodies held both slots: another vehicle's PUT got 503."""
    app = create_app(settings(tmp_path, max_concurrent_uploads=2, upload_wait_s=0.3), store=store)
    stalled = [Exchange([b"\0" * 10], then_block=True) for _ in range(2)]
    dripper = {
        "content-type": TILE_MEDIA_TYPE,
        "if-none-match": "*",
        **{k.lower(): v for k, v in bearer("mule").items()},
    }
    tasks = [
        asyncio.create_task(app(scope("PUT", tile_path(MAP, TileKey(i, 0)), dripper), e.receive, e.send))
        for i, e in enumerate(stalled)
    ]
    await asyncio.sleep(0.8)  # the wait for a slot (0.3 s), then the drain of its body (0.2 s)
    assert stalled[1].status == 503 and "share" in stalled[1].json["detail"]  # the mule's second: over its share
    other = Exchange([tile_bytes(1)])
    honest = {**dripper, "authorization": bearer("car-2")["Authorization"]}
    await app(scope("PUT", tile_path(MAP, KEY), honest), other.receive, other.send)
    assert other.status == 201, other.sent
    for e in stalled:
        e.release.set()
    await asyncio.gather(*tasks)


# -- 4. bodies of unauthenticated requests --------------------------------------------------------------


async def test_an_anonymous_body_is_refused_401_before_it_is_parsed(store: MemoryTileStore, tmp_path: Path) -> None:
    """``{not json`` to an admin route with no token was answered 422: it had been read and parsed."""
    async with make_client(create_app(settings(tmp_path), store=store)) as anonymous:
        r = await anonymous.post(f"{ADMIN_PREFIX}/quarantine", content=b"{not json", headers=JSON)
        refused(r, 401, "unauthorized")
        assert r.headers["WWW-Authenticate"].startswith("Bearer")
        r = await anonymous.put(map_path("new"), content=b"{not json", headers=JSON)
        refused(r, 401, "unauthorized")
        r = await anonymous.post(
            f"{ADMIN_PREFIX}/quarantine", content=b"{not json", headers={**JSON, **bearer("car-1", "write")}
        )
        refused(r, 403, "insufficient_scope")


async def test_an_anonymous_endless_body_is_not_read_into_memory(store: MemoryTileStore, tmp_path: Path) -> None:
    app = create_app(settings(tmp_path), store=store)
    endless = Exchange([b"[" * 65536] * 4, then_block=True)
    headers = {"content-type": "application/json", "content-length": str(200 * 1024)}
    await asyncio.wait_for(app(scope("POST", f"{ADMIN_PREFIX}/quarantine", headers), endless.receive, endless.send), 5)
    assert endless.status == 401 and endless.json["error"] == "unauthorized"


async def test_a_json_body_of_many_tiny_elements_is_refused_as_it_arrives(client: httpx.AsyncClient) -> None:
    """Parsing ``[{}, {}, …]`` costs ~20 bytes per byte: the elements of a JSON body are budgeted."""
    r = await client.put(map_path("m2"), content=b"[" + b"{}," * 60_000 + b"{}]", headers=JSON)
    refused(r, 413, "payload_too_large")
    assert "elements" in r.json()["detail"]
    ok = {"resolution_m": 0.5, "tile_cells": 16, "channels": 4}
    assert (await client.put(map_path("m2"), json=ok)).status_code == 201


# -- 8. a zstd body of several frames ------------------------------------------------------------------


async def test_every_zstd_frame_of_a_body_is_read(client: httpx.AsyncClient, store: MemoryTileStore) -> None:
    """Two frames were stored as the first one alone (201)."""
    first, second = compress(tile_bytes(1)), compress(tile_bytes(2))
    r = await client.put(
        tile_path(MAP, KEY),
        content=first + second,
        headers={"If-None-Match": "*", "Content-Encoding": "zstd", **OCTETS},
    )
    refused(r, 400, "invalid_tile")  # two tiles' bytes: not a tile
    assert store.head(MAP, KEY) is None
    data = tile_bytes(3)
    split = compress(data[: TILE // 2]) + compress(data[TILE // 2 :])
    r = await client.put(
        tile_path(MAP, KEY), content=split, headers={"If-None-Match": "*", "Content-Encoding": "zstd", **OCTETS}
    )
    assert r.status_code == 201, r.text
    assert store.get(MAP, KEY).data == data
    body = encode_batch([{"tx": 0, "ty": 0, "if_none_match": "*"}], [tile_bytes(4)])
    r = await client.post(
        batch_write_path(MAP), content=compress(body) + compress(body), headers={"Content-Encoding": "zstd", **BATCH}
    )
    refused(r, 400, "invalid_batch")
    assert store.head(MAP, TileKey(0, 0)) is None


# -- 9. logs and error codes ---------------------------------------------------------------------------


def test_a_token_in_a_query_string_is_not_logged(store: MemoryTileStore, tmp_path: Path) -> None:
    s = settings(tmp_path, access_log=True, log_level="info")
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    with ThreadedServer(create_app(s, store=store), s) as server:
        keep = Keep()
        logging.getLogger("uvicorn.access").addHandler(keep)
        try:
            secret = bearer("car-1", "write")["Authorization"].split()[1]
            r = httpx.get(f"{server.url}{map_path(MAP)}?access_token={secret}&x=1")
            assert r.status_code == 401
            deadline = time.monotonic() + 5
            while not records and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            logging.getLogger("uvicorn.access").removeHandler(keep)
    assert records and all(secret not in line for line in records), records
    assert any("access_token=REDACTED" in line for line in records), records


async def test_an_unparsable_json_body_has_a_documented_code(client: httpx.AsyncClient) -> None:
    """``PUT /v1/maps/zz`` with 50 000 ``[`` answered ``http_error``, which docs/api.md does not list."""
    r = await client.put(map_path("zz"), content=b"[" * 50_000, headers=JSON)
    assert r.status_code in (400, 422) and r.json()["error"] == "invalid_request", r.text
    documented = Path(__file__).parents[2].joinpath("docs", "api.md").read_text()
    assert "`http_error`" not in documented
