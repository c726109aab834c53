"""Immutable version objects of the Zarr store: written once, referenced (never copied) by the
metadata, hard-linked as the current chunk, checked against their SHA-256 when read, and made in
place from a store of the older layout (payloads in SQLite)."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from nmp.server.errors import StorageError
from nmp.server.storage import ZarrTileStore
from nmp.server.storage.zarr_store import META_FILENAME, OBJECTS_DIR, read_tile_with_zarr
from tests.support.store_suite import CONFIG, KEY, MAP, tile_bytes


@pytest.fixture
def store(tmp_path: Path) -> Iterator[ZarrTileStore]:
    with ZarrTileStore(tmp_path / "store", history_versions=3) as s:
        s.create_map(MAP, CONFIG)
        yield s


def _write(store: ZarrTileStore, values: list[float]) -> list[str]:
    etags: list[str] = []
    for v in values:
        cond = {"if_match": etags[-1]} if etags else {"if_none_match": True}
        etags.append(store.put(MAP, KEY, tile_bytes(v), **cond)[0].etag)
    return etags


def test_every_version_is_an_object_and_the_metadata_holds_references(store: ZarrTileStore) -> None:
    etags = _write(store, [1, 2, 3, 4, 5])
    rows = store._query("SELECT etag, length(payload), nbytes FROM versions ORDER BY version")
    assert [r[0] for r in rows] == etags[-4:]  # the head and 3 before it
    assert all(n == 0 and size == len(tile_bytes(1)) for _, n, size in rows)  # references, no bytes
    store.drain_deletes()  # dropped versions' objects are deleted in the background
    objects = sorted(p.name for p in (store.root / OBJECTS_DIR / MAP).iterdir())
    assert objects == sorted(f"{KEY.tx}.{KEY.ty}.{e.strip(chr(34))}.zst" for e in etags[-4:])  # the oldest dropped
    head = store._object_path(MAP, KEY, etags[-1])
    chunk = store._chunk_path(MAP, KEY)
    assert head.stat().st_ino == chunk.stat().st_ino  # the chunk is a hard link of the current version
    assert np.array_equal(read_tile_with_zarr(store.root, MAP, KEY), _array(5))
    for value, etag in zip([2, 3, 4, 5], etags[-4:]):
        assert store.version(MAP, KEY, etag).data == tile_bytes(value)
        assert store.read_version(MAP, KEY, etag, zstd=True).data == store._object_path(MAP, KEY, etag).read_bytes()
    assert store.version(MAP, KEY, etags[0]) is None


def _array(value: float) -> np.ndarray:
    return np.full((CONFIG.channels, CONFIG.tile_cells, CONFIG.tile_cells), value, np.float16)


def test_an_object_once_written_is_never_rewritten(store: ZarrTileStore) -> None:
    etags = _write(store, [1, 2])
    first = store._object_path(MAP, KEY, etags[0])
    before = (first.stat().st_ino, first.stat().st_mtime_ns, first.read_bytes())
    store.put(MAP, KEY, tile_bytes(3), if_match=etags[1])
    after = (first.stat().st_ino, first.stat().st_mtime_ns, first.read_bytes())
    assert before == after


@pytest.mark.parametrize("history", [0, 3])
def test_a_corrupt_version_object_is_detected_not_served(tmp_path: Path, history: int) -> None:
    with ZarrTileStore(tmp_path / "s", history_versions=history) as store:
        store.create_map(MAP, CONFIG)
        etags = _write(store, [1, 2])
    target = tmp_path / "s" / OBJECTS_DIR / MAP / f"{KEY.tx}.{KEY.ty}.{etags[-1].strip(chr(34))}.zst"
    with ZarrTileStore(tmp_path / "s", history_versions=history) as store:  # nothing held in memory
        data = bytearray(target.read_bytes())
        good = store._codecs[MAP].encode(tile_bytes(7))  # valid zstd of other bytes: only the hash tells
        with open(target, "r+b") as f:  # rewritten in place (the very thing the server never does)
            f.write(good if len(good) <= len(data) else data[::-1])
            f.truncate()
        for zstd in (False, True):
            with pytest.raises(StorageError, match="corrupt"):
                store.read(MAP, KEY, zstd=zstd)
            with pytest.raises(StorageError, match="corrupt"):
                store.read_version(MAP, KEY, etags[-1], zstd=zstd)


def _downgrade(root: Path) -> None:
    """Make a store look like schema 4: kept payloads in SQLite, no version objects."""
    with ZarrTileStore(root) as store:
        rows = store._query("SELECT map_id, tx, ty, etag FROM versions")
        payloads = [(store.version(m, type(KEY)(tx, ty), etag).data, m, tx, ty, etag) for m, tx, ty, etag in rows]
    db = sqlite3.connect(root / META_FILENAME)
    db.executemany("UPDATE versions SET payload = ? WHERE map_id = ? AND tx = ? AND ty = ? AND etag = ?", payloads)
    db.execute("PRAGMA user_version = 4")
    db.commit()
    db.close()
    for p in (root / OBJECTS_DIR).rglob("*"):
        if p.is_file():
            p.unlink()


def test_a_store_of_the_older_layout_upgrades_in_place_verified(tmp_path: Path) -> None:
    root = tmp_path / "old"
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        etags = _write(store, [1, 2, 3])
    _downgrade(root)
    with ZarrTileStore(root) as store:
        assert store.upgraded == 3  # the head's chunk linked, the two versions before it written
        assert store._query("SELECT count(*) FROM versions WHERE length(payload) > 0") == [(0,)]
        assert store._query("PRAGMA user_version") == [(5,)]
        assert store.get(MAP, KEY).data == tile_bytes(3) and store.get(MAP, KEY).etag == etags[-1]
        for value, etag in zip([1, 2, 3], etags):
            assert store.version(MAP, KEY, etag).data == tile_bytes(value)
        assert np.array_equal(read_tile_with_zarr(root, MAP, KEY), _array(3))
        v4, _ = store.put(MAP, KEY, tile_bytes(4), if_match=etags[-1])  # the chain continues
    with ZarrTileStore(root) as store:
        assert store.upgraded == 0  # idempotent
        assert store.get(MAP, KEY).etag == v4.etag


def test_a_corrupt_chunk_of_the_older_layout_is_not_made_an_object(tmp_path: Path) -> None:
    root = tmp_path / "old"
    with ZarrTileStore(root, history_versions=0) as store:  # no kept payload to repair it from
        store.create_map(MAP, CONFIG)
        _write(store, [1])
        chunk = store._chunk_path(MAP, KEY)
    _downgrade(root)
    chunk.write_bytes(b"not zstd")
    with ZarrTileStore(root, history_versions=0) as store:
        assert store.upgraded == 0
        with pytest.raises(StorageError, match="corrupt"):
            store.get(MAP, KEY)
