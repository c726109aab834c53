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

<store>/nmp-pending/<map>.<tx>.<ty>.<id>  chunk files staged by writes, renamed over their chunk
<store>/nmp-objects/<map>/<tx>.<ty>.<version>-<sha16>.zst  immutable version objects (the stored chunk of
                                   that version; the current one is a hard link of its chunk), and beside
                                   it ``<tx>.<ty>.<version>-<sha16>`` (its decoded bytes, once a front asked)

A write (crash-safety argument in docs/storage.md):

1. stage: zstd-encode the payload (a frame zarr decodes), write it to a new file in ``nmp-pending/``
   and fsync it (in the writer's own thread, in parallel with other writers);
2. group commit: one thread takes every write staged meanwhile, fsyncs ``nmp-pending/`` once, and
   in one SQLite transaction decides each write against its head row (the locking protocol of
   :func:`~server.storage.base.decide_write`: the write transaction is the per-tile lock that every
   worker process sees), appends its commit and moves the head to the new version, naming the
   staged file as its ``source``; one COMMIT (one fsync) makes the whole group durable;
3. publish: hard-link each staged file as its version object (``nmp-objects/``, never rewritten),
   then rename it over its chunk (then ack).  Readers read the head's object (its staged file
   until it is linked); a write that supersedes a head first publishes the head's source if it
   still lies staged, so a chunk is only ever replaced by the bytes of its newest head.

When staging or the group commit fails (disk full, I/O error), the write falls back to the intent
protocol: an ``intents`` row carrying the payload, rolled forward (staged, committed, published)
when the store can, by any worker.  Opening the store publishes every head's staged source that is
still there, deletes orphans (staged files no head names, ``*.partial``) and rolls intents forward.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import logging
import os
import re
import shutil
import sqlite3
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from time import sleep  # (not `import time`: commit rows have a `time` field)

import numcodecs.zstd
import numpy as np
import zarr
import zstandard
from zarr.codecs import ZstdCodec
from zarr.storage import LocalStore

from nmp.contract.api import Commit, MapConfig, version_path
from nmp.contract.geometry import TileKey
from nmp.server.errors import (
    InsufficientStorage,
    MapConfigConflict,
    NmpServerError,
    OutcomeUnknown,
    PreconditionFailed,
    StorageError,
    StorageUnavailable,
)
from nmp.server.storage import metadata
from nmp.server.storage.base import (
    TILE_COORD_LIMIT,
    HeadRecord,
    PendingWrite,
    TileVersion,
    WriteRequest,
    check_map_id,
    decide_write,
)

log = logging.getLogger(__name__)

META_FILENAME = "nmp-meta.sqlite3"
PENDING_DIR = "nmp-pending"
OBJECTS_DIR = "nmp-objects"
ZSTD_SUFFIX = ".zst"
MAPS_LOCK = "nmp-maps.lock"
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
CREATE INDEX IF NOT EXISTS intents_by_tile ON intents (map_id, tx, ty);
"""
# Schema 5: ``versions`` rows are references to version objects (``payload`` empty, ``nbytes`` the
# payload size, ``source`` the staged file the object is linked from until it is); a row of an older
# store keeps its payload until opening the store moves it into an object (:meth:`_upgrade_objects`).
# 1: the first schema.  2: commits and intents record the writer's observation ids ("<run>:<ranges>").
# 3: heads name the staged file their bytes were written to (``source``; NULL: the chunk holds them).
# 4: commits and intents record the size of the delta a write travelled as (``delta_bytes``; NULL: a full tile).
# 5: kept versions are references to immutable version objects under nmp-objects/ (no payload copies).
_SCHEMA_VERSION = 5
# Room the metadata database (pages) and the store's disk must have left for a write to commit.
_METADATA_RESERVE_PAGES = 16
_DISK_RESERVE_BYTES = 8 << 20
# Columns newer than a store's tables: CREATE TABLE IF NOT EXISTS leaves an existing table as it
# is, so opening an older store adds them (NULL in old rows: "the write named no observations").
_ADDED_COLUMNS = (
    ("commits", "observations", "TEXT"),
    ("intents", "observations", "TEXT"),
    ("heads", "source", "TEXT"),
    ("commits", "delta_bytes", "INTEGER"),
    ("intents", "delta_bytes", "INTEGER"),
    ("versions", "nbytes", "INTEGER"),
    ("versions", "source", "TEXT"),
)


@dataclass(frozen=True)
class RecoveryReport:
    """What opening the store had to repair after an unclean stop."""

    intents_rolled_forward: int = 0
    partial_files_removed: int = 0
    intents_pending: int = 0  # could not be rolled forward yet (disk full, I/O error): settled on next access
    objects_removed: int = 0  # version objects no row named (dropped by a commit, then a crash)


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


def object_stem(etag: str) -> str:
    """The file-name form of a version's ETag: ``"17-3f9a0c2be4d1a877"`` → ``17-3f9a0c2be4d1a877``."""
    stem = etag.strip('"')
    if not re.fullmatch(r"[0-9]{1,19}-[0-9a-f]{16}", stem):
        raise ValueError(f"{etag!r} is not a version ETag")
    return stem


@dataclass(frozen=True)
class _Head:
    """A tile's head row: its current version and, once written by a staged write, the staged file's name."""

    version: int
    etag: str
    sha256: str
    source: str | None

    @property
    def record(self) -> HeadRecord:
        return HeadRecord(self.version, self.etag, self.sha256)


def _staged_tile(name: str) -> tuple[str, TileKey] | None:
    """The map and tile a staged file's name belongs to (map ids may contain dots: split from the right)."""
    parts = name.rsplit(".", 3)
    if len(parts) != 4:
        return None
    map_id, tx, ty, _ = parts
    try:
        return map_id, TileKey(int(tx), int(ty))
    except ValueError:
        return None


def create_map_nodes(root: zarr.Group, map_id: str, config: MapConfig, zstd_level: int) -> zarr.Array:
    """The map's group and its layer array under ``root``, with the documented layout attributes.

    Every backend that keeps chunks in Zarr (local disk, an S3 bucket) makes them here, so a map
    reads the same with plain zarr-python wherever it lies.
    """
    t, c = config.tile_cells, config.channels
    group = root.create_group(
        map_id, overwrite=True, attributes={"nmp": {"map_id": map_id, "config": config.model_dump()}}
    )
    return group.create_array(
        ARRAY_NAME,
        shape=(c, _TILES_PER_SIDE * t, _TILES_PER_SIDE * t),
        chunks=(c, t, t),
        dtype="float16",
        fill_value=0,
        compressors=ZstdCodec(level=zstd_level),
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


SLOT_PREFIX = "slot."  # a staging file made ahead (empty until a write fills it): its name carries no tile
_SLOTS_PER_REFILL = 32


class _Slots:
    """Empty staging files made ahead, whose names are durable before any write fills one.

    A staged write fills a slot and fsyncs it.  The slot's name became durable with its batch (one
    folder fsync per ``_SLOTS_PER_REFILL`` new slots), so a group commit needs no folder fsync of its
    own: a write costs the disk one fsync of its bytes plus its share of the group's COMMIT.  Slots
    are this process's own; the next start deletes the ones left empty (:meth:`ZarrTileStore._recover_staged`).
    """

    def __init__(self, folder: Path, per_refill: int = _SLOTS_PER_REFILL) -> None:
        self._folder = folder
        self._per_refill = per_refill
        self._free: list[str] = []
        self._lock = threading.Lock()

    def take(self) -> str:
        with self._lock:
            if not self._free:
                made: list[str] = []
                try:
                    for _ in range(self._per_refill):
                        name = f"{SLOT_PREFIX}{uuid.uuid4().hex}"
                        os.close(os.open(self._folder / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
                        made.append(name)
                    _fsync(self._folder)
                except BaseException:
                    for name in made:
                        (self._folder / name).unlink(missing_ok=True)
                    raise
                self._free = made
            return self._free.pop()

    def discard(self) -> None:
        """Delete the free slots (a clean stop)."""
        with self._lock:
            for name in self._free:
                (self._folder / name).unlink(missing_ok=True)
            self._free.clear()


def _fill(path: Path, data: bytes) -> None:
    """Write ``data`` into the empty slot ``path`` (no new name: nothing for a folder fsync to make durable)."""
    with path.open("r+b") as f:
        f.write(data)


class _FallBack(Exception):
    """A staged write that the group commit could not make durable: it goes the intent way instead."""


@dataclass(eq=False)
class _Staged:
    """One write waiting for a group commit, and what became of it."""

    request: WriteRequest
    name: str
    outcome: object = None  # PendingWrite (committed), a replayed (TileVersion, created), or an exception
    published: BaseException | None = None  # why publishing the committed write failed, if it did
    newest: bool = True  # the group's last write of its tile: it gets the chunk, the others only their object
    taken: bool = False  # in a group that is committing or syncing
    done: bool = field(default=False)


class _GroupCommit:
    """Writers hand in staged writes; whoever finds no commit running commits everything queued, in one go.

    No thread waits for a timer: a write that arrives at an idle store is committed at once, and
    the writes that arrive while a commit runs share the next one.  ``sync`` (the WAL's fsync) runs
    after the COMMIT and outside the turn: the next group's transaction goes on meanwhile, and the
    fsyncs of overlapping groups share the disk's flushes.  A write is done once its group's sync is.
    """

    def __init__(self, commit: Callable[[list[_Staged]], None], sync: Callable[[list[_Staged]], None]) -> None:
        self._commit = commit
        self._sync = sync
        self._cv = threading.Condition()
        self._queue: list[_Staged] = []
        self._busy = False

    def submit(self, entry: _Staged) -> None:
        with self._cv:
            self._queue.append(entry)
            while not entry.done:
                if self._busy or entry.taken:  # a commit runs, or this write's group is syncing
                    self._cv.wait()
                    continue
                batch, self._queue = self._queue, []
                for e in batch:
                    e.taken = True
                self._busy = True
                self._cv.release()
                try:
                    try:
                        self._commit(batch)
                    finally:
                        with self._cv:
                            self._busy = False  # the next group may begin
                            self._cv.notify_all()
                    self._sync(batch)
                finally:
                    self._cv.acquire()
                    for e in batch:
                        e.done = True
                    self._cv.notify_all()


class _HeldTiles:
    """Versions as sent (decoded, or the stored zstd chunk) by (map, tile, ETag, coding), least
    recently used first out, within a byte budget.

    An ETag names one version's bytes for good (version number + SHA-256), so an entry is never
    stale: a GET looks its head row up first and serves the entry of that ETag, if any.  Per
    process; GETs then skip the chunk read, and identity GETs the zstd decode (1.6 ms per MiB here).
    """

    def __init__(self, budget_bytes: int) -> None:
        self.budget = budget_bytes
        self._tiles: OrderedDict[tuple[str, int, int, str, bool], TileVersion] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, map_id: str, key: TileKey, etag: str, zstd: bool) -> TileVersion | None:
        with self._lock:
            version = self._tiles.get((map_id, key.tx, key.ty, etag, zstd))
            if version is not None:
                self._tiles.move_to_end((map_id, key.tx, key.ty, etag, zstd))
            return version

    def put(self, map_id: str, key: TileKey, version: TileVersion, zstd: bool) -> None:
        if len(version.data) > self.budget:
            return
        with self._lock:
            if self._tiles.setdefault((map_id, key.tx, key.ty, version.etag, zstd), version) is version:
                self._bytes += len(version.data)
            while self._bytes > self.budget:
                _, dropped = self._tiles.popitem(last=False)
                self._bytes -= len(dropped.data)


class ZarrTileStore(metadata.SqlTileStore):
    """Zarr v3 on local disk + SQLite metadata.  Opening it recovers from any crash.

    One server per store: opening takes an exclusive ``flock`` on the store folder.  The worker
    processes of one server (``nmp-server --workers N``) open it with ``worker=True``: their parent
    holds the lock and has recovered the store; the workers decide every write in SQLite, where
    they all see it.
    """

    PARAM = "?"  # sqlite3's qmark paramstyle
    blocking_metadata = False  # a local SQLite file in WAL mode: a read never waits for a writer

    def __init__(
        self,
        root: str | Path,
        *,
        zstd_level: int = 3,
        history_versions: int = 8,
        worker: bool = False,
        decoded_cache_bytes: int = 128 << 20,
        front: bool = False,
        write_zstd_level: int = -1,
    ) -> None:
        """``front``: a front server (deploy/nginx-front.conf) serves version objects straight from
        ``nmp-objects/``; :meth:`version_location` then names them, and identity reads leave the
        decoded bytes beside the stored object for it.  False (the embedded default): the app serves."""
        super().__init__(history_versions=history_versions)
        self._front = front
        self._write_zstd_level = write_zstd_level
        self._encoders = threading.local()
        self.upgraded = 0  # version objects made from an older layout when this store opened
        self._doomed: list[tuple[str, TileKey, str]] = []  # version objects to delete (no row names them)
        self._doomed_cv = threading.Condition()
        self._deleter: threading.Thread | None = None
        self._deleting = threading.Lock()
        self._held = _HeldTiles(decoded_cache_bytes)
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._zstd_level = zstd_level
        self._worker = worker
        self._lock_fd = -1 if worker else self._lock_store_dir()
        self._db_lock = threading.Lock()
        self._maps_lock = threading.Lock()
        self._configs: dict[str, MapConfig] = {}
        self._arrays: dict[str, zarr.Array] = {}
        self._codecs: dict[str, numcodecs.zstd.Zstd] = {}
        self._unsettled: dict[tuple[str, TileKey], int] = {}  # intents whose apply failed at runtime
        self._unsettled_keys: dict[tuple[str, TileKey], str | None] = {}  # their idempotency keys
        self._settle_lock = threading.RLock()
        self._db: sqlite3.Connection | None = None
        self._readers = threading.local()  # one read-only connection per thread: reads never wait for a COMMIT
        self._reader_list: list[sqlite3.Connection] = []
        self._group = _GroupCommit(self._commit_group, self._sync_group)
        self._pending = self.root / PENDING_DIR
        self._objects = self.root / OBJECTS_DIR
        self._slots = _Slots(self._pending)
        self.recovery = RecoveryReport()
        try:
            self._zstore = LocalStore(self.root)
            self._root_group = self._open_root_group()
            self._db = self._open_db()
            for folder in (self._pending, self._objects):
                if not folder.is_dir():
                    folder.mkdir(exist_ok=True)
                    _fsync(self.root)
            for map_id, config_json in self._query("SELECT map_id, config FROM maps"):
                self._load_map(map_id, config_json)
            if not worker:
                self.recovery = self._recover()
                self.upgraded = self._upgrade_objects()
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
        # A COMMIT writes its WAL frames; _transaction (or the group commit) then fsyncs the WAL outside
        # the write lock, so the next transaction need not wait for the disk (docs/storage.md).
        db.execute("PRAGMA synchronous=NORMAL")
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
        self.drain_deletes()
        if self._db is not None:
            self._slots.discard()
        with self._db_lock:
            if self._db is not None:
                self._db.close()
                self._db = None
            for reader in self._reader_list:
                reader.close()
            self._reader_list.clear()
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

    def _read(self, sql: str, args: tuple = ()) -> list[tuple]:
        """A query on this thread's read-only connection (WAL: it sees the last COMMIT, never waits for one)."""
        db = getattr(self._readers, "db", None)
        if db is None:
            if self._db is None:
                raise StorageError(f"store {self.root} is closed")
            try:
                db = sqlite3.connect(self.root / META_FILENAME, isolation_level=None, check_same_thread=False)
                db.execute("PRAGMA query_only=1")
            except sqlite3.Error as exc:
                raise _storage_failure(exc, "opening a metadata connection failed") from exc
            self._readers.db = db
            with self._db_lock:
                self._reader_list.append(db)
        try:
            return db.execute(sql, args).fetchall()
        except sqlite3.Error as exc:
            raise _storage_failure(exc, "metadata query failed") from exc

    def _sync_wal(self) -> None:
        """Make every COMMIT that returned so far durable: fdatasync the WAL (``synchronous=NORMAL`` does not).

        SQLite's own checkpoints sync the WAL before they copy it and the database after, so frames
        that a checkpoint moved are on disk either way; the file is opened by name each time, because
        SQLite may reset it (never while this store's connection is open, but cheaply safe).
        """
        try:
            fd = os.open(self.root / f"{META_FILENAME}-wal", os.O_RDONLY)
        except FileNotFoundError:
            return  # checkpointed and removed: in the database file, synced by the checkpoint
        try:
            os.fdatasync(fd)
        finally:
            os.close(fd)

    @contextmanager
    def _transaction(self, *, sync: bool = True) -> Iterator[sqlite3.Connection]:
        """One write transaction, durable when the block exits (``sync=False``: the caller syncs the WAL)."""
        with self._locked_transaction() as db:
            yield db
        if sync:
            try:
                self._sync_wal()
            except OSError as exc:
                raise OutcomeUnknown(f"the metadata commit may not be on disk (its log's fsync failed: {exc})") from exc

    @contextmanager
    def _locked_transaction(self) -> Iterator[sqlite3.Connection]:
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

    def _load_map(self, map_id: str, config_json: str) -> None:
        array = self._open_array(map_id)
        (codec,) = array.compressors  # every map is created with one zstd compressor
        self._codecs[map_id] = numcodecs.zstd.Zstd(level=codec.level, checksum=codec.checksum)
        self._arrays[map_id] = array
        self._objects_dir(map_id)
        self._configs[map_id] = MapConfig.model_validate_json(config_json)  # last: the map is complete

    @contextmanager
    def _maps_locked(self) -> Iterator[None]:
        """Map creation is serialised across the worker processes of a server too (a ``flock`` on a file)."""
        with self._maps_lock:
            fd = os.open(self.root / MAPS_LOCK, os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)

    def create_map(self, map_id: str, config: MapConfig) -> bool:
        check_map_id(map_id)  # never a name of the store's own files (zarr.json, nmp-meta.sqlite3-wal, …)
        with self._maps_locked():
            existing = self.map_config(map_id)  # another worker may have made it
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
            self._objects_dir(map_id)
            self._codecs[map_id] = numcodecs.zstd.Zstd(level=self._zstd_level)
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
        create_map_nodes(self._root_group, map_id, config, self._zstd_level)
        map_dir = self.root / map_id
        _fsync_up(map_dir / ARRAY_NAME / "zarr.json", self.root)
        _fsync(map_dir / "zarr.json")
        return self._open_array(map_id)

    def map_config(self, map_id: str) -> MapConfig | None:
        config = self._configs.get(map_id)
        if config is None and self._worker:  # made by another worker process since this one opened?
            rows = self._read("SELECT config FROM maps WHERE map_id = ?", (map_id,))
            if rows:
                with self._maps_lock:
                    if map_id not in self._configs:
                        self._load_map(map_id, rows[0][0])
                config = self._configs[map_id]
        return config

    def map_ids(self) -> list[str]:
        if self._worker:
            for (map_id,) in self._read("SELECT map_id FROM maps"):
                self.map_config(map_id)
        return sorted(self._configs)

    # -- tiles: reads --------------------------------------------------------------------------

    def _chunk_path(self, map_id: str, key: TileKey) -> Path:
        array = self._arrays[map_id]
        chunk_key = array.metadata.encode_chunk_key((0, key.ty + OFFSET, key.tx + OFFSET))
        return self.root / self._array_path(map_id) / chunk_key

    def _head_now(self, map_id: str, key: TileKey) -> _Head | None:
        rows = self._read(
            "SELECT version, etag, sha256, source FROM heads WHERE map_id = ? AND ty = ? AND tx = ?",
            (map_id, key.ty, key.tx),
        )
        return _Head(*rows[0]) if rows else None

    def _read_stored(self, map_id: str, key: TileKey) -> tuple[_Head, bytes] | None:
        """The head row and the stored (zstd) chunk bytes of its version; no lock, any worker process.

        A head's bytes are in its staged file until it is published, then in the chunk, and a chunk
        is only replaced after a newer head committed: so chunk bytes read between two equal
        readings of the head are that head's.
        """
        for _ in range(16):
            head = self._head_now(map_id, key)
            if head is None:
                return None
            if head.source is not None:
                try:
                    return head, (self._pending / head.source).read_bytes()  # immutable while it exists
                except FileNotFoundError:
                    pass  # published meanwhile: its version object has it
            try:
                return head, self._object_path(map_id, key, head.etag).read_bytes()  # never rewritten
            except FileNotFoundError:
                pass  # replaced and dropped meanwhile, or a head of an older store not upgraded: the chunk
            except OSError as exc:
                raise _storage_failure(exc, f"reading tile {key} of map {map_id!r} failed") from exc
            try:
                data = self._chunk_path(map_id, key).read_bytes()
            except FileNotFoundError:
                data = None
            except OSError as exc:
                raise _storage_failure(exc, f"reading tile {key} of map {map_id!r} failed") from exc
            again = self._head_now(map_id, key)
            if again is not None and again.version == head.version:
                if data is None:
                    raise StorageError(f"tile {key} of map {map_id!r} has a head ({head.etag}) but no chunk")
                return head, data
        raise StorageUnavailable(f"tile {key} of map {map_id!r} changed under 16 reads in a row: retry")

    def _decode(self, map_id: str, stored: bytes) -> bytes:
        nbytes = self._configs[map_id].grid().tile_nbytes
        try:
            data = zstandard.ZstdDecompressor().decompress(stored, max_output_size=nbytes)
        except zstandard.ZstdError as exc:
            raise StorageError(f"a stored chunk of map {map_id!r} is not valid zstd: {exc}") from exc
        if len(data) != nbytes:
            raise StorageError(f"a stored chunk of map {map_id!r} decodes to {len(data)} bytes, not {nbytes}")
        return data

    def read(self, map_id: str, key: TileKey, *, zstd: bool) -> TileVersion | None:
        self.require_config(map_id)
        try:
            self._settle(map_id, key)
        except NmpServerError:
            pass  # a write the store cannot finish yet (disk full): the head version is still served
        head = self._head_now(map_id, key)
        if head is None:
            return None
        if (held := self._held.get(map_id, key, head.etag, zstd)) is not None:
            return held
        found = self._read_stored(map_id, key)
        if found is None:
            return None
        head, stored = found
        payload = self._verified(map_id, key, head.etag, head.sha256, stored)
        version = TileVersion(stored if zstd else payload, head.etag, head.sha256)
        self._held.put(map_id, key, version, zstd)
        if self._front and not zstd:
            self._leave_identity(map_id, key, head.etag, payload)
        return version

    def _verified(self, map_id: str, key: TileKey, etag: str, sha256: str, stored: bytes) -> bytes:
        """The payload a stored version decodes to, checked against its SHA-256: a corrupt object is never served."""
        try:
            payload = self._decode(map_id, stored)
        except StorageError as exc:
            payload, why = None, exc.detail
        if payload is not None and hashlib.sha256(payload).hexdigest() == sha256:
            return payload
        if payload is not None:
            why = f"its bytes hash to {hashlib.sha256(payload).hexdigest()[:16]}, not {sha256[:16]}"
        log.error("version %s of tile %s of map %r is corrupt on disk: %s", etag, key, map_id, why)
        raise StorageError(f"version {etag} of tile {key} of map {map_id!r} is corrupt on disk ({why}); not served")

    # -- version objects -----------------------------------------------------------------------

    def _objects_dir(self, map_id: str) -> Path:
        folder = self._objects / map_id
        if not folder.is_dir():  # durable before any object is linked into it
            folder.mkdir(parents=True, exist_ok=True)
            _fsync(self._objects)
        return folder

    def _object_path(self, map_id: str, key: TileKey, etag: str, *, zstd: bool = True) -> Path:
        """Where version ``etag`` of the tile lies: its stored (zstd) chunk, or with ``zstd=False`` its payload."""
        name = f"{key.tx}.{key.ty}.{object_stem(etag)}{ZSTD_SUFFIX if zstd else ''}"
        return self._objects / map_id / name

    def _read_object(self, map_id: str, key: TileKey, etag: str, source: str | None) -> bytes | None:
        """The stored bytes of version ``etag``: its object, or the staged file it is linked from until it is."""
        path = self._object_path(map_id, key, etag)
        for where in (path, None if source is None else self._pending / source, path):
            if where is None:
                continue
            try:
                return where.read_bytes()
            except FileNotFoundError:
                continue
            except OSError as exc:
                raise _storage_failure(exc, f"reading version {etag} of tile {key} of map {map_id!r} failed") from exc
        return None

    def _link_new(self, data: bytes, target: Path) -> None:
        """Create ``target`` holding ``data`` once: a fsynced temporary file, hard-linked in (never replaced)."""
        tmp = self._pending / f"{uuid.uuid4().hex}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            try:
                os.link(tmp, target)
            except FileExistsError:
                pass  # written before (same version, same bytes)
        finally:
            tmp.unlink(missing_ok=True)

    def _leave_identity(self, map_id: str, key: TileKey, etag: str, payload: bytes) -> None:
        """Leave a version's decoded bytes beside its object, for the front to send (best effort)."""
        target = self._object_path(map_id, key, etag, zstd=False)
        if target.exists():
            return
        try:
            self._link_new(payload, target)
        except OSError as exc:  # a full disk: the app keeps serving identity reads itself
            log.info("could not leave the decoded bytes of %s of tile %s of %r: %s", etag, key, map_id, exc)

    def _drop_objects(self, doomed: list[tuple[str, TileKey, str]]) -> None:
        """Delete version objects no row names any more (after the COMMIT that dropped them), in the
        background: freeing a megabyte's blocks takes a millisecond or two, which no writer should wait
        for.  One the process dies before deleting is removed by the sweep at the next start."""
        if not doomed:
            return
        with self._doomed_cv:
            self._doomed.extend(doomed)
            if self._deleter is None or not self._deleter.is_alive():
                self._deleter = threading.Thread(target=self._delete_doomed, name="nmp-object-deleter", daemon=True)
                self._deleter.start()
            self._doomed_cv.notify()

    def _delete_doomed(self) -> None:
        while True:
            with self._doomed_cv:
                while not self._doomed:
                    if not self._doomed_cv.wait(timeout=5.0) and not self._doomed:
                        self._deleter = None
                        return  # idle: a later drop starts a new thread
                batch, self._doomed = self._doomed, []
                self._deleting.acquire()
            try:
                self._unlink_objects(batch)
            finally:
                self._deleting.release()

    def drain_deletes(self) -> None:
        """Delete every version object queued for deletion now (close does; tests look at the folder)."""
        with self._doomed_cv:
            batch, self._doomed = self._doomed, []
        self._unlink_objects(batch)
        with self._deleting:  # the deleter's batch in progress, if any
            pass

    def _unlink_objects(self, doomed: list[tuple[str, TileKey, str]]) -> None:
        for map_id, key, etag in doomed:
            for zstd in (True, False):
                try:
                    self._object_path(map_id, key, etag, zstd=zstd).unlink(missing_ok=True)
                except OSError as exc:  # left for the sweep at the next start
                    log.info("could not delete version object %s of tile %s of %r: %s", etag, key, map_id, exc)

    def version(self, map_id: str, key: TileKey, etag: str) -> TileVersion | None:
        found = self._stored_version(map_id, key, etag)
        return None if found is None else TileVersion(found[1], etag, found[2])

    def _stored_version(self, map_id: str, key: TileKey, etag: str) -> tuple[bytes, bytes, str] | None:
        """Version ``etag`` if it is kept: its stored bytes, its payload (checked) and its SHA-256."""
        self.require_config(map_id)
        rows = self._read(
            "SELECT sha256, payload, source FROM versions WHERE map_id = ? AND tx = ? AND ty = ? AND etag = ?",
            (map_id, key.tx, key.ty, etag),
        )
        if rows and rows[0][1]:  # a row of an older store, not moved into an object yet
            payload = bytes(rows[0][1])
            return self._codecs[map_id].encode(payload), payload, rows[0][0]
        if rows:
            stored = self._read_object(map_id, key, etag, rows[0][2])
            if stored is not None:
                return stored, self._verified(map_id, key, etag, rows[0][0], stored), rows[0][0]
            return None
        found = self._read_stored(map_id, key)  # not in the history (history_versions = 0): the current one?
        if found is None or found[0].etag != etag:
            return None
        head, stored = found
        return stored, self._verified(map_id, key, etag, head.sha256, stored), head.sha256

    def read_version(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        version = self._held.get(map_id, key, etag, zstd)
        if version is None:
            found = self._stored_version(map_id, key, etag)
            if found is None:
                return None
            stored, payload, sha = found
            version = TileVersion(stored if zstd else payload, etag, sha)
        if self._front and not zstd:  # the front asked us: it has no file for it yet
            self._leave_identity(map_id, key, etag, version.data)
        return version

    def heads_version(self) -> object | None:
        # SQLite's data_version changes on this (the thread's read-only) connection when any other commits.
        return threading.get_ident(), self._read("PRAGMA data_version")[0][0]

    def version_location(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> str | None:
        return version_path(map_id, key, etag, zstd=zstd) if self._front else None

    def read_cached(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        if (map_id, key) in self._unsettled:  # :meth:`read` settles a pending intent first
            return None
        return self._held.get(map_id, key, etag, zstd)

    def get(self, map_id: str, key: TileKey) -> TileVersion | None:
        return self.read(map_id, key, zstd=False)

    def head(self, map_id: str, key: TileKey) -> str | None:
        self.require_config(map_id)
        head = self._head_now(map_id, key)
        return None if head is None else head.etag

    # -- tiles: the write protocol ------------------------------------------------------------

    def _region(self, map_id: str, key: TileKey) -> tuple[slice, slice, slice]:
        t = self._configs[map_id].tile_cells
        i0, j0 = (key.ty + OFFSET) * t, (key.tx + OFFSET) * t
        return slice(None), slice(i0, i0 + t), slice(j0, j0 + t)

    def _stage(self, map_id: str, key: TileKey, data: bytes) -> str:
        """Write the tile's chunk (a zstd frame of the payload, as zarr reads it) into a slot, fsynced; its name."""
        chunk = self._encoder().compress(data)
        name = self._slots.take()
        path = self._pending / name
        try:
            _fill(path, chunk)
            _fsync(path)
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        return name

    def _encoder(self) -> zstandard.ZstdCompressor:
        """This thread's zstd compressor for staged chunks (a compressor is not shared between threads).

        Level ``write_zstd_level`` (-1, zstd's fast mode): a zstd frame any reader decodes like the
        array's level-3 ones, in a tenth of level 1's CPU time (0.14 against 1.3 ms per 1 MiB tile),
        for 8 % more bytes on dense tiles (float16 features: 1.00 against 0.92 of the payload) and
        about as few on sparse ones (0.24 against 0.22) — a write's CPU is what bounds the commits per
        second of a server (benchmarks/store_writes.py: 4.5 → 3.3 ms of CPU per commit).
        """
        encoder = getattr(self._encoders, "zstd", None)
        if encoder is None:
            encoder = self._encoders.zstd = zstandard.ZstdCompressor(level=self._write_zstd_level)
        return encoder

    def _unstage(self, name: str | None) -> None:
        if name is not None:
            (self._pending / name).unlink(missing_ok=True)

    def _publish(self, map_id: str, key: TileKey, name: str, etag: str, *, chunk: bool = True) -> None:
        """Link a committed version's staged file as its version object, then rename it over its chunk.

        The link first (a staged file still there is linked again, harmlessly), the rename last: it is
        atomic (readers see the old chunk or the new one) and happens once — once a staged file is
        gone nobody can move it again, so an older version can never land over a newer one.  On
        ext4/xfs the two reach the journal in order, so after a power loss a missing object means the
        staged file is still there (recovery links it).  ``chunk=False``: a version superseded within
        its own group commit gets its object, never the chunk.
        """
        staged = self._pending / name
        try:
            os.link(staged, self._object_path(map_id, key, etag))
        except FileExistsError:
            pass  # linked before a crash or by another publisher: the same file
        except FileNotFoundError:
            return  # published already (by its writer, the next writer of the tile, or recovery)
        if not chunk:
            staged.unlink(missing_ok=True)
            return
        path = self._chunk_path(map_id, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(staged, path)  # the chunk is now a hard link of the version object
        except FileNotFoundError:
            pass

    def _head_in(self, db: sqlite3.Connection, map_id: str, key: TileKey) -> _Head | None:
        row = db.execute(
            "SELECT version, etag, sha256, source FROM heads WHERE map_id = ? AND ty = ? AND tx = ?",
            (map_id, key.ty, key.tx),
        ).fetchone()
        return None if row is None else _Head(*row)

    def _commit_in(
        self, db: sqlite3.Connection, write: PendingWrite, head: _Head | None, batch: set[str]
    ) -> list[tuple[str, TileKey, str]]:
        """Append ``write``'s commit and make it the head (inside the caller's write transaction).

        The head it replaces must be in its chunk first: its staged file, if still there, is
        published now (unless it is part of this very group, which is not committed yet).  Returns the
        version objects that no row names once this commits (delete them after the COMMIT).
        """
        if head is not None and head.source is not None and head.source not in batch:
            self._publish(write.map_id, write.key, head.source, head.etag)
        db.execute(
            "INSERT INTO commits (map_id, tx, ty, base_etag, etag, writer, time, sha256, idempotency_key,"
            " observations, delta_bytes) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
                write.delta_bytes,
            ),
        )
        db.execute(
            "INSERT INTO heads (map_id, tx, ty, version, etag, sha256, nbytes, source) VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
            " ON CONFLICT (map_id, ty, tx) DO UPDATE SET version = excluded.version, etag = excluded.etag,"
            " sha256 = excluded.sha256, nbytes = excluded.nbytes, source = excluded.source",
            (
                write.map_id,
                write.key.tx,
                write.key.ty,
                write.version,
                write.etag,
                write.sha256,
                len(write.data),
                write.staged,
            ),
        )
        return self._keep_version(db, write, head)

    def _write(self, request: WriteRequest) -> tuple[TileVersion, bool]:
        tile = (request.map_id, request.key)
        if tile in self._unsettled:
            return self._write_with_intent(request)
        # Refuse a stale write before staging a megabyte (decided again, for real, in the group commit).
        done = None
        if request.idempotency_key is not None:
            done = self._commit_with_key(request.map_id, request.key, request.idempotency_key)
        head = self._head_now(*tile)
        early = decide_write(request, done, None if head is None else head.record)
        if not isinstance(early, PendingWrite):
            return early  # an earlier commit with this idempotency key
        try:
            name = self._stage(request.map_id, request.key, request.data)
        except Exception as exc:
            log.info("staging tile %s of %r failed, writing it with an intent: %s", request.key, request.map_id, exc)
            return self._write_with_intent(request)
        entry = _Staged(request, name)
        self._group.submit(entry)
        outcome = entry.outcome
        if isinstance(outcome, PendingWrite):
            self._publish_own(entry, outcome)
            if entry.published is not None:
                cause = _storage_failure(entry.published, "publishing the chunk failed").detail
                raise OutcomeUnknown(
                    f"tile {request.key} of map {request.map_id!r}: the write was recorded but not completed "
                    f"({cause}); retry with the same Idempotency-Key to learn the outcome"
                ) from entry.published
            version = TileVersion(outcome.data, outcome.etag, outcome.sha256)
            self._held.put(request.map_id, request.key, version, zstd=False)  # the next GET of it
            return version, outcome.base_etag is None
        self._unstage(name)
        if isinstance(outcome, _FallBack):
            return self._write_with_intent(request)
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome  # type: ignore[return-value]  # replayed

    def _commit_group(self, batch: list[_Staged]) -> None:
        """Decide and commit every staged write of ``batch`` in one COMMIT (each writer then publishes its own,
        :meth:`_publish_own`).  No folder fsync: the writes were staged in slots, whose names are durable."""
        names = {e.name for e in batch}
        doomed: list[tuple[str, TileKey, str]] = []
        try:
            self._check_room()  # a full store: the intent protocol decides (507 when even the intent fails)
            with self._transaction(sync=False) as db:  # synced by _sync_group, outside the turn
                for e in batch:
                    e.outcome = self._decide_in(db, e, names, doomed)
        except Exception as exc:  # nothing of the group committed: each write tries the intent way
            for e in batch:
                e.outcome = _FallBack(str(exc))
            return
        newest: dict[tuple[str, TileKey], _Staged] = {}
        for e in batch:
            if isinstance(e.outcome, PendingWrite):
                newest[(e.request.map_id, e.request.key)] = e
        for e in batch:
            e.newest = newest.get((e.request.map_id, e.request.key)) is e
        self._drop_objects(doomed)

    def _sync_group(self, batch: list[_Staged]) -> None:
        """The group's COMMIT made durable; if the WAL's fsync fails, its writes are committed but not known
        to be on disk: each answers ``outcome_unknown`` (a retry with its Idempotency-Key learns the outcome)."""
        if not any(isinstance(e.outcome, PendingWrite) for e in batch):
            return
        try:
            self._sync_wal()
        except OSError as exc:
            for e in batch:
                if isinstance(e.outcome, PendingWrite):
                    e.published = exc

    def _publish_own(self, entry: _Staged, write: PendingWrite) -> None:
        """A committed write publishes itself, in its writer's thread after the group commit: the next group
        need not wait for this one's links and renames.  Safe in any order (see :meth:`_publish`): the next
        writer of the tile publishes this version first if it is still staged, and a staged file moves once."""
        try:
            if entry.newest:
                self._roll_forward(None, write)
            else:  # superseded within its group: its object, never the chunk
                self._publish(write.map_id, write.key, entry.name, write.etag, chunk=False)
        except Exception as exc:
            entry.published = exc

    def _check_room(self) -> None:
        """507 before a group commits when the metadata database or the disk is (nearly) full.

        A commit adds only small rows now (no payload copies), which may still fit in a full
        database's half-empty pages; a store whose metadata cannot grow refuses writes anyway, so
        that what an operator needs then (a quarantine, an undo) still finds room.
        """
        rows = self._query("SELECT * FROM pragma_max_page_count, pragma_page_count, pragma_freelist_count")
        max_pages, pages, free = rows[0]
        if max_pages - pages + free < _METADATA_RESERVE_PAGES:
            raise InsufficientStorage("the metadata database is out of space (full); nothing was stored")
        try:
            disk = os.statvfs(self.root)
        except OSError:
            return
        if disk.f_bavail * disk.f_frsize < _DISK_RESERVE_BYTES:
            raise InsufficientStorage(
                f"the store is out of space: under {_DISK_RESERVE_BYTES >> 20} MiB free on its disk; nothing was stored"
            )

    def _decide_in(
        self, db: sqlite3.Connection, e: _Staged, batch: set[str], doomed: list[tuple[str, TileKey, str]]
    ) -> object:
        """One write of a group, decided inside the write transaction: what :class:`_Staged` ``outcome`` says."""
        r = e.request
        pending = db.execute(
            "SELECT 1 FROM intents WHERE map_id = ? AND tx = ? AND ty = ? LIMIT 1", (r.map_id, r.key.tx, r.key.ty)
        ).fetchone()
        if pending is not None:
            return _FallBack("the tile has a write in the intent protocol: settle it first")
        done = None
        if r.idempotency_key is not None:
            row = db.execute(
                metadata.commit_by_key_sql(self.PARAM),
                (r.map_id, r.key.tx, r.key.ty, r.idempotency_key),
            ).fetchone()
            done = None if row is None else metadata.commit_from_row(row)
        head = self._head_in(db, r.map_id, r.key)
        try:
            decided = decide_write(r, done, None if head is None else head.record)
        except NmpServerError as exc:
            return exc
        if not isinstance(decided, PendingWrite):
            return decided
        write = replace(decided, staged=e.name)
        doomed.extend(self._commit_in(db, write, head, batch))
        return write

    # -- tiles: the intent protocol (when staging or the group commit fails) -------------------

    def _write_with_intent(self, request: WriteRequest) -> tuple[TileVersion, bool]:
        """The base class's decision under this process's tile lock, applied with an intent (:meth:`_apply`)."""
        tile = (request.map_id, request.key)
        if tile not in self._unsettled:  # another worker's intent for this tile is settled like our own
            rows = self._query(
                "SELECT id, idempotency_key FROM intents WHERE map_id = ? AND tx = ? AND ty = ? ORDER BY id LIMIT 1",
                (request.map_id, request.key.tx, request.key.ty),
            )
            if rows:
                with self._settle_lock:
                    self._unsettled.setdefault(tile, rows[0][0])
                    self._unsettled_keys.setdefault(tile, rows[0][1])
        return super()._write(request)

    def _head_record(self, map_id: str, key: TileKey) -> HeadRecord | None:
        self._settle(map_id, key)
        rows = self._query(
            "SELECT version, etag, sha256 FROM heads WHERE map_id = ? AND ty = ? AND tx = ?", (map_id, key.ty, key.tx)
        )
        return HeadRecord(*rows[0]) if rows else None

    def _commit_by_idempotency_key(self, map_id: str, key: TileKey, idempotency_key: str) -> Commit | None:
        self._settle(map_id, key, idempotency_key=idempotency_key)
        rows = self._query(
            metadata.commit_by_key_sql(self.PARAM),
            (map_id, key.tx, key.ty, idempotency_key),
        )
        return metadata.commit_from_row(rows[0]) if rows else None

    def _apply(self, write: PendingWrite) -> None:
        # (2) the intent, durable before anything else.  If this fails (507, 503) nothing is stored.
        with self._transaction() as db:
            head = self._head_in(db, write.map_id, write.key)
            current = None if head is None else head.etag
            if current != write.base_etag:  # another worker process committed since the check
                raise PreconditionFailed(current)
            busy = db.execute(
                "SELECT 1 FROM intents WHERE map_id = ? AND tx = ? AND ty = ? LIMIT 1",
                (write.map_id, write.key.tx, write.key.ty),
            ).fetchone()
            if busy is not None:
                raise StorageUnavailable(f"tile {write.key} of map {write.map_id!r} has another write pending")
            intent_id = db.execute(
                "INSERT INTO intents (map_id, tx, ty, version, base_etag, etag, sha256, writer, time,"
                " idempotency_key, payload, observations, delta_bytes) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
                    write.delta_bytes,
                ),
            ).lastrowid
        try:
            self._roll_forward(intent_id, write)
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

    def _roll_forward(self, intent_id: int | None, write: PendingWrite) -> None:
        """Finish a durable write; idempotent, so recovery (or any worker) can repeat it after a failure.

        With an intent (``intent_id``): stage the chunk from the intent's payload and, in one
        transaction, delete the intent and commit (unless someone else did already).  Then publish.
        """
        if intent_id is not None:
            name = self._stage(write.map_id, write.key, write.data)
            try:
                self._check_room()
                with self._transaction() as db:
                    if db.execute("DELETE FROM intents WHERE id = ?", (intent_id,)).rowcount == 0:
                        raise _FallBack("committed by another worker")
                    head = self._head_in(db, write.map_id, write.key)
                    if (None if head is None else head.etag) != write.base_etag:
                        raise StorageError(
                            f"intent {intent_id} for tile {write.key} of {write.map_id!r} is based on "
                            f"{write.base_etag}, but the head is {head and head.etag}: the metadata was "
                            "modified outside the server"
                        )
                    write = replace(write, staged=name)
                    doomed = self._commit_in(db, write, head, set())
            except _FallBack:
                self._unstage(name)
                return
            except BaseException:
                self._unstage(name)
                raise
            self._drop_objects(doomed)
        if write.staged is not None:
            self._publish(write.map_id, write.key, write.staged, write.etag)

    def _keep_version(
        self, db: sqlite3.Connection, write: PendingWrite, head: _Head | None
    ) -> list[tuple[str, TileKey, str]]:
        """Keep a reference to the committed version's object (never its bytes); drop the references more
        than ``history_versions`` before it (same transaction).  Returns the objects dropped."""
        tile = (write.map_id, write.key.tx, write.key.ty)
        if self.history_versions:
            db.execute(
                "INSERT OR REPLACE INTO versions (map_id, tx, ty, version, etag, sha256, payload, nbytes, source)"
                " VALUES (?, ?, ?, ?, ?, ?, x'', ?, ?)",
                (*tile, write.version, write.etag, write.sha256, len(write.data), write.staged),
            )
        dropped = db.execute(
            "DELETE FROM versions WHERE map_id = ? AND tx = ? AND ty = ? AND version < ? RETURNING etag",
            (*tile, write.version - self.history_versions),
        ).fetchall()
        doomed = [(write.map_id, write.key, etag) for (etag,) in dropped]
        if not self.history_versions and head is not None:  # the head it replaces is in no row
            doomed.append((write.map_id, write.key, head.etag))
        return doomed

    def _load_intent(self, intent_id: int) -> PendingWrite | None:
        rows = self._query(
            "SELECT map_id, tx, ty, version, base_etag, etag, sha256, writer, time, idempotency_key, payload,"
            " observations, delta_bytes FROM intents WHERE id = ?",
            (intent_id,),
        )
        if not rows:
            return None  # committed meanwhile (by another worker)
        map_id, tx, ty, version, base_etag, etag, sha, writer, time, idem, payload, observations, delta_bytes = rows[0]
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
            delta_bytes=delta_bytes,
        )

    def _settle(self, map_id: str, key: TileKey, *, idempotency_key: str | None = None) -> None:
        """Roll forward the tile's intent whose apply failed earlier, if any.

        Raises 503 ``outcome_unknown`` if it still fails and the caller is the retry of that very write
        (same idempotency key); otherwise 507/503: the caller's own request stored nothing.
        """
        tile = (map_id, key)
        if tile not in self._unsettled:
            return
        with self._settle_lock:  # not the tile lock: a write holds that while it settles
            intent_id = self._unsettled.get(tile)
            if intent_id is None:
                return  # settled by another thread meanwhile
            try:
                self._recover_intent(intent_id)
            except Exception as exc:
                if type(exc) is StorageError:
                    raise  # the metadata contradicts itself: not a passing condition
                failure = _storage_failure(exc, f"tile {key} of map {map_id!r} has a write the store cannot complete")
                if idempotency_key is not None and self._unsettled_keys.get(tile) == idempotency_key:
                    raise OutcomeUnknown(f"{failure.detail}: that write is still pending, retry later") from exc
                raise failure from exc
            self._unsettled.pop(tile, None)
            self._unsettled_keys.pop(tile, None)

    def _recover_intent(self, intent_id: int) -> None:
        write = self._load_intent(intent_id)
        if write is None:
            return
        if self.map_config(write.map_id) is None:
            raise StorageError(f"intent {intent_id} is for unknown map {write.map_id!r}")
        head = self._head_now(write.map_id, write.key)
        current = None if head is None else head.etag
        if current != write.base_etag:
            # Impossible while writes are decided in SQLite; refuse to guess rather than fork the chain.
            raise StorageError(
                f"intent {intent_id} for tile {write.key} of {write.map_id!r} is based on {write.base_etag}, "
                f"but the head is {current}: the metadata was modified outside the server"
            )
        self._roll_forward(intent_id, write)

    def _recover_staged(self) -> int:
        """Publish every head's staged file still there (a kept version's: as its object); delete the
        staged files no row names."""
        published = 0
        for path in self._pending.iterdir():
            if path.name.startswith(SLOT_PREFIX):
                if path.stat().st_size == 0:
                    path.unlink(missing_ok=True)  # a slot no write filled
                    continue
                tile = self._slot_tile(path.name)
            else:
                tile = _staged_tile(path.name)  # staged before slots: the name says the tile
            head = None if tile is None or tile[0] not in self._configs else self._head_now(*tile)
            if tile is not None and head is not None and head.source == path.name:
                self._publish(*tile, path.name, head.etag)
                published += 1
                continue
            kept = (
                []
                if tile is None or tile[0] not in self._configs
                else self._read(
                    "SELECT etag FROM versions WHERE map_id = ? AND tx = ? AND ty = ? AND source = ?",
                    (tile[0], tile[1].tx, tile[1].ty, path.name),
                )
            )
            if kept:  # a version superseded within its group commit: its object only
                self._publish(*tile, path.name, kept[0][0], chunk=False)
                published += 1
            else:
                path.unlink(missing_ok=True)  # a write that never committed (or was superseded)
        return published

    def _slot_tile(self, name: str) -> tuple[str, TileKey] | None:
        """The map and tile whose head or kept version names the filled slot ``name`` (None: none does)."""
        rows = self._read(
            "SELECT map_id, tx, ty FROM heads WHERE source = ?"
            " UNION SELECT map_id, tx, ty FROM versions WHERE source = ?",
            (name, name),
        )
        return (rows[0][0], TileKey(rows[0][1], rows[0][2])) if rows else None

    def _sweep_objects(self) -> int:
        """Delete version objects that no head or kept version names (dropped by a commit that then crashed)."""
        removed = 0
        for map_id in self._configs:
            named = {
                f"{tx}.{ty}.{object_stem(etag)}"
                for tx, ty, etag in self._read(
                    "SELECT tx, ty, etag FROM heads WHERE map_id = ? UNION SELECT tx, ty, etag FROM versions"
                    " WHERE map_id = ?",
                    (map_id, map_id),
                )
            }
            for path in self._objects_dir(map_id).iterdir():
                if path.name.removesuffix(ZSTD_SUFFIX) not in named:
                    path.unlink(missing_ok=True)
                    removed += 1
        return removed

    def _upgrade_objects(self) -> int:
        """Move a store of schema 4 or older to version objects, in place, verified tile by tile.

        Each head whose object is missing gets its chunk hard-linked as the object, once the chunk
        decodes to the head's SHA-256; each kept version whose payload still lies in SQLite is written
        as its object (fsynced), checked, and only then its payload emptied (one transaction per
        map).  Idempotent: a crash in between repeats it.  Returns the objects made.
        """
        made = 0
        for map_id in self._configs:
            folder = self._objects_dir(map_id)
            for tx, ty, etag, sha in self._read("SELECT tx, ty, etag, sha256 FROM heads WHERE map_id = ?", (map_id,)):
                key = TileKey(tx, ty)
                target = self._object_path(map_id, key, etag)
                if target.exists():
                    continue
                chunk = self._chunk_path(map_id, key)
                try:
                    self._verified(map_id, key, etag, sha, chunk.read_bytes())
                except (OSError, StorageError) as exc:
                    log.error(
                        "tile %s of map %r: its chunk is not its head %s, left as it is: %s", key, map_id, etag, exc
                    )
                    continue
                try:
                    os.link(chunk, target)
                except FileExistsError:
                    pass
                made += 1
            rows = self._read(
                "SELECT tx, ty, etag, sha256, payload FROM versions WHERE map_id = ? AND length(payload) > 0", (map_id,)
            )
            for tx, ty, etag, sha, payload in rows:
                key = TileKey(tx, ty)
                if hashlib.sha256(payload).hexdigest() != sha:
                    raise StorageError(
                        f"kept version {etag} of tile {key} of map {map_id!r} does not match its SHA-256"
                    )
                target = self._object_path(map_id, key, etag)
                if not target.exists():
                    self._link_new(self._codecs[map_id].encode(bytes(payload)), target)
                    made += 1
                self._verified(map_id, key, etag, sha, target.read_bytes())
            if rows or made:
                _fsync(folder)
            if rows:
                with self._transaction() as db:
                    db.execute(
                        "UPDATE versions SET nbytes = length(payload), payload = x''"
                        " WHERE map_id = ? AND length(payload) > 0",
                        (map_id,),
                    )
        if made:
            log.warning("store %s: %d version objects made from an older layout (verified)", self.root, made)
        return made

    def _recover(self) -> RecoveryReport:
        # LocalStore's temp files of writes that a kill interrupted; zarr listings would return them.
        # First: on a full disk they may be the space the roll-forward needs.
        removed = 0
        for partial in self.root.rglob("*.partial"):
            if partial.is_file():
                partial.unlink(missing_ok=True)
                removed += 1
        done = self._recover_staged()
        swept = self._sweep_objects()
        pending = 0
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
        return RecoveryReport(
            intents_rolled_forward=done, partial_files_removed=removed, intents_pending=pending, objects_removed=swept
        )


def read_tile_with_zarr(store: str | Path, map_id: str, key: TileKey) -> np.ndarray:
    """Read one tile with nothing but ``zarr.open`` and the array's documented attributes (a reader's view)."""
    array = zarr.open(str(Path(store) / map_id / ARRAY_NAME), mode="r")
    attrs = array.attrs["nmp"]
    t, off = attrs["tile_cells"], attrs["tile_origin_offset"]
    i0, j0 = (key.ty + off) * t, (key.tx + off) * t
    return array[:, i0 : i0 + t, j0 : j0 + t]
