"""End to end through a real uvicorn on 127.0.0.1 (``python -m nmp.server`` subprocesses).

A2 conditional semantics, A3 concurrent read-modify-write without lost updates, A5 SIGKILL during
writes, A8 the store read back by plain zarr.
"""

from __future__ import annotations

import hashlib
import os
import random
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import zarr

from nmp.contract.api import Commit, CommitLog, ErrorBody, commits_path, map_path, tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import decode_tile, encode_tile
from nmp.server.storage import read_tile_with_zarr
from tests.support import LiveServer

pytestmark = pytest.mark.e2e

CONFIG = {"resolution_m": 0.3, "tile_cells": 16, "channels": 4}
SHAPE = (4, 16, 16)
IDENTITY = {"Accept-Encoding": "identity"}
BODY_LIMIT = 256 * 1024


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    live = LiveServer(tmp_path_factory.mktemp("e2e") / "store", extra_args=("--max-body-bytes", str(BODY_LIMIT)))
    live.start()
    yield live
    live.stop()


@pytest.fixture
def http(server: LiveServer) -> Iterator[httpx.Client]:
    with server.client(timeout=10.0) as client:
        yield client


def make_map(http: httpx.Client, map_id: str) -> str:
    r = http.put(map_path(map_id), json=CONFIG)
    assert r.status_code in (200, 201), r.text
    return map_id


def payload(value: float) -> bytes:
    return encode_tile(np.full(SHAPE, value, dtype=np.float16))


def all_commits(http: httpx.Client, map_id: str, **params: int) -> list[Commit]:
    out: list[Commit] = []
    after: int | None = 0
    while after is not None:
        page = CommitLog.model_validate(http.get(commits_path(map_id), params={**params, "after": after}).json())
        out += page.commits
        after = page.next_after
    return out


def assert_chain(commits: list[Commit]) -> None:
    """Each tile's log is a chain: the first commit creates, every later one is based on the one before."""
    by_tile: dict[tuple[int, int], list[Commit]] = {}
    for c in commits:
        by_tile.setdefault((c.tx, c.ty), []).append(c)
    for log in by_tile.values():
        assert log[0].base_etag is None
        for earlier, later in zip(log, log[1:]):
            assert later.base_etag == earlier.etag, "fork in the commit chain"
        assert len({c.etag for c in log}) == len(log)


# -- A2 ------------------------------------------------------------------------------------------


def test_conditional_requests_follow_rfc_9110(http: httpx.Client, server: LiveServer) -> None:
    m = make_map(http, "a2-conditional")
    url = tile_path(m, TileKey(-1, 4))

    assert http.get(url).status_code == 404
    r = http.put(url, content=payload(1))
    assert r.status_code == 428 and ErrorBody.model_validate(r.json()).error == "precondition_required"
    r = http.put(url, content=payload(1), headers={"If-Match": "*"})
    assert r.status_code == 412  # nothing to match yet
    r = http.put(url, content=payload(1), headers={"If-None-Match": "*"})
    assert r.status_code == 201
    v1 = r.headers["ETag"]
    assert v1.startswith('"') and not v1.startswith("W/")

    r = http.get(url, headers=IDENTITY)
    assert r.status_code == 200 and r.content == payload(1) and r.headers["ETag"] == v1
    for held in (v1, f"W/{v1}", f'"other", {v1}'):
        r = http.get(url, headers={"If-None-Match": held, **IDENTITY})
        assert r.status_code == 304 and r.content == b"" and r.headers["ETag"] == v1
    r = http.head(url, headers=IDENTITY)
    assert r.status_code == 200 and r.content == b"" and r.headers["ETag"] == v1
    assert int(r.headers["Content-Length"]) == len(payload(1))

    r = http.put(url, content=payload(2), headers={"If-None-Match": "*"})
    assert r.status_code == 412 and r.headers["ETag"] == v1 and r.json()["etag"] == v1
    r = http.put(url, content=payload(2), headers={"If-Match": f"W/{v1}"})  # If-Match compares strongly
    assert r.status_code == 412
    r = http.put(url, content=payload(2), headers={"If-Match": v1, **server.auth_headers("car-2", "write")})
    assert r.status_code == 200
    v2 = r.headers["ETag"]
    r = http.put(url, content=payload(3), headers={"If-Match": v1})  # stale
    assert r.status_code == 412 and r.headers["ETag"] == v2 and ErrorBody.model_validate(r.json()).etag == v2
    assert http.get(url, headers=IDENTITY).content == payload(2)
    r = http.get(url, headers={"If-None-Match": v1, **IDENTITY})
    assert r.status_code == 200 and r.headers["ETag"] == v2

    log = all_commits(http, m)
    assert [(c.base_etag, c.etag) for c in log] == [(None, v1), (v1, v2)]
    assert log[1].writer == "car-2" and log[0].writer == "test-client"  # the tokens' subjects

    # refusals are JSON, leave the tile alone, and the connection stays usable
    for body, status in ((b"\0" * (BODY_LIMIT + 1), 413), (payload(1)[:-2], 400)):
        r = http.put(url, content=body, headers={"If-Match": v2})
        assert r.status_code == status and ErrorBody.model_validate(r.json()).detail
    assert http.get(url, headers=IDENTITY).headers["ETag"] == v2


def test_a_second_server_on_the_same_store_refuses_to_start(server: LiveServer, tmp_path: Path) -> None:
    second = LiveServer(server.store, startup_timeout_s=15)
    second.log_path = tmp_path / "second.log"
    with pytest.raises(RuntimeError, match="in use"):
        second.start()
    assert server.client().get("/healthz").status_code == 200


def test_zstd_round_trip_over_http(http: httpx.Client) -> None:
    m = make_map(http, "a2-zstd")
    url = tile_path(m, TileKey(0, 0))
    etag = http.put(url, content=payload(1), headers={"If-None-Match": "*"}).headers["ETag"]
    r = http.get(url)  # httpx asks for zstd by default and decodes it
    assert r.headers["Content-Encoding"] == "zstd" and r.content == payload(1)
    assert r.headers["ETag"] != etag
    assert http.put(url, content=payload(2), headers={"If-Match": r.headers["ETag"]}).status_code == 200


# -- A3 ------------------------------------------------------------------------------------------


def test_concurrent_read_modify_write_loses_no_update(http: httpx.Client, server: LiveServer) -> None:
    writers, increments = 16, 50
    m = make_map(http, "a3-counter")
    url = tile_path(m, TileKey(3, -3))
    assert http.put(url, content=payload(0), headers={"If-None-Match": "*"}).status_code == 201
    grid_shape = SHAPE
    conflicts = [0] * writers
    failures: list[BaseException] = []
    start = threading.Barrier(writers)

    def writer(n: int) -> None:
        try:
            with server.client(timeout=30.0, subject=f"car-{n}", scope="write", headers=IDENTITY) as client:
                start.wait()
                done = 0
                while done < increments:
                    r = client.get(url)
                    tile = np.frombuffer(r.content, dtype="<f2").reshape(grid_shape) + np.float16(1)
                    w = client.put(url, content=encode_tile(tile), headers={"If-Match": r.headers["ETag"]})
                    if w.status_code == 200:
                        done += 1
                    elif w.status_code == 412:  # rebase: fetch the new version, re-apply, retry
                        conflicts[n] += 1
                        # One tile takes ~10 ms per read-modify-write here, so 16 writers spread
                        # their retries over ~0.5 s; a shorter window mostly buys more 412s.
                        time.sleep(random.uniform(0, 0.5))
                    else:
                        raise AssertionError(f"unexpected {w.status_code}: {w.text}")
        except BaseException as exc:  # surfaced in the main thread
            failures.append(exc)

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not failures, failures[0]

    final = http.get(url, headers=IDENTITY)
    assert (np.frombuffer(final.content, dtype="<f2") == writers * increments).all()
    log = all_commits(http, m)
    assert len(log) == writers * increments + 1
    assert_chain(log)
    assert log[-1].etag == final.headers["ETag"]
    assert log[-1].sha256 == hashlib.sha256(final.content).hexdigest()
    assert sum(conflicts) > 0  # the test did exercise contention
    assert {c.writer for c in log[1:]} == {f"car-{n}" for n in range(writers)}


# -- A5 ------------------------------------------------------------------------------------------


class _CrashWriter(threading.Thread):
    """Writes random tiles to its own keys until told to stop or the server dies under it."""

    def __init__(self, server: LiveServer, map_id: str, own: list[TileKey], acked: dict, seed: int) -> None:
        super().__init__()
        self.server, self.map_id, self.own, self.acked = server, map_id, own, acked
        self.rng = np.random.default_rng(seed)
        self.stop = threading.Event()
        self.acks = 0
        self.failure: BaseException | None = None

    def run(self) -> None:
        try:
            with self.server.client(timeout=5.0, subject=self.name, scope="write", headers=IDENTITY) as client:
                while not self.stop.is_set():
                    for key in self.own:
                        data = encode_tile(self.rng.standard_normal(SHAPE))
                        etag = self.acked[key]
                        cond = {"If-Match": etag} if etag else {"If-None-Match": "*"}
                        try:
                            r = client.put(tile_path(self.map_id, key), content=data, headers=cond)
                        except httpx.TransportError:
                            return  # the server died under us; this PUT may or may not have committed
                        assert r.status_code in (200, 201), r.text
                        self.acked[key] = r.headers["ETag"]
                        self.acks += 1
        except BaseException as exc:  # surfaced in the main thread
            self.failure = exc


def test_sigkill_during_writes_leaves_every_tile_at_a_committed_version(tmp_path: Path) -> None:
    server = LiveServer(tmp_path / "store").start()
    try:
        with server.client(timeout=10.0) as http:
            m = make_map(http, "a5-crash")
        keys = [TileKey(tx, ty) for tx in (-1, 0) for ty in (-1, 0, 1)]
        acked: dict[TileKey, str | None] = dict.fromkeys(keys)
        for crash in range(3):
            writers = [_CrashWriter(server, m, keys[n::3], acked, seed=10 * crash + n) for n in range(3)]
            for w in writers:
                w.start()
            deadline = time.monotonic() + 20
            while sum(w.acks for w in writers) < 30 + 7 * crash and time.monotonic() < deadline:
                time.sleep(0.002)
            server.kill()  # SIGKILL mid-stream: some PUTs are in flight
            for w in writers:
                w.stop.set()
                w.join()
                assert w.failure is None, w.failure
            server.start()  # same store, same port; recovery runs before /healthz answers

            with server.client(timeout=10.0) as http:
                log = all_commits(http, m)
                assert_chain(log)
                head = {TileKey(c.tx, c.ty): c for c in log}
                for key in keys:
                    r = http.get(tile_path(m, key), headers=IDENTITY)
                    if acked[key] is None and key not in head:
                        assert r.status_code == 404
                        continue
                    assert r.status_code == 200
                    commit = head[key]
                    # bytes and ETag are exactly the head commit's
                    assert r.headers["ETag"] == commit.etag
                    assert hashlib.sha256(r.content).hexdigest() == commit.sha256
                    # the head is the last acknowledged write, or the one that was in flight
                    assert commit.etag == acked[key] or commit.base_etag == acked[key]
                    acked[key] = commit.etag
                    assert encode_tile(read_tile_with_zarr(server.store, m, key)) == r.content
        assert not list(server.store.rglob("*.partial"))
        assert zarr.open(str(server.store), mode="r")[f"{m}/prior"].dtype == np.float16
    finally:
        server.stop()


# -- A8 ------------------------------------------------------------------------------------------


def test_plain_zarr_open_reads_what_get_returns(http: httpx.Client, server: LiveServer) -> None:
    m = make_map(http, "a8-zarr")
    rng = np.random.default_rng(8)
    keys = [TileKey(0, 0), TileKey(-3, 2), TileKey(5, -1)]
    for key in keys:
        data = encode_tile(rng.standard_normal(SHAPE))
        assert http.put(tile_path(m, key), content=data, headers={"If-None-Match": "*"}).status_code == 201
    array = zarr.open(str(server.store), mode="r")[f"{m}/prior"]  # the running server's store
    attrs = array.attrs["nmp"]
    t, off = attrs["tile_cells"], attrs["tile_origin_offset"]
    assert array.chunks == SHAPE and array.dtype == np.float16
    for key in keys:
        got = http.get(tile_path(m, key), headers=IDENTITY).content
        i0, j0 = (key.ty + off) * t, (key.tx + off) * t
        via_zarr = array[:, i0 : i0 + t, j0 : j0 + t]
        assert encode_tile(via_zarr) == got
        assert np.array_equal(via_zarr, decode_tile(got, _grid()))
    i0, j0 = (9 + off) * t, (9 + off) * t
    assert not array[:, i0 : i0 + t, j0 : j0 + t].any()  # never written: the empty prior


def _grid():
    from nmp.contract.api import MapConfig

    return MapConfig(**CONFIG).grid()


def test_live_server_fixture_restarts_on_the_same_url(live_server: LiveServer) -> None:
    with live_server.client() as http:
        m = make_map(http, "fixture")
        etag = http.put(tile_path(m, TileKey(1, 1)), content=payload(1), headers={"If-None-Match": "*"}).headers["ETag"]
    url = live_server.url
    live_server.kill()
    with pytest.raises(httpx.TransportError):
        httpx.get(url + "/healthz", timeout=1.0)
    live_server.start()
    assert live_server.url == url and live_server.starts == 2
    with live_server.client() as http:
        assert http.head(tile_path(m, TileKey(1, 1)), headers=IDENTITY).headers["ETag"] == etag
    assert (live_server.store / "nmp-meta.sqlite3").exists()


# -- several worker processes on one store ------------------------------------------------------


def _worker_cpu_s(server: LiveServer) -> dict[int, float]:
    """CPU seconds used so far by each worker process of ``server`` (``--workers``), by pid."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == server.process.pid and b"spawn_main" in cmdline:  # ppid; not the resource tracker
            out[int(stat.parent.name)] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def test_concurrent_read_modify_write_across_workers_loses_no_update(tmp_path: Path) -> None:
    """The contention test of A3 against ``--workers 3``: the tile's writes are decided where every worker sees them."""
    server = LiveServer(tmp_path / "store", extra_args=("--workers", "3")).start()
    try:
        before = _worker_cpu_s(server)
        assert len(before) == 3
        with server.client(timeout=10.0) as http:
            test_concurrent_read_modify_write_loses_no_update(http, server)
        after = _worker_cpu_s(server)
        busy = [pid for pid in before if after.get(pid, 0) - before[pid] > 0.2]
        assert len(busy) >= 2, (before, after)  # the requests were spread over the workers
    finally:
        server.stop()
