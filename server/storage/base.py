"""The :class:`TileStore` interface: versioned tiles of map layers, with a commit log.

A backend stores maps (a :class:`~contract.api.MapConfig` each), the current version of every
written tile (bytes + strong ETag + SHA-256), and an append-only commit log.  The optimistic
locking protocol lives here, once, for every backend: :meth:`TileStore.put` validates a write
into a :class:`WriteRequest`, and :func:`decide_write` checks its conditions against the current
version and prepares the :class:`PendingWrite`.  Where that decision is made with the tile locked
is the backend's :meth:`TileStore._write`: by default under this process's per-tile lock, then
:meth:`TileStore._apply` makes it durable (bytes, head and commit together) before returning; a
backend with writers in several processes decides inside its own atomic primitive (the Zarr
backend: a SQLite write transaction).  Writes to different tiles run in parallel.

Missing things are ``None`` (a never-written tile, an unknown map in :meth:`get_map`); reading a
tile of a map that does not exist raises :class:`~server.errors.MapNotFound`.
"""

from __future__ import annotations

import hashlib
import math
import re
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from nmp.contract.api import MAP_ID_PATTERN, Commit, MapConfig, MapInfo
from nmp.contract.geometry import GridSpec, TileKey
from nmp.contract.observations import canonical_observations
from nmp.contract.wire import WireError, compress, decode_tile
from nmp.server.conditional import Preconditions, make_etag
from nmp.server.errors import (
    IdempotencyKeyReused,
    InvalidMapId,
    InvalidRequest,
    InvalidTile,
    MapNotFound,
    TileOutOfRange,
)

__all__ = [
    "TILE_COORD_LIMIT",
    "HeadRecord",
    "PendingWrite",
    "TileHead",
    "TileRange",
    "TileStore",
    "TileVersion",
    "WriteAuthority",
    "WriteRequest",
    "scoped_idempotency_key",
    "check_map_id",
    "decide_write",
    "check_tile_key",
    "validate_payload",
]

# Tile coordinates must lie in [-LIMIT, LIMIT) on both axes: ±157 km around the map origin at the
# default 38.4 m tiles (2^20 cells per side at T = 128), ±629 km at 1.2 m.  The Zarr backend needs a
# bound (array indices start at 0) and some zarr tools walk the whole chunk grid, so it is not
# astronomically large; every backend enforces the same bound so that a map can move between them.
TILE_COORD_LIMIT = 1 << 12


@dataclass(frozen=True)
class TileVersion:
    """One stored version of a tile: the payload bytes, their strong ETag, their hex SHA-256."""

    data: bytes = field(repr=False)
    etag: str
    sha256: str


@dataclass(frozen=True)
class TileHead:
    """A tile's current version without its bytes (what a listing returns)."""

    key: TileKey
    etag: str
    sha256: str
    nbytes: int


@dataclass(frozen=True)
class TileRange:
    """An inclusive rectangle of tile coordinates."""

    tx0: int
    ty0: int
    tx1: int
    ty1: int

    @classmethod
    def from_bbox(cls, grid: GridSpec, x0: float, y0: float, x1: float, y1: float) -> TileRange:
        """Tiles intersecting the map-frame box ``[x0, x1] × [y0, y1]`` in metres (as ``tiles_in_bbox``)."""
        s = grid.tile_size_m
        return cls(_tile_index(x0, s), _tile_index(y0, s), _tile_index(x1, s), _tile_index(y1, s))

    def __contains__(self, key: object) -> bool:
        return isinstance(key, TileKey) and self.tx0 <= key.tx <= self.tx1 and self.ty0 <= key.ty <= self.ty1


@dataclass(frozen=True)
class HeadRecord:
    """What a backend keeps about a tile's current version."""

    version: int
    etag: str
    sha256: str


@dataclass(frozen=True)
class PendingWrite:
    """A checked write, ready to be made durable by :meth:`TileStore._apply`."""

    map_id: str
    key: TileKey
    data: bytes = field(repr=False)
    sha256: str
    version: int
    etag: str
    base_etag: str | None
    writer: str
    idempotency_key: str | None
    time: datetime
    observations: str | None = None  # canonical "<run>:<ranges>": the writer's observations these bytes add
    delta_bytes: int | None = None  # the write travelled as a delta of this size (recorded in the commit)
    staged: str | None = None  # a backend's name for where the new bytes already lie durably (Zarr: a staged file)


@dataclass(frozen=True)
class WriteAuthority:
    """The token a write was let in with, checked again where the write commits.

    The HTTP layer checks a token when the request starts; a revocation (a quarantine) may land
    while its body is still arriving.  :func:`decide_write` calls :attr:`check` with the tile
    locked, so a write whose token was revoked meanwhile stores nothing (401).  A backend whose
    revocations live in its own database (S3 + PostgreSQL) checks them there too, in the commit's
    transaction, from ``subject``, ``jti`` and ``issued_at``.
    """

    subject: str
    jti: str
    issued_at: float
    skew_s: float = 0.0  # a subject revocation also voids tokens issued up to this long after it
    check: Callable[[], None] | None = None  # raises Unauthorized when the token is no longer valid


# Idempotency keys belong to their writer: the stored key is "<writer>\x1f<key>" (neither may hold a
# control character), so another subject's key is another key: no 422 for it, no replay of its answer.
_KEY_SEPARATOR = "\x1f"


def scoped_idempotency_key(writer: str, key: str) -> str:
    """The stored form of ``writer``'s idempotency key ``key``."""
    return f"{writer}{_KEY_SEPARATOR}{key}"


def _shown_key(stored: str | None) -> str | None:
    return None if stored is None else stored.rpartition(_KEY_SEPARATOR)[2]


@dataclass(frozen=True)
class WriteRequest:
    """A validated write (payload checked, hashed), not yet decided against the tile's current version."""

    map_id: str
    key: TileKey
    data: bytes = field(repr=False)
    sha256: str
    conditions: Preconditions
    writer: str
    idempotency_key: str | None
    observations: str | None
    delta_bytes: int | None = None
    authority: WriteAuthority | None = None  # re-checked in the decision (None: authentication is off)


def decide_write(
    request: WriteRequest, done: Commit | None, head: HeadRecord | None
) -> PendingWrite | tuple[TileVersion, bool]:
    """The locking protocol's decision, in one place for every backend (call it with the tile locked).

    ``done`` is the tile's commit that carried the request's idempotency key (if any), ``head`` the
    tile's current version.  Returns the replayed outcome of an earlier commit with the same key, or
    the :class:`PendingWrite` to make durable; raises what the conditions say (412, 428), or 401 when
    the write's token was revoked since the request started (:class:`WriteAuthority`).
    """
    if request.authority is not None and request.authority.check is not None:
        request.authority.check()
    if done is not None:
        if done.sha256 != request.sha256:
            raise IdempotencyKeyReused(
                f"Idempotency-Key {_shown_key(request.idempotency_key)!r} already committed different bytes to tile "
                f"{request.key} as {done.etag}; use a new key for a new write",
                etag=done.etag,
            )
        return TileVersion(request.data, done.etag, request.sha256), done.base_etag is None
    request.conditions.check_write(None if head is None else head.etag)
    version = 1 if head is None else head.version + 1
    return PendingWrite(
        map_id=request.map_id,
        key=request.key,
        data=request.data,
        sha256=request.sha256,
        version=version,
        etag=make_etag(version, request.sha256),
        base_etag=None if head is None else head.etag,
        writer=request.writer,
        idempotency_key=request.idempotency_key,
        time=datetime.now(UTC),
        observations=request.observations,
        delta_bytes=request.delta_bytes,
    )


def _tile_index(metres: float, tile_size_m: float) -> int:
    """``floor(metres / tile size)``, clamped to one tile past the coordinate range.

    No tile lies further out, and 1e300 m must not become an integer SQLite cannot hold (or inf).
    """
    return math.floor(min(max(metres / tile_size_m, -TILE_COORD_LIMIT - 1.0), float(TILE_COORD_LIMIT)))


# Names the Zarr backend keeps beside the map groups at the store root: the metadata database and
# its SQLite side files (-wal, -shm, -journal), Zarr metadata documents, LocalStore temp files.  A
# map id that matched one would overwrite or shadow the store's own files.
_RESERVED_PREFIXES = ("nmp-",)
_RESERVED_SUFFIXES = (".json", ".partial", ".sqlite3", "-journal", "-wal", "-shm", ".lock")


def check_map_id(map_id: str) -> None:
    """Refuse (422 ``invalid_map_id``) a map id that names one of the store's own files; every backend does."""
    if not re.fullmatch(MAP_ID_PATTERN, map_id):
        raise InvalidMapId(f"map id {map_id!r} must match {MAP_ID_PATTERN}")
    if map_id.startswith(_RESERVED_PREFIXES) or map_id.endswith(_RESERVED_SUFFIXES):
        raise InvalidMapId(
            f"map id {map_id!r} is reserved: ids starting with {' or '.join(_RESERVED_PREFIXES)} or ending in "
            f"{', '.join(_RESERVED_SUFFIXES)} name the store's own files"
        )


def check_tile_key(key: TileKey) -> None:
    for name, v in (("tx", key.tx), ("ty", key.ty)):
        if not -TILE_COORD_LIMIT <= v < TILE_COORD_LIMIT:
            raise TileOutOfRange(
                f"tile {name}={v} is outside the supported range [{-TILE_COORD_LIMIT}, {TILE_COORD_LIMIT})"
            )


def validate_payload(data: bytes, config: MapConfig) -> np.ndarray:
    """Check a payload's size and values (finite float16) → the ``C × T × T`` array; :class:`InvalidTile` if not."""
    try:
        return decode_tile(data, config.grid())
    except WireError as exc:
        raise InvalidTile(str(exc)) from None


class _TileLocks:
    """One lock per tile, created on first use and dropped when nobody holds or waits for it."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[tuple[str, TileKey], list] = {}  # [lock, users]

    @contextmanager
    def hold(self, map_id: str, key: TileKey) -> Iterator[None]:
        k = (map_id, key)
        with self._guard:
            entry = self._locks.setdefault(k, [threading.Lock(), 0])
            entry[1] += 1
        try:
            with entry[0]:
                yield
        finally:
            with self._guard:
                entry[1] -= 1
                if entry[1] == 0:
                    del self._locks[k]


class TileStore(ABC):
    """Versioned tile storage for map layers.  Thread-safe; every method blocks (call it off the event loop)."""

    def __init__(self, *, history_versions: int = 0) -> None:
        self._tile_locks = _TileLocks()
        # Bytes of this many versions before the current one are kept per tile (quarantine restores them).
        self.history_versions = history_versions

    # -- capabilities and lifecycle ------------------------------------------------------------

    # Whether the cheap metadata calls (``map_config``, ``head``, ``read_cached``, ``map_ids``) may wait
    # on a service across the network.  False only where they read process memory or a local SQLite
    # file in WAL mode (microseconds, never waiting for a writer): routes then call them on the event
    # loop (no thread hop on a 304); otherwise in a worker thread under a deadline (server/deps.py).
    blocking_metadata: bool = True

    @property
    @abstractmethod
    def durable(self) -> bool:
        """Whether acknowledged writes survive a restart of the process."""

    def health_checks(self) -> dict[str, Callable[[], object]]:
        """The services the store depends on (``/healthz`` names them), each with a quick check that
        blocks and raises when the service fails; server/health.py runs them in the background.
        None by default: nothing outside the process and its disk."""
        return {}

    @property
    def name(self) -> str:
        return type(self).__name__

    def close(self) -> None:  # noqa: B027 - a no-op by default on purpose
        """Release files and connections; the store is unusable afterwards."""

    def __enter__(self) -> TileStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- maps ----------------------------------------------------------------------------------

    @abstractmethod
    def create_map(self, map_id: str, config: MapConfig) -> bool:
        """Create a map layer; True if created, False if it exists with this config.

        Raises :class:`~server.errors.MapConfigConflict` if it exists with a different one.
        """

    @abstractmethod
    def map_config(self, map_id: str) -> MapConfig | None:
        """The map's configuration (cheap), or None if there is no such map."""

    @abstractmethod
    def get_map(self, map_id: str) -> MapInfo | None:
        """Config and stats (tiles, bytes, commits), or None."""

    @abstractmethod
    def map_ids(self) -> list[str]:
        """Ids of every map, sorted."""

    def list_maps(self) -> list[MapInfo]:
        """Every map with its stats, ordered by id."""
        return [info for m in self.map_ids() if (info := self.get_map(m)) is not None]

    def require_config(self, map_id: str) -> MapConfig:
        config = self.map_config(map_id)
        if config is None:
            raise MapNotFound(map_id)
        return config

    # -- tiles ---------------------------------------------------------------------------------

    @abstractmethod
    def get(self, map_id: str, key: TileKey) -> TileVersion | None:
        """The tile's current version, or None if it was never written (the empty prior)."""

    @abstractmethod
    def head(self, map_id: str, key: TileKey) -> str | None:
        """The tile's current ETag, or None."""

    def version(self, map_id: str, key: TileKey, etag: str) -> TileVersion | None:
        """The tile's version ``etag`` if its bytes are still kept (the current one, or one of the last
        :attr:`history_versions` before it), else None.  A backend without history keeps only the current."""
        current = self.get(map_id, key)
        return current if current is not None and current.etag == etag else None

    @abstractmethod
    def list_tiles(self, map_id: str, bbox: TileRange | None = None) -> list[TileHead]:
        """Stored tiles (all, or those inside ``bbox``), ordered by ``(ty, tx)``."""

    @abstractmethod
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
        """Commits with ``seq > after``, oldest first, at most ``limit``.

        Optionally only those of one tile, one writer, or whose observations belong to vehicle run
        ``run`` (how a client that lost a write's answer finds out whether it committed).
        """

    def read(self, map_id: str, key: TileKey, *, zstd: bool) -> TileVersion | None:
        """The tile's current version as sent on the wire: ``data`` zstd-coded when ``zstd``, else the payload.

        A backend that stores chunks compressed returns them as they are (the stored chunk *is* the
        zstd representation); this default compresses what :meth:`get` returns.
        """
        current = self.get(map_id, key)
        if current is None or not zstd:
            return current
        return TileVersion(compress(current.data), current.etag, current.sha256)

    def read_version(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        """Version ``etag`` of the tile as sent on the wire (zstd-coded when ``zstd``), if it is kept, else None."""
        kept = self.version(map_id, key, etag)
        if kept is None or not zstd:
            return kept
        return TileVersion(compress(kept.data), kept.etag, kept.sha256)

    def heads_version(self) -> object | None:
        """A value that changes whenever any tile's head changes (compared by equality, within the calling
        thread), so an answer built from the heads can be reused until it does; None: no such signal."""
        return None

    # Where the immutable bytes of version ``etag`` can be fetched without the app: a URL, or a path
    # relative to the server (a front serving the Zarr store's version objects; a presigned bucket URL).
    # None: the app serves them.  A GET of the tile then answers 307 to it (server/routes/tiles.py).
    def version_location(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> str | None:
        return None

    def read_cached(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        """Version ``etag`` of the tile as :meth:`read` would send it, if this process holds it in memory.

        Never blocks on disk: the server calls it on the event loop.  None: ask :meth:`read`.
        """
        return None

    def put(
        self,
        map_id: str,
        key: TileKey,
        data: bytes,
        *,
        if_match: str | None = None,
        if_none_match: str | bool | None = None,
        writer: str = "anonymous",
        idempotency_key: str | None = None,
        observations: str | None = None,
        delta_bytes: int | None = None,
        authority: WriteAuthority | None = None,
    ) -> tuple[TileVersion, bool]:
        """Conditionally write a tile; returns the new version and whether the tile was created.

        Args:
            if_match: an ``If-Match`` field value: ``*`` (any existing version) or quoted ETags.
            if_none_match: an ``If-None-Match`` field value; ``True`` means ``*`` (create only).
            idempotency_key: if a commit of this writer with this key already exists for this tile,
                that commit is returned (same ETag, ``created`` as then) instead of evaluating the
                conditions.  Keys are the writer's own: another writer's equal key is another key.
            observations: ``"<run>:<ranges>"`` (``contract.observations``), recorded in the commit.
            delta_bytes: ``data`` was made from a tile delta of this size (server/delta.py); the commit records it.
            authority: the token the write came with, checked again in the decision (:class:`WriteAuthority`).
        Raises:
            MapNotFound, TileOutOfRange, InvalidTile, InvalidPrecondition, InvalidRequest (malformed
                observations): nothing was stored.
            PreconditionRequired: neither condition given.  PreconditionFailed: stale or existing.
            IdempotencyKeyReused: the key committed different bytes to this tile.
            Unauthorized: ``authority`` was revoked (or expired) before the write could commit: nothing stored.
        """
        config = self.require_config(map_id)
        check_tile_key(key)
        conditions = Preconditions.parse(if_match, if_none_match)
        if not conditions.present:
            conditions.check_write(None)  # raises PreconditionRequired
        validate_payload(data, config)
        if observations is not None:
            try:
                observations = canonical_observations(observations)
            except ValueError as exc:
                raise InvalidRequest(str(exc)) from None
        request = WriteRequest(
            map_id=map_id,
            key=key,
            data=bytes(data),
            sha256=hashlib.sha256(data).hexdigest(),
            conditions=conditions,
            writer=writer,
            idempotency_key=None if idempotency_key is None else scoped_idempotency_key(writer, idempotency_key),
            observations=observations,
            delta_bytes=delta_bytes,
            authority=authority,
        )
        return self._write(request)

    def _write(self, request: WriteRequest) -> tuple[TileVersion, bool]:
        """Decide and apply a checked write under the tile's lock (this process's ``threading.Lock``).

        A backend whose writers live in several processes overrides this and decides where they all
        see it (the Zarr backend: inside one SQLite write transaction), with the same :func:`decide_write`.
        """
        with self._tile_locks.hold(request.map_id, request.key):
            done = None
            if request.idempotency_key is not None:
                done = self._commit_by_idempotency_key(request.map_id, request.key, request.idempotency_key)
            decided = decide_write(request, done, None if done else self._head_record(request.map_id, request.key))
            if isinstance(decided, PendingWrite):
                self._apply(decided)
                return TileVersion(decided.data, decided.etag, decided.sha256), decided.base_etag is None
            return decided

    # -- backend primitives, called with the tile's lock held ----------------------------------

    @abstractmethod
    def _head_record(self, map_id: str, key: TileKey) -> HeadRecord | None:
        """The tile's current version record."""

    @abstractmethod
    def _commit_by_idempotency_key(self, map_id: str, key: TileKey, idempotency_key: str) -> Commit | None:
        """The commit of this tile that carried ``idempotency_key``, if any."""

    @abstractmethod
    def _apply(self, write: PendingWrite) -> None:
        """Make ``write`` the tile's current version and append its commit; durable on return."""
