"""A full disk and failing storage: 507/503 with Retry-After, never 500; reads keep serving; outcomes are said.

Faults are injected into a real Zarr store: SQLite's own "database or disk is full" (a page cap,
``PRAGMA max_page_count``), and ENOSPC from the chunk writes (zarr's ``LocalStore`` file writer) or
from the fsyncs after them.  ``test_disk_full_on_a_tmpfs`` does the same with a real full file
system where this machine lets the test mount one.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import threading
import time
import uuid
from collections.abc import AsyncIterator, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
import zarr.storage._local as zarr_local

from nmp.contract.api import (
    BATCH_MEDIA_TYPE,
    IDEMPOTENCY_HEADER,
    TILE_MEDIA_TYPE,
    MapConfig,
    batch_write_path,
    map_path,
    tile_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_batch
from nmp.server.app import create_app
from nmp.server.errors import InsufficientStorage, OutcomeUnknown
from nmp.server.settings import ServerSettings
from nmp.server.storage import ZarrTileStore, read_tile_with_zarr
from nmp.server.storage import zarr_store as zarr_backend
from tests.support import LiveServer
from tests.support.store_suite import CONFIG, MAP, tile_bytes

KEY = TileKey(2, -3)
OCTETS = {"Content-Type": TILE_MEDIA_TYPE}


def settings(**overrides: Any) -> ServerSettings:
    return ServerSettings(**{"backend": "memory", "auth": False, **overrides})


@pytest.fixture
def store(tmp_path: Path) -> Iterator[ZarrTileStore]:
    with ZarrTileStore(tmp_path / "store") as s:
        s.create_map(MAP, CONFIG)
        yield s


@pytest.fixture
async def client(store: ZarrTileStore) -> AsyncIterator[httpx.AsyncClient]:
    app = create_app(settings(), store=store)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as c:
        yield c


def _enospc(*args: Any, **kwargs: Any) -> None:
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@contextmanager
def chunks_full(monkeypatch: pytest.MonkeyPatch, where: str = "write") -> Iterator[None]:
    """Chunk files cannot be written ("write": before the rename) or synced ("fsync": after it)."""
    with monkeypatch.context() as patch:
        if where == "write":
            patch.setattr(zarr_local, "_put", _enospc)  # zarr's own chunk writes
            patch.setattr(zarr_backend, "_fill", _enospc)  # the store's staged writes (into slots made ahead)
        else:
            patch.setattr(zarr_backend, "_fsync", _enospc)
        yield


@contextmanager
def metadata_full(store: ZarrTileStore) -> Iterator[None]:
    """SQLite cannot grow the database: every insert of a payload fails with SQLITE_FULL."""
    store._query("VACUUM")  # no free pages left to reuse
    (pages,) = store._query("PRAGMA page_count")[0]
    store._query(f"PRAGMA max_page_count = {pages}")
    try:
        yield
    finally:
        store._query("PRAGMA max_page_count = 1073741823")


async def put(client: httpx.AsyncClient, value: float, etag: str | None, key: str | None = None) -> httpx.Response:
    cond = {"If-Match": etag} if etag else {"If-None-Match": "*"}
    idem = {IDEMPOTENCY_HEADER: key} if key else {}
    return await client.put(tile_path(MAP, KEY), content=tile_bytes(value), headers={**cond, **idem, **OCTETS})


def unavailable(r: httpx.Response, status: int, code: str) -> None:
    assert r.status_code == status, r.text
    assert r.json()["error"] == code and r.json()["detail"]
    assert int(r.headers["Retry-After"]) > 0


async def committed(client: httpx.AsyncClient, store: ZarrTileStore) -> tuple[str, bytes]:
    r = await client.get(tile_path(MAP, KEY), headers={"Accept-Encoding": "identity"})
    assert r.status_code == 200, r.text
    return r.headers["ETag"], r.content


BIG = MapConfig(resolution_m=0.5, tile_cells=32, channels=8)  # 16 KiB tiles: an intent needs new pages


async def test_full_metadata_refuses_writes_with_507_and_changes_nothing(
    client: httpx.AsyncClient, store: ZarrTileStore
) -> None:
    store.create_map("big", BIG)
    url = tile_path("big", KEY)
    r = await client.put(url, content=tile_bytes(1, BIG), headers={"If-None-Match": "*", **OCTETS})
    v1 = r.headers["ETag"]
    with metadata_full(store):
        r = await client.put(
            url, content=tile_bytes(2, BIG), headers={"If-Match": v1, IDEMPOTENCY_HEADER: "k2", **OCTETS}
        )
        unavailable(r, 507, "insufficient_storage")
        got = await client.get(url, headers={"Accept-Encoding": "identity"})  # reads keep serving
        assert (got.headers["ETag"], got.content) == (v1, tile_bytes(1, BIG))
        assert len(store.commits("big")) == 1 and store._query("SELECT count(*) FROM intents") == [(0,)]
        # a batch: the tile fails on its own, the response says when to come back
        body = encode_batch([{"tx": KEY.tx, "ty": KEY.ty, "if_match": v1}], [tile_bytes(3, BIG)])
        r = await client.post(batch_write_path("big"), content=body, headers={"Content-Type": BATCH_MEDIA_TYPE})
        assert r.status_code == 200 and r.json()["tiles"][0]["status"] == 507 and int(r.headers["Retry-After"]) > 0
        assert len(store.commits("big")) == 1
    # space is back: the same write now commits
    r = await client.put(url, content=tile_bytes(2, BIG), headers={"If-Match": v1, IDEMPOTENCY_HEADER: "k2", **OCTETS})
    assert r.status_code == 200 and len(store.commits("big")) == 2


async def test_a_commit_that_cannot_be_written_is_outcome_unknown(
    client: httpx.AsyncClient, store: ZarrTileStore
) -> None:
    """The intent fits but the commit does not (SQLite full after step 2): unknown, then learned."""
    v1 = (await put(client, 1, None)).headers["ETag"]
    with metadata_full(store):
        r = await put(client, 2, v1, key="k2")
        if r.status_code == 507:
            pytest.skip("this SQLite had no room for the intent either")  # covered by the test above
        unavailable(r, 503, "outcome_unknown")
        assert "out of space" in r.json()["detail"]  # the cause, not a ROLLBACK error hiding it
        assert await committed(client, store) == (v1, tile_bytes(1))
    r = await put(client, 2, v1, key="k2")
    assert r.status_code == 200 and [c.etag for c in store.commits(MAP)] == [v1, r.headers["ETag"]]


async def test_a_chunk_that_cannot_be_written_is_outcome_unknown_then_learned(
    client: httpx.AsyncClient, store: ZarrTileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    v1 = (await put(client, 1, None)).headers["ETag"]
    with chunks_full(monkeypatch):
        # The intent is durable, the chunk is not written: the write may still commit (roll-forward).
        unavailable(await put(client, 2, v1, key="k2"), 503, "outcome_unknown")
        assert await committed(client, store) == (v1, tile_bytes(1))  # the last committed version
        unavailable(await put(client, 2, v1, key="k2"), 503, "outcome_unknown")  # still unknown
        unavailable(await put(client, 3, v1, key="k3"), 507, "insufficient_storage")  # another write: not stored
        assert [c.etag for c in store.commits(MAP)] == [v1]
    # Space is back: the retry with the same key learns the real outcome: committed, once.
    r = await put(client, 2, v1, key="k2")
    assert r.status_code == 200, r.text
    assert await committed(client, store) == (r.headers["ETag"], tile_bytes(2))
    assert [c.etag for c in store.commits(MAP)] == [v1, r.headers["ETag"]]


async def test_a_batch_learns_a_pending_outcome_by_its_idempotency_keys(
    client: httpx.AsyncClient, store: ZarrTileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    v1 = (await put(client, 1, None)).headers["ETag"]
    item = {"tx": KEY.tx, "ty": KEY.ty, "if_match": v1, "idempotency_key": "batch-k2"}
    body = encode_batch([item], [tile_bytes(2)])
    headers = {"Content-Type": BATCH_MEDIA_TYPE}
    with chunks_full(monkeypatch):
        r = await client.post(batch_write_path(MAP), content=body, headers=headers)
        assert r.status_code == 200 and int(r.headers["Retry-After"]) > 0
        assert r.json()["tiles"][0]["status"] == 503 and r.json()["tiles"][0]["error"].startswith("outcome_unknown")
    again = await client.post(batch_write_path(MAP), content=body, headers=headers)
    result = again.json()["tiles"][0]
    assert result["status"] == 200 and "Retry-After" not in again.headers
    assert [c.etag for c in store.commits(MAP)] == [v1, result["etag"]]  # applied once


async def test_a_failed_fsync_after_the_rename_never_pairs_bytes_with_the_wrong_etag(
    client: httpx.AsyncClient, store: ZarrTileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    v1 = (await put(client, 1, None)).headers["ETag"]
    with chunks_full(monkeypatch, "fsync"):
        unavailable(await put(client, 2, v1, key="k2"), 503, "outcome_unknown")
        r = await client.get(tile_path(MAP, KEY), headers={"Accept-Encoding": "identity"})
        # the chunk holds the pending bytes now: serving them as v1 would lie, so "later", never a 500
        if r.status_code == 200:
            assert (r.headers["ETag"], r.content) == (v1, tile_bytes(1))
        else:
            unavailable(r, 503, "storage_unavailable")
    etag, data = await committed(client, store)
    assert data == tile_bytes(2) and etag == store.commits(MAP)[-1].etag != v1


async def test_a_failed_map_creation_leaves_no_folder(
    client: httpx.AsyncClient, store: ZarrTileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = {"resolution_m": 0.5, "tile_cells": 16, "channels": 4}
    for where in ("write", "fsync"):
        with chunks_full(monkeypatch, where):
            r = await client.put(map_path("new-map"), json=config, headers={"Content-Type": "application/json"})
            unavailable(r, 507, "insufficient_storage")
        assert not (store.root / "new-map").exists() and store.map_ids() == [MAP]
    assert (await client.put(map_path("new-map"), json=config, headers={"Content-Type": "application/json"})).is_success


def test_the_store_opens_while_full_and_settles_once_space_is_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "store"
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        with chunks_full(monkeypatch):
            with pytest.raises(OutcomeUnknown):
                store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
    with chunks_full(monkeypatch):  # restart while the disk is still full
        with ZarrTileStore(root) as store:
            assert store.recovery.intents_pending == 1 and store.recovery.intents_rolled_forward == 0
            got = store.get(MAP, KEY)
            assert got is not None and (got.etag, got.data) == (v1.etag, tile_bytes(1))
            with pytest.raises(OutcomeUnknown):
                store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
            with pytest.raises(InsufficientStorage):
                store.put(MAP, KEY, tile_bytes(3), if_match=v1.etag, idempotency_key="k3")
    with ZarrTileStore(root) as store:  # space is back: a clean start rolls the write forward, once
        assert store.recovery.intents_rolled_forward == 1 and store.recovery.intents_pending == 0
        replay, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
        assert [c.etag for c in store.commits(MAP)] == [v1.etag, replay.etag]
        assert read_tile_with_zarr(root, MAP, KEY).tobytes() == tile_bytes(2)


async def test_a_write_slower_than_the_deadline_is_outcome_unknown(store: ZarrTileStore) -> None:
    app = create_app(settings(write_timeout_s=0.2), store=store)
    real_put = store.put
    release = threading.Event()

    def slow_put(*args: Any, **kwargs: Any) -> Any:
        release.wait(5)  # e.g. a disk that stalls, or a long wait for the tile's lock
        return real_put(*args, **kwargs)

    store.put = slow_put  # type: ignore[method-assign]
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as client:
        unavailable(await put(client, 1, None, key="slow"), 503, "outcome_unknown")
        release.set()
        deadline = time.monotonic() + 5
        while not store.commits(MAP) and time.monotonic() < deadline:  # the write goes on and commits
            time.sleep(0.02)
        r = await put(client, 1, None, key="slow")  # the same write again: its real outcome
        assert r.status_code == 201 and r.headers["ETag"] == store.commits(MAP)[0].etag
        assert len(store.commits(MAP)) == 1


# -- a real full file system ----------------------------------------------------------------------


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 12 MiB tmpfs (needs root and mount); skipped where it cannot be mounted."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(mnt)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(path: Path) -> Path:
    """Write a file until the file system is full; it is the space that deleting it gives back."""
    filler = path / f"filler-{uuid.uuid4().hex}"
    with filler.open("wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


@pytest.mark.e2e
def test_disk_full_on_a_tmpfs(tmpfs: Path, tmp_path: Path) -> None:
    """nmp-server on a full disk: 507/503 only, reads serve, it restarts while full and once space is back."""
    server = LiveServer(tmpfs / "store")
    server.log_path = tmp_path / "server.log"  # not on the disk that fills up
    server.start()
    try:
        config = {"resolution_m": 0.5, "tile_cells": 32, "channels": 8}  # 16 KiB tiles
        with server.client() as http:
            assert http.put(map_path(MAP), json=config).status_code == 201
            nbytes = 8 * 32 * 32 * 2
            keys = [TileKey(i, 0) for i in range(4)]
            etags = {}
            for i, k in enumerate(keys):
                r = http.put(tile_path(MAP, k), content=bytes([i]) * nbytes, headers={"If-None-Match": "*", **OCTETS})
                assert r.status_code == 201, r.text
                etags[k] = r.headers["ETag"]
            filler = _fill(tmpfs)
            statuses = []
            for i, k in enumerate(keys * 3):
                body = bytes([100 + i]) * nbytes
                r = http.put(
                    tile_path(MAP, k),
                    content=body,
                    headers={"If-Match": etags[k], IDEMPOTENCY_HEADER: f"w{i}", **OCTETS},
                )
                statuses.append(r.status_code)
                assert r.status_code in (200, 503, 507), r.text
                if r.status_code == 200:  # SQLite or the page cache found room after all
                    etags[k] = r.headers["ETag"]
                else:
                    assert r.json()["error"] in ("insufficient_storage", "outcome_unknown", "storage_unavailable")
                    assert "Retry-After" in r.headers
            assert any(s in (503, 507) for s in statuses), statuses
            created = http.put(map_path("another"), json=config)
            assert created.status_code in (201, 507), created.text
            left = created.status_code == 507 and (server.store / "another").exists()
            assert not left, f"{created.text}\n{server.log_tail()}"  # a failed creation leaves no folder
            for k in keys:  # reads keep serving a committed version, with its own ETag
                r = http.get(tile_path(MAP, k), headers={"Accept-Encoding": "identity"})
                if r.status_code == 200:
                    assert hashlib.sha256(r.content).hexdigest()[:16] in r.headers["ETag"]
                else:
                    assert r.status_code == 503, r.text
        server.stop()
        server.start()  # restarts while the disk is still full
        with server.client() as http:
            assert http.get("/healthz").status_code == 200
            assert http.get(f"/v1/maps/{MAP}/tiles").status_code == 200
        filler.unlink()
        server.restart()
        with server.client(headers=OCTETS) as http:
            for k in keys:  # space is back: every write works, every tile is its head commit
                head = http.get(tile_path(MAP, k), headers={"Accept-Encoding": "identity"})
                r = http.put(tile_path(MAP, k), content=b"\0" * nbytes, headers={"If-Match": head.headers["ETag"]})
                assert r.status_code == 200, r.text
            log = http.get(f"/v1/maps/{MAP}/commits", params={"limit": 1000}).json()["commits"]
        assert "Traceback" not in server.log_path.read_text()
    finally:
        server.stop()
    heads = {}
    for c in log:
        heads[(c["tx"], c["ty"])] = c
    for k in keys:
        stored = read_tile_with_zarr(tmpfs / "store", MAP, k).tobytes()
        assert hashlib.sha256(stored).hexdigest() == heads[(k.tx, k.ty)]["sha256"]
