"""The default :class:`TileStore`: tile bytes in a Zarr v3 hierarchy, versions and the commit log in SQLite.

Layout of the store directory (docs/storage.md has the full story)::

    <store>/zarr.json                  root group; attributes["nmp"] describe the layout
    <store>/<map_id>/zarr.json         one group per map; attributes["nmp"]["config"]
    <store>/<map_id>/prior/zarr.json   one array per map layer, shape C × N·T × N·T, float16, fill 0
    <store>/<map_id>/prior/c/0/<cy>/<cx>   one chunk (C, T, T) per written tile, zstd
    <store>/nmp-meta.sqlite3           maps, heads (current ETag per tile), commits, intents, versions (WAL)

Tile ``(tx, ty)`` is chunk ``(0, ty + OFFSET, tx + OFFSET)`` with ``OFFSET`` = ``TILE_COORD_LIMIT``
(stored as ``tile_origin_offset`` in the array attributes), because Zarr indices start at 0 and
tile coordinates may be negative.  A missing chunk reads as the fill value: the empty prior.

A write, under the tile's lock (crash-safety argument in docs/storage.md):

1. check the conditions against the head row in SQLite (done by :meth:`TileStore.put`);
2. durably insert an *intent* row carrying the payload;
3. write the chunk through zarr (``LocalStore``: temp file + rename) and fsync it and its folders;
4. in one SQLite transaction append the commit, move the head, delete the intent, keep the bytes
   in ``versions`` (the newest ``history_versions + 1`` per tile: what quarantine can restore); then ack.

Opening the store rolls every intent forward (rewrites its chunk from the stored payload and
commits it) and deletes orphan ``*.partial`` files, before any request is served.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import logging
import os
import shutil
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from time import sleep  # (not `import time`: commit rows have a `time` field)

import numpy as np
import zarr
from zarr.codecs import ZstdCodec
from zarr.storage import LocalStore

from contract.api import Commit, MapConfig, MapInfo
from contract.geometry import TileKey
from contract.wire import encode_tile
from server.errors import (
    InsufficientStorage,
    MapConfigConflict,
    NmpServerError,
    OutcomeUnknown,
    StorageError,
    StorageUnavailable,
)
from server.storage.base import (
    TILE_COORD_LIMIT,
    HeadRecord,
    PendingWrite,
    TileHead,
    TileRange,
    TileStore,
    TileVersion,
    check_map_id,
    validate_payload,
)

log = logging.getLogger(__name__)

META_FILENAME = "nmp-meta.sqlite3"
ARRAY_NAME = "prior"
LAYOUT = "nmp-prior-v1"
OFFSET = TILE_COORD_LIMIT
_TILES_PER_SIDE = 2 * TILE_COORD_LIMIT

_SCHEMA = """
CREATE TABLE IF NOT EXISTS maps (
    map_id TEXT PRIMARY KEY,
    config TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS heads (
    map_id TEXT NOT NULL, tx INTEGER NOT NULL, ty INTEGER NOT NULL,
    version INTEGER NOT NULL, etag TEXT NOT NULL, sha256 TEXT NOT NULL, nbytes INTEGER NOT NULL,
    PRIMARY KEY (map_id, ty, tx)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS commits (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    map_id TEXT NOT NULL, tx INTEGER NOT NULL, ty INTEGER NOT NULL,
    base_etag TEXT, etag TEXT NOT NULL, writer TEXT NOT NULL, time REAL NOT NULL,
    sha256 TEXT NOT NULL, idempotency_key TEXT, observations TEXT
);
CREATE INDEX IF NOT EXISTS commits_by_map ON commits (map_id, seq);
CREATE INDEX IF NOT EXISTS commits_by_tile ON commits (map_id, tx, ty, seq);
CREATE INDEX IF NOT EXISTS commits_by_writer ON commits (map_id, writer, seq);
CREATE UNIQUE INDEX IF NOT EXISTS commits_by_idempotency_key
    ON commits (map_id, tx, ty, idempotency_key) WHERE idempotency_key IS NOT NULL;
CREATE TABLE IF NOT EXISTS intents (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    map_id TEXT NOT NULL, tx INTEGER NOT NULL, ty INTEGER NOT NULL,
    version INTEGER NOT NULL, base_etag TEXT, etag TEXT NOT NULL, sha256 TEXT NOT NULL,
    writer TEXT NOT NULL, time REAL NOT NULL, idempotency_key TEXT, payload BLOB NOT NULL, observations TEXT
);
CREATE TABLE IF NOT EXISTS versions (
    id INTEGER PRIMARY KEY,
    map_id TEXT NOT NULL, tx INTEGER NOT NULL, ty INTEGER NOT NULL,
    version INTEGER NOT NULL, etag TEXT NOT NULL, sha256 TEXT NOT NULL, payload BLOB NOT NULL
);
CREATE UNIQUE INDEX IF NOT EXISTS versions_by_tile ON versions (map_id, tx, ty, version);
"""
# 1: the first schema.  2: commits and intents record the writer's observation ids ("<run>:<ranges>").
_SCHEMA_VERSION = 2
# Columns newer than a store's tables: CREATE TABLE IF NOT EXISTS leaves an existing table as it
# is, so opening an older store adds them (NULL in old rows: "the write named no observations").
_ADDED_COLUMNS = (("commits", "observations", "TEXT"), ("intents", "observations", "TEXT"))
_COMMIT_COLUMNS = "seq, map_id, tx, ty, base_etag, etag, writer, time, sha256, observations"


@dataclass(frozen=True)
class RecoveryReport:
    """What opening the store had to repair after an unclean stop."""

    intents_rolled_forward: int = 0
    partial_files_removed: int = 0
    intents_pending: int = 0  # could not be rolled forward yet (disk full, I/O error): settled on next access


def _storage_failure(exc: BaseException, doing: str) -> StorageError:
    """A failed disk or SQLite operation as the error a client can act on: 507 when full, else 503."""
    if isinstance(exc, StorageError):  # already classified: add what we were doing
        return type(exc)(f"{doing}: {exc.detail}")
    full = (isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)) or (
        isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
    )
    if full:
        return InsufficientStorage(f"{doing}: the store is out of space ({exc}); nothing was stored")
    return StorageUnavailable(f"{doing}: {type(exc).__name__}: {exc}")


def _remove_tree(path: Path, tries: int = 5) -> None:
    """Remove a half-made map folder.  Zarr writes a node's metadata files concurrently: when one
    fails, the others may still be landing (and recreate their folders), so look again after a moment."""
    for _ in range(tries):
        shutil.rmtree(path, ignore_errors=True)
        sleep(0.05)
        if not path.exists():
            return
    log.warning("could not remove %s after a failed map creation", path)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_up(path: Path, top: Path) -> None:
    """fsync ``path`` and every folder from its parent up to ``top`` (so renames and new folders persist)."""
    _fsync(path)
    for parent in path.parents:
        _fsync(parent)
        if parent == top:
            break


def _commit_from_row(row: tuple) -> Commit:
    seq, map_id, tx, ty, base_etag, etag, writer, time, sha256, observations = row
    return Commit(
        seq=seq,
        map_id=map_id,
        tx=tx,
        ty=ty,
        base_etag=base_etag,
        etag=etag,
        writer=writer,
        time=datetime.fromtimestamp(time, UTC),
        sha256=sha256,
        observations=observations,
    )


class ZarrTileStore(TileStore):
    """Zarr v3 on local disk + SQLite metadata.  Opening it recovers from any crash; one process per store."""

    def __init__(self, root: str | Path, *, zstd_level: int = 3, history_versions: int = 8) -> None:
        super().__init__(history_versions=history_versions)
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._zstd_level = zstd_level
        self._lock_fd = self._lock_store_dir()
        self._db_lock = threading.Lock()
        self._maps_lock = threading.Lock()
        self._configs: dict[str, MapConfig] = {}
        self._arrays: dict[str, zarr.Array] = {}
        self._unsettled: dict[tuple[str, TileKey], int] = {}  # intents whose apply failed at runtime
        self._unsettled_keys: dict[tuple[str, TileKey], str | None] = {}  # their idempotency keys
        self._db: sqlite3.Connection | None = None
        try:
            self._zstore = LocalStore(self.root)
            self._root_group = self._open_root_group()
            self._db = self._open_db()
            for map_id, config_json in self._query("SELECT map_id, config FROM maps"):
                self._configs[map_id] = MapConfig.model_validate_json(config_json)
                self._arrays[map_id] = self._open_array(map_id)
            self.recovery = self._recover()
        except BaseException:
            self.close()
            raise
        if self.recovery != RecoveryReport():
            log.warning("store %s recovered after an unclean stop: %s", self.root, self.recovery)

    @property
    def durable(self) -> bool:
        return True

    # -- opening and closing -------------------------------------------------------------------

    def _lock_store_dir(self) -> int:
        # Two servers on one store would each serialise writes only among their own requests.
        fd = os.open(self.root, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StorageError(f"store {self.root} is in use by another server process") from None
        return fd

    def _release_lock(self) -> None:
        if self._lock_fd >= 0:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = -1

    def _open_root_group(self) -> zarr.Group:
        group = zarr.open_group(store=self._zstore, mode="a", zarr_format=3)
        if "nmp" not in group.attrs:
            group.attrs["nmp"] = {
                "layout": LAYOUT,
                "maps": f"one group per map, holding the array {ARRAY_NAME!r}",
                "metadata": f"{META_FILENAME} (SQLite: tile versions and the commit log)",
            }
            _fsync_up(self.root / "zarr.json", self.root)
        return group

    def _open_db(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.root / META_FILENAME, isolation_level=None, check_same_thread=False)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")  # a commit that returned is on disk
        db.execute("PRAGMA foreign_keys=ON")
        (version,) = db.execute("PRAGMA user_version").fetchone()
        if version not in range(_SCHEMA_VERSION + 1):
            raise StorageError(
                f"{self.root / META_FILENAME} has schema version {version}, expected at most {_SCHEMA_VERSION}"
                " (written by a newer server?)"
            )
        db.executescript(_SCHEMA)
        for table, column, kind in _ADDED_COLUMNS:  # idempotent: a crash between two of them is harmless
            if column not in {row[1] for row in db.execute(f"PRAGMA table_info({table})")}:
                db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")
        if version != _SCHEMA_VERSION:  # a write: skipped when current, so a full disk does not stop a start
            db.execute(f"PRAGMA user_version={_SCHEMA_VERSION}")
        return db

    def close(self) -> None:
        with self._db_lock:
            if self._db is not None:
                self._db.close()
                self._db = None
        self._release_lock()

    # -- SQLite helpers ------------------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        if self._db is None:
            raise StorageError(f"store {self.root} is closed")
        return self._db

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._db_lock:
            try:
                return self._connection().execute(sql, args).fetchall()
            except sqlite3.Error as exc:
                raise _storage_failure(exc, "metadata query failed") from exc

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        with self._db_lock:
            db = self._connection()
            try:
                db.execute("BEGIN IMMEDIATE")
                try:
                    yield db
                except BaseException:
                    if db.in_transaction:  # SQLite may have rolled back already (SQLITE_FULL does)
                        db.execute("ROLLBACK")
                    raise
                db.execute("COMMIT")
            except sqlite3.Error as exc:
                # A COMMIT that failed (disk full) can leave the transaction open: every later BEGIN
                # would fail "within a transaction" until a restart.
                if db.in_transaction:
                    try:
                        db.execute("ROLLBACK")
                    except sqlite3.Error:
                        pass
                raise _storage_failure(exc, "metadata transaction failed") from exc

    # -- maps ----------------------------------------------------------------------------------

    def _array_path(self, map_id: str) -> str:
        return f"{map_id}/{ARRAY_NAME}"

    def _open_array(self, map_id: str) -> zarr.Array:
        try:
            array = zarr.open_array(store=self._zstore, path=self._array_path(map_id), mode="r+", zarr_format=3)
        except Exception as exc:  # zarr raises several types for a missing or broken node
            raise StorageError(f"map {map_id!r} is in the metadata but its array cannot be opened: {exc}") from exc
        # A written all-zero tile still gets a chunk: "stored" must mean "has a chunk" for readers too.
        return array.with_config({"write_empty_chunks": True})

    def create_map(self, map_id: str, config: MapConfig) -> bool:
        check_map_id(map_id)  # never a name of the store's own files (zarr.json, nmp-meta.sqlite3-wal, …)
        with self._maps_lock:
            existing = self._configs.get(map_id)
            if existing is not None:
                if existing != config:
                    raise MapConfigConflict(
                        f"map {map_id!r} exists with {existing.model_dump()}, not {config.model_dump()}"
                    )
                return False
            map_dir = self.root / map_id
            fresh = not map_dir.exists()
            try:
                array = self._create_map_nodes(map_id, config)
                with self._transaction() as db:
                    db.execute(
                        "INSERT INTO maps (map_id, config, created) VALUES (?, ?, ?)",
                        (map_id, config.model_dump_json(), datetime.now(UTC).timestamp()),
                    )
            except Exception as exc:
                failure = _storage_failure(exc, f"creating map {map_id!r} failed")
                # No row ⇒ no map: leave no folder behind either.  A full disk rolls the insert back;
                # only another failure (an I/O error at COMMIT) needs a look whether the row made it.
                if fresh and (isinstance(failure, InsufficientStorage) or not self._map_row_may_exist(map_id)):
                    _remove_tree(map_dir)
                raise failure from exc
            self._arrays[map_id] = array
            self._configs[map_id] = config  # last: a map is visible to requests once it is complete
            return True

    def _map_row_may_exist(self, map_id: str) -> bool:
        try:
            return bool(self._query("SELECT 1 FROM maps WHERE map_id = ?", (map_id,)))
        except NmpServerError:
            return True  # cannot tell: keep the folder rather than risk a row without its array

    def _create_map_nodes(self, map_id: str, config: MapConfig) -> zarr.Array:
        """The map's group and array, fsynced and opened.

        Nodes before the row: a crash in between leaves nodes without a row, which the next create
        overwrites (no row ⇒ no commits ⇒ nothing to lose).
        """
        t, c = config.tile_cells, config.channels
        group = self._root_group.create_group(
            map_id,
            overwrite=True,
            attributes={
                "nmp": {"map_id": map_id, "config": config.model_dump()},
            },
        )
        group.create_array(
            ARRAY_NAME,
            shape=(c, _TILES_PER_SIDE * t, _TILES_PER_SIDE * t),
            chunks=(c, t, t),
            dtype="float16",
            fill_value=0,
            compressors=ZstdCodec(level=self._zstd_level),
            dimension_names=("channel", "y", "x"),
            attributes={
                "nmp": {
                    "layout": LAYOUT,
                    "resolution_m": config.resolution_m,
                    "tile_cells": t,
                    "channels": c,
                    "tile_origin_offset": OFFSET,
                    "tile_to_chunk": "tile (tx, ty) is chunk (0, ty + tile_origin_offset, tx + tile_origin_offset)",
                    "cell_origin_offset": OFFSET * t,
                    "cell_to_index": "cell (i, j) is index [:, i + cell_origin_offset, j + cell_origin_offset]",
                    "axes": "y = cell row i (north), x = cell column j (east); metres = index × resolution_m",
                    "missing_chunk": "the empty prior (all zeros), never written",
                }
            },
        )
        map_dir = self.root / map_id
        _fsync_up(map_dir / ARRAY_NAME / "zarr.json", self.root)
        _fsync(map_dir / "zarr.json")
        return self._open_array(map_id)

    def map_config(self, map_id: str) -> MapConfig | None:
        return self._configs.get(map_id)

    def get_map(self, map_id: str) -> MapInfo | None:
        config = self._configs.get(map_id)
        if config is None:
            return None
        ((tiles, nbytes),) = self._query("SELECT count(*), total(nbytes) FROM heads WHERE map_id = ?", (map_id,))
        ((commits,),) = self._query("SELECT count(*) FROM commits WHERE map_id = ?", (map_id,))
        return MapInfo(map_id=map_id, config=config, tiles=tiles, bytes=int(nbytes), commits=commits)

    def map_ids(self) -> list[str]:
        return sorted(self._configs)

    # -- tiles: reads --------------------------------------------------------------------------

    def _region(self, map_id: str, key: TileKey) -> tuple[slice, slice, slice]:
        t = self._configs[map_id].tile_cells
        i0, j0 = (key.ty + OFFSET) * t, (key.tx + OFFSET) * t
        return slice(None), slice(i0, i0 + t), slice(j0, j0 + t)

    def _read_chunk(self, map_id: str, key: TileKey) -> bytes:
        try:
            return encode_tile(self._arrays[map_id][self._region(map_id, key)])
        except Exception as exc:
            raise _storage_failure(exc, f"reading tile {key} of map {map_id!r} failed") from exc

    def get(self, map_id: str, key: TileKey) -> TileVersion | None:
        self.require_config(map_id)
        # Under the tile's lock: between a chunk write and its commit, bytes and head disagree.
        with self._tile_locks.hold(map_id, key):
            try:
                self._settle(map_id, key)
            except NmpServerError:
                # A write the store cannot finish yet (disk full): serve the last committed version,
                # if the chunk still holds it, rather than fail the read.
                return self._last_committed(map_id, key)
            head = self._head_row(map_id, key)
            if head is None:
                return None
            return TileVersion(self._read_chunk(map_id, key), head.etag, head.sha256)

    def _last_committed(self, map_id: str, key: TileKey) -> TileVersion | None:
        """The head version of a tile whose pending intent could not be settled, checked by its hash."""
        head = self._head_row(map_id, key)
        if head is None:
            return None  # only the pending write would create it
        data = self._read_chunk(map_id, key)
        if hashlib.sha256(data).hexdigest() == head.sha256:
            return TileVersion(data, head.etag, head.sha256)
        # The chunk already holds the pending write's bytes (its commit is what failed): the bytes of
        # the head version may still be in the history (``versions``).  Not self.version(): it locks.
        kept = self._query(
            "SELECT payload FROM versions WHERE map_id = ? AND tx = ? AND ty = ? AND etag = ? AND sha256 = ?",
            (map_id, key.tx, key.ty, head.etag, head.sha256),
        )
        if not kept:
            raise StorageUnavailable(
                f"tile {key} of map {map_id!r} has a write that the store cannot complete yet, and its chunk "
                "no longer holds the last committed version: retry later"
            )
        return TileVersion(bytes(kept[0][0]), head.etag, head.sha256)

    def head(self, map_id: str, key: TileKey) -> str | None:
        self.require_config(map_id)
        rows = self._query("SELECT etag FROM heads WHERE map_id = ? AND ty = ? AND tx = ?", (map_id, key.ty, key.tx))
        return rows[0][0] if rows else None

    def version(self, map_id: str, key: TileKey, etag: str) -> TileVersion | None:
        self.require_config(map_id)
        rows = self._query(
            "SELECT payload, sha256 FROM versions WHERE map_id = ? AND tx = ? AND ty = ? AND etag = ?",
            (map_id, key.tx, key.ty, etag),
        )
        if rows:
            return TileVersion(bytes(rows[0][0]), etag, rows[0][1])
        return super().version(map_id, key, etag)  # the current version of a store written before history

    def list_tiles(self, map_id: str, bbox: TileRange | None = None) -> list[TileHead]:
        self.require_config(map_id)
        sql = "SELECT tx, ty, etag, sha256, nbytes FROM heads WHERE map_id = ?"
        args: tuple = (map_id,)
        if bbox is not None:
            sql += " AND ty BETWEEN ? AND ? AND tx BETWEEN ? AND ?"
            args += (bbox.ty0, bbox.ty1, bbox.tx0, bbox.tx1)
        rows = self._query(sql + " ORDER BY ty, tx", args)
        return [TileHead(TileKey(tx, ty), etag, sha, n) for tx, ty, etag, sha, n in rows]

    def commits(
        self,
        map_id: str,
        *,
        tile: TileKey | None = None,
        writer: str | None = None,
        run: str | None = None,
        after: int = 0,
        limit: int = 100,
    ) -> list[Commit]:
        self.require_config(map_id)
        sql = f"SELECT {_COMMIT_COLUMNS} FROM commits WHERE map_id = ? AND seq > ?"
        args: tuple = (map_id, after)
        if tile is not None:
            sql += " AND tx = ? AND ty = ?"
            args += (tile.tx, tile.ty)
        if writer is not None:
            sql += " AND writer = ?"
            args += (writer,)
        if run is not None:  # "<run>:" is a prefix of the canonical text; substr is exact (LIKE ignores case)
            sql += " AND substr(observations, 1, ?) = ?"
            args += (len(run) + 1, f"{run}:")
        return [_commit_from_row(r) for r in self._query(sql + " ORDER BY seq LIMIT ?", (*args, limit))]

    # -- tiles: the write protocol (tile lock held) --------------------------------------------

    def _head_record(self, map_id: str, key: TileKey) -> HeadRecord | None:
        self._settle(map_id, key)
        return self._head_row(map_id, key)

    def _head_row(self, map_id: str, key: TileKey) -> HeadRecord | None:
        rows = self._query(
            "SELECT version, etag, sha256 FROM heads WHERE map_id = ? AND ty = ? AND tx = ?", (map_id, key.ty, key.tx)
        )
        return HeadRecord(*rows[0]) if rows else None

    def _commit_by_idempotency_key(self, map_id: str, key: TileKey, idempotency_key: str) -> Commit | None:
        self._settle(map_id, key, idempotency_key=idempotency_key)
        rows = self._query(
            f"SELECT {_COMMIT_COLUMNS} FROM commits WHERE map_id = ? AND tx = ? AND ty = ? AND idempotency_key = ?",
            (map_id, key.tx, key.ty, idempotency_key),
        )
        return _commit_from_row(rows[0]) if rows else None

    def _apply(self, write: PendingWrite) -> None:
        # (2) the intent, durable before the chunk is touched.  If this fails (507, 503) nothing is stored.
        with self._transaction() as db:
            intent_id = db.execute(
                "INSERT INTO intents (map_id, tx, ty, version, base_etag, etag, sha256, writer, time,"
                " idempotency_key, payload, observations) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    write.map_id,
                    write.key.tx,
                    write.key.ty,
                    write.version,
                    write.base_etag,
                    write.etag,
                    write.sha256,
                    write.writer,
                    write.time.timestamp(),
                    write.idempotency_key,
                    write.data,
                    write.observations,
                ),
            ).lastrowid
        try:
            self._roll_forward(intent_id, write)  # (3) and (4)
        except Exception as exc:
            # The intent stays; the next access to this tile (or the next start) rolls it forward.
            # So the write may yet commit: the client must not be told it failed.
            self._unsettled[(write.map_id, write.key)] = intent_id
            self._unsettled_keys[(write.map_id, write.key)] = write.idempotency_key
            cause = _storage_failure(exc, "completing the write failed").detail
            raise OutcomeUnknown(
                f"tile {write.key} of map {write.map_id!r}: the write was recorded but not committed ({cause}); "
                "it commits when the store can: retry with the same Idempotency-Key to learn the outcome"
            ) from exc

    def _roll_forward(self, intent_id: int, write: PendingWrite) -> None:
        """Steps (3) and (4): idempotent, so recovery can repeat them after a crash at any point."""
        tile = validate_payload(write.data, self._configs[write.map_id])
        array = self._arrays[write.map_id]
        cy, cx = write.key.ty + OFFSET, write.key.tx + OFFSET
        chunk = self.root / self._array_path(write.map_id) / array.metadata.encode_chunk_key((0, cy, cx))
        replacing = chunk.exists()
        array[self._region(write.map_id, write.key)] = tile
        # The rename changed the chunk's folder; folders further up only changed if they were created.
        _fsync_up(chunk, chunk.parent if replacing else self.root / write.map_id)
        with self._transaction() as db:
            db.execute(
                "INSERT INTO commits (map_id, tx, ty, base_etag, etag, writer, time, sha256, idempotency_key,"
                " observations) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    write.map_id,
                    write.key.tx,
                    write.key.ty,
                    write.base_etag,
                    write.etag,
                    write.writer,
                    write.time.timestamp(),
                    write.sha256,
                    write.idempotency_key,
                    write.observations,
                ),
            )
            db.execute(
                "INSERT INTO heads (map_id, tx, ty, version, etag, sha256, nbytes) VALUES (?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT (map_id, ty, tx) DO UPDATE SET"
                " version = excluded.version, etag = excluded.etag, sha256 = excluded.sha256, nbytes = excluded.nbytes",
                (write.map_id, write.key.tx, write.key.ty, write.version, write.etag, write.sha256, len(write.data)),
            )
            db.execute("DELETE FROM intents WHERE id = ?", (intent_id,))
            self._keep_version(db, write)

    def _keep_version(self, db: sqlite3.Connection, write: PendingWrite) -> None:
        """Keep the committed bytes; drop versions more than ``history_versions`` before it (same transaction)."""
        tile = (write.map_id, write.key.tx, write.key.ty)
        if self.history_versions:
            db.execute(
                "INSERT OR REPLACE INTO versions (map_id, tx, ty, version, etag, sha256, payload)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (*tile, write.version, write.etag, write.sha256, write.data),
            )
        db.execute(
            "DELETE FROM versions WHERE map_id = ? AND tx = ? AND ty = ? AND version < ?",
            (*tile, write.version - self.history_versions),
        )

    def _load_intent(self, intent_id: int) -> PendingWrite:
        rows = self._query(
            "SELECT map_id, tx, ty, version, base_etag, etag, sha256, writer, time, idempotency_key, payload,"
            " observations FROM intents WHERE id = ?",
            (intent_id,),
        )
        if not rows:
            raise StorageError(f"intent {intent_id} vanished")
        map_id, tx, ty, version, base_etag, etag, sha, writer, time, idem, payload, observations = rows[0]
        return PendingWrite(
            map_id=map_id,
            key=TileKey(tx, ty),
            data=bytes(payload),
            sha256=sha,
            version=version,
            etag=etag,
            base_etag=base_etag,
            writer=writer,
            idempotency_key=idem,
            time=datetime.fromtimestamp(time, UTC),
            observations=observations,
        )

    def _settle(self, map_id: str, key: TileKey, *, idempotency_key: str | None = None) -> None:
        """Roll forward the tile's intent whose apply failed earlier, if any (tile lock held).

        Raises 503 ``outcome_unknown`` if it still fails and the caller is the retry of that very write
        (same idempotency key); otherwise 507/503: the caller's own request stored nothing.
        """
        intent_id = self._unsettled.get((map_id, key))
        if intent_id is None:
            return
        try:
            self._recover_intent(intent_id)
        except Exception as exc:
            if type(exc) is StorageError:
                raise  # the metadata contradicts itself: not a passing condition
            failure = _storage_failure(exc, f"tile {key} of map {map_id!r} has a write the store cannot complete")
            if idempotency_key is not None and self._unsettled_keys.get((map_id, key)) == idempotency_key:
                raise OutcomeUnknown(f"{failure.detail}: that write is still pending, retry later") from exc
            raise failure from exc
        del self._unsettled[(map_id, key)]
        self._unsettled_keys.pop((map_id, key), None)

    def _recover_intent(self, intent_id: int) -> None:
        write = self._load_intent(intent_id)
        if write.map_id not in self._configs:
            raise StorageError(f"intent {intent_id} is for unknown map {write.map_id!r}")
        rows = self._query(
            "SELECT etag FROM heads WHERE map_id = ? AND ty = ? AND tx = ?", (write.map_id, write.key.ty, write.key.tx)
        )
        current = rows[0][0] if rows else None
        if current != write.base_etag:
            # Impossible while one process serialises each tile; refuse to guess rather than fork the chain.
            raise StorageError(
                f"intent {intent_id} for tile {write.key} of {write.map_id!r} is based on {write.base_etag}, "
                f"but the head is {current}: the metadata was modified outside the server"
            )
        self._roll_forward(intent_id, write)

    def _recover(self) -> RecoveryReport:
        # LocalStore's temp files of writes that a kill interrupted; zarr listings would return them.
        # First: on a full disk they may be the space the roll-forward needs.
        removed = 0
        for partial in self.root.rglob("*.partial"):
            if partial.is_file():
                partial.unlink(missing_ok=True)
                removed += 1
        done = pending = 0
        for intent_id, map_id, tx, ty, idem in self._query(
            "SELECT id, map_id, tx, ty, idempotency_key FROM intents ORDER BY id"
        ):
            try:
                self._recover_intent(intent_id)
                done += 1
            except Exception as exc:
                if type(exc) is StorageError:
                    raise  # the metadata contradicts itself: refuse to guess
                # A full or failing disk must not keep the server from serving reads: the tile keeps
                # its last committed version and the intent is retried on its next access.
                log.warning("intent %d of tile (%d, %d) of %r stays pending: %s", intent_id, tx, ty, map_id, exc)
                self._unsettled[(map_id, TileKey(tx, ty))] = intent_id
                self._unsettled_keys[(map_id, TileKey(tx, ty))] = idem
                pending += 1
        return RecoveryReport(intents_rolled_forward=done, partial_files_removed=removed, intents_pending=pending)


def read_tile_with_zarr(store: str | Path, map_id: str, key: TileKey) -> np.ndarray:
    """Read one tile with nothing but ``zarr.open`` and the array's documented attributes (a reader's view)."""
    array = zarr.open(str(Path(store) / map_id / ARRAY_NAME), mode="r")
    attrs = array.attrs["nmp"]
    t, off = attrs["tile_cells"], attrs["tile_origin_offset"]
    i0, j0 = (key.ty + off) * t, (key.tx + off) * t
    return array[:, i0 : i0 + t, j0 : j0 + t]
