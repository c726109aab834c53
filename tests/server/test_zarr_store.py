"""The Zarr backend: the shared suite, plus persistence, crash recovery and plain-zarr readability."""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zarr

from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile
from nmp.server.errors import OutcomeUnknown, StorageError
from nmp.server.storage import ZarrTileStore, read_tile_with_zarr
from nmp.server.storage.base import validate_payload
from nmp.server.storage.zarr_store import META_FILENAME, SLOT_PREFIX
from tests.support.store_suite import CONFIG, KEY, MAP, TileStoreSuite, tile_bytes


class TestZarrTileStore(TileStoreSuite):
    @pytest.fixture
    def store(self, tmp_path: Path) -> Iterator[ZarrTileStore]:
        with ZarrTileStore(tmp_path / "store") as store:
            yield store


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return tmp_path / "store"


def _crash_after(step: str):
    """A stand-in for ``_roll_forward`` that dies after the intent (step 2) or after the chunk (step 3)."""

    def roll_forward(self: ZarrTileStore, intent_id: int, write) -> None:
        if step == "chunk":
            tile = validate_payload(write.data, self._configs[write.map_id])
            self._arrays[write.map_id][self._region(write.map_id, write.key)] = tile
        raise OSError("simulated crash")

    return roll_forward


def test_everything_persists_across_reopen(root: Path) -> None:
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        store.create_map("by-a-model", CONFIG.model_copy(update={"model": "nmp-0123456789abcdef"}))
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True, writer="w", idempotency_key="k")
        v2, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
    with ZarrTileStore(root) as store:
        assert store.recovery.intents_rolled_forward == 0
        assert store.map_config(MAP) == CONFIG
        assert store.map_config("by-a-model").model == "nmp-0123456789abcdef"
        got = store.get(MAP, KEY)
        assert got is not None and got.data == tile_bytes(2) and got.etag == v2.etag
        assert [c.etag for c in store.commits(MAP)] == [v1.etag, v2.etag]
        # the idempotency record survives too
        replay, created = store.put(MAP, KEY, tile_bytes(1), if_none_match=True, writer="w", idempotency_key="k")
        assert replay.etag == v1.etag and created
        v3, _ = store.put(MAP, KEY, tile_bytes(3), if_match=v2.etag)
        assert v3.etag not in (v1.etag, v2.etag)


@pytest.mark.parametrize("crash", ["intent", "chunk"])
def test_recovery_rolls_a_planted_intent_forward(root: Path, crash: str, monkeypatch: pytest.MonkeyPatch) -> None:
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        with monkeypatch.context() as patch:
            patch.setattr(ZarrTileStore, "_roll_forward", _crash_after(crash))
            with pytest.raises(StorageError):
                store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, writer="crasher")
        # "crash": close without settling; the intent row is all that is left
        store._unsettled.clear()
    with ZarrTileStore(root) as store:
        assert store.recovery.intents_rolled_forward == 1
        got = store.get(MAP, KEY)
        assert got is not None and got.data == tile_bytes(2)
        log = store.commits(MAP)
        assert [c.base_etag for c in log] == [None, v1.etag]
        assert log[-1].etag == got.etag and log[-1].writer == "crasher"
        assert log[-1].sha256 == hashlib.sha256(got.data).hexdigest()
        assert store._query("SELECT count(*) FROM intents") == [(0,)]


def test_a_failed_apply_is_settled_before_the_next_access(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        with monkeypatch.context() as patch:
            patch.setattr(ZarrTileStore, "_roll_forward", _crash_after("chunk"))
            with pytest.raises(StorageError):
                store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
        got = store.get(MAP, KEY)  # rolls the intent forward first
        assert got is not None and got.data == tile_bytes(2)
        assert store.commits(MAP)[-1].etag == got.etag


def test_a_write_killed_before_its_publish_is_published_from_its_slot_at_the_next_start(
    root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Staged writes fill slots made ahead (no tile in their names): recovery finds each one's tile by the row
    that names it, publishes what committed and deletes what did not, and the slots no write filled."""
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        with monkeypatch.context() as patch:
            patch.setattr(ZarrTileStore, "_publish_own", lambda *args: None)  # killed after its COMMIT
            v2, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
        committed = store._query("SELECT source FROM heads")[0][0]
        assert committed.startswith(SLOT_PREFIX) and (store._pending / committed).stat().st_size > 0
        torn = store._pending / store._slots.take()  # filled, never committed (killed before its group commit)
        torn.write_bytes(b"half a chunk")
        free = [p for p in store._pending.iterdir() if p.stat().st_size == 0]
        assert free  # made ahead, never filled
        store._slots._free.clear()  # "kill": a clean stop would delete the free slots itself
    with ZarrTileStore(root) as store:
        assert not any(store._pending.iterdir())  # published, deleted, deleted
        got = store.get(MAP, KEY)
        assert got is not None and got.data == tile_bytes(2) and got.etag == v2.etag
        assert encode_tile(read_tile_with_zarr(root, MAP, KEY)) == tile_bytes(2)  # what plain zarr reads
        assert store._object_path(MAP, KEY, v2.etag).is_file()


def test_orphan_partial_files_are_swept(root: Path) -> None:
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    chunk_dir = next((root / MAP / "prior" / "c").rglob("*")).parent
    orphans = [chunk_dir / "12.0123abcd.partial", root / MAP / "zarr.json.ffff.partial"]
    for p in orphans:
        p.write_bytes(b"torn")
    with ZarrTileStore(root) as store:
        assert store.recovery.partial_files_removed == 2
        assert store.get(MAP, KEY).data == tile_bytes(1)
    assert not any(p.exists() for p in orphans)


def test_plain_zarr_reads_the_same_bytes(root: Path) -> None:
    rng = np.random.default_rng(0)
    keys = [KEY, TileKey(0, 0), TileKey(-1, -1), TileKey(5, -7)]
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        for k in keys:
            store.put(MAP, k, encode_tile(rng.standard_normal(CONFIG.grid().tile_shape)), if_none_match=True)
        expected = {k: store.get(MAP, k).data for k in keys}
    group = zarr.open(str(root), mode="r")
    array = group[f"{MAP}/prior"]
    assert array.dtype == np.float16 and array.chunks == (4, 16, 16)
    t, off = array.attrs["nmp"]["tile_cells"], array.attrs["nmp"]["tile_origin_offset"]
    for k in keys:
        i0, j0 = (k.ty + off) * t, (k.tx + off) * t
        assert encode_tile(array[:, i0 : i0 + t, j0 : j0 + t]) == expected[k]
        assert encode_tile(read_tile_with_zarr(root, MAP, k)) == expected[k]
    # a never-written tile reads as the empty prior
    assert not read_tile_with_zarr(root, MAP, TileKey(3, 3)).any()
    # (not array.nchunks_initialized: zarr-python walks every key of the 8192 × 8192 chunk grid for it)
    assert len([k for k in (root / MAP / "prior" / "c").rglob("*") if k.is_file()]) == len(keys)


def test_one_server_per_store(root: Path) -> None:
    with ZarrTileStore(root):
        with pytest.raises(StorageError, match="in use"):
            ZarrTileStore(root)
    ZarrTileStore(root).close()  # the lock goes with the first store


def test_metadata_lives_beside_the_hierarchy(root: Path) -> None:
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
    assert (root / META_FILENAME).is_file()
    assert zarr.open_group(str(root), mode="r").attrs["nmp"]["layout"] == "nmp-prior-v1"


def test_every_acknowledged_write_waited_for_a_wal_fsync_that_began_after_its_commit(
    root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SQLite runs with ``synchronous=NORMAL``: a COMMIT only writes the WAL. The store fsyncs the WAL itself,
    outside the write lock (so the next group commits meanwhile), and answers a write only after an fsync of
    the WAL that started after its COMMIT returned: what a power cut cannot take back."""
    events: list[tuple[str, float, float]] = []  # (what, start, end)
    lock = threading.Lock()
    real_commit, real_sync = ZarrTileStore._commit_group, ZarrTileStore._sync_wal

    def commit_group(self: ZarrTileStore, batch) -> None:
        real_commit(self, batch)
        with lock:
            events.extend(("commit", e.request.idempotency_key.rpartition("\x1f")[2], time.monotonic()) for e in batch)

    def sync_wal(self: ZarrTileStore) -> None:
        start = time.monotonic()
        real_sync(self)
        with lock:
            events.append(("sync", start, time.monotonic()))

    monkeypatch.setattr(ZarrTileStore, "_commit_group", commit_group)
    monkeypatch.setattr(ZarrTileStore, "_sync_wal", sync_wal)
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        keys = [TileKey(i, 0) for i in range(8)]
        answered: dict[str, float] = {}

        def writer(i: int) -> None:
            etag = None
            for n in range(6):
                name = f"w{i}-{n}"
                kw = {"if_match": etag} if etag else {"if_none_match": True}
                etag = store.put(MAP, keys[i], tile_bytes(n), idempotency_key=name, **kw)[0].etag
                answered[name] = time.monotonic()

        threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        # NORMAL (1), on the write connection: the store's own fsync is the durability
        assert store._connection().execute("PRAGMA synchronous").fetchone()[0] == 1
    committed = {name: at for what, name, at in events if what == "commit"}
    syncs = [(start, end) for what, start, end in events if what == "sync"]
    assert len(answered) == 48 and set(answered) <= set(committed)
    late = [n for n, at in answered.items() if not any(committed[n] <= s and e <= at for s, e in syncs)]
    assert late == []


def test_a_failed_wal_fsync_answers_outcome_unknown_and_the_write_is_kept(
    root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)

        def broken(self: ZarrTileStore) -> None:
            raise OSError(5, "Input/output error")

        with monkeypatch.context() as m:
            m.setattr(ZarrTileStore, "_sync_wal", broken)
            with pytest.raises(OutcomeUnknown, match="Idempotency-Key"):
                store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
        replay, created = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
        assert not created and store.get(MAP, KEY).data == tile_bytes(2)  # committed: the retry learns it
        assert [c.etag for c in store.commits(MAP)] == [v1.etag, replay.etag]
