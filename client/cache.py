"""The vehicle's tile cache: the server's version of each tile plus this vehicle's pending changes.

Per tile it keeps ``base`` (the last version the server acknowledged or sent, with its ETag) and
``local`` = ``base`` with this vehicle's pending observations applied, in order.  Inference reads
``local``; the uploader writes ``local`` conditionally on ``base``'s ETag, and on a conflict
replaces ``base`` with the server's version and re-applies the pending observations (rebase).

:class:`TileCache` is the one owner of that state: the vehicle and the uploader change a tile
only through its methods (:meth:`~TileCache.add_observation`, :meth:`~TileCache.uploads`,
:meth:`~TileCache.committed`, :meth:`~TileCache.unanswered`, :meth:`~TileCache.settled`,
:meth:`~TileCache.rebased`, :meth:`~TileCache.squash`, :meth:`~TileCache.drop_pending`), so the
rules (what a commit releases, what a rebase keeps) live in one place.

Between drives the clean tiles can live on disk (:meth:`~TileCache.save`, :meth:`~TileCache.load`):
one folder per map layer (map id + a digest of grid and model), one file per tile holding its
ETag and float16 bytes.  Loaded tiles are unconfirmed, so the first :meth:`~TileCache.ensure` of
each sends its ETag (``if_none_match``): a tile nobody changed costs a 304 item, not its bytes.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import re
import struct
import time
from collections import OrderedDict
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nmp.client.errors import RequestRejected, ServerUnavailable
from nmp.client.tiles import FetchedTile, TileClient
from nmp.contract import api, wire
from nmp.contract.geometry import GridSpec, TileKey

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PendingObservation:
    """One of this vehicle's observations in a tile's ``local`` content, not yet committed to that tile."""

    seq: int
    # Its features were dropped to bound memory (the upload queue overflowed): it is still in
    # ``local`` and goes out with the next write, but a rebase cannot re-apply it.
    squashed: bool = False


@dataclass(frozen=True)
class TileUpload:
    """One conditional write of a dirty tile: a snapshot, so frames may change the tile meanwhile."""

    key: TileKey
    tile: np.ndarray  # C × T × T: ``local`` when the snapshot was taken
    base_etag: str | None  # the version it replaces (None: create)
    pending: tuple[PendingObservation, ...]  # what ``tile`` adds on top of that version

    @property
    def seqs(self) -> list[int]:
        return [p.seq for p in self.pending]


@dataclass
class CachedTile:
    """One tile's state; read it freely, change it only through :class:`TileCache`."""

    key: TileKey
    base: np.ndarray | None = None  # the server's content; None = empty prior
    etag: str | None = None  # ETag of ``base``; None = not on the server as far as we know
    confirmed: bool = False  # base/etag come from a server answer (False: assumed empty while offline)
    local: np.ndarray | None = None  # base + pending; None = identical to base
    pending: list[PendingObservation] = field(default_factory=list)  # applied on top of base, in order
    revision: int = 0  # bumped whenever ``view`` changes under a reader (fetch, rebase)
    # Writes of this tile on base ``etag`` that got no answer (connection lost, 5xx): they may have
    # committed.  Before a rebase the uploader looks their observations up in the commit log.
    unanswered: list[TileUpload] = field(default_factory=list)

    @property
    def view(self) -> np.ndarray | None:
        return self.base if self.local is None else self.local

    @property
    def dirty(self) -> bool:
        return bool(self.pending)

    @property
    def seqs(self) -> list[int]:
        """Seqs of the pending observations, squashed ones included."""
        return [p.seq for p in self.pending]

    @property
    def reapplicable(self) -> list[int]:
        """Seqs of the pending observations a rebase can re-apply (not squashed)."""
        return [p.seq for p in self.pending if not p.squashed]


# -- the disk cache: one file per tile ----------------------------------------------------------------

TILE_FILE_MAGIC = b"NMPC"  # then a 4-byte little-endian header length, the JSON header, the float16 payload
_MAX_HEADER = 4096  # an ETag and a digest: anything longer is not one of our files
_TILE_FILE = re.compile(r"^(-?[0-9]+)_(-?[0-9]+)\.tile$")
_TEMP_SUFFIX = ".tmp"


def cache_folder(root: Path, map_id: str, grid: GridSpec, model_id: str | None) -> Path:
    """The folder under ``root`` of one map layer's tiles: its map id and a digest of grid and model.

    Tiles only mean something to the model that wrote them on the grid they were written on, so
    another grid or model gets another folder and never reads these files.
    """
    spec = {
        "map_id": map_id,
        "resolution_m": grid.resolution_m,
        "tile_cells": grid.tile_cells,
        "channels": grid.channels,
        "model": model_id,
    }
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]
    name = map_id if re.fullmatch(api.MAP_ID_PATTERN, map_id) else "map"  # never a path from a scene file
    return root / f"{name}-{digest}"


def tile_file_name(key: TileKey) -> str:
    return f"{key.tx}_{key.ty}.tile"


def encode_tile_file(key: TileKey, etag: str, base: np.ndarray) -> bytes:
    payload = wire.encode_tile(base)
    header = {"tx": key.tx, "ty": key.ty, "etag": etag, "sha256": hashlib.sha256(payload).hexdigest()}
    raw = json.dumps(header).encode()
    return b"".join([TILE_FILE_MAGIC, struct.pack("<I", len(raw)), raw, payload])


def decode_tile_file(data: bytes, key: TileKey, grid: GridSpec) -> tuple[str, np.ndarray]:
    """A tile file's ETag and (writable) float16 tile; :class:`ValueError` unless it is an intact file of ``key``."""
    if len(data) < 8 or data[:4] != TILE_FILE_MAGIC:
        raise ValueError("not a tile cache file (bad magic)")
    (n,) = struct.unpack_from("<I", data, 4)
    if n > _MAX_HEADER or 8 + n > len(data):
        raise ValueError(f"header length {n} does not fit the file ({len(data)} bytes)")
    header = json.loads(data[8 : 8 + n])  # a JSONDecodeError is a ValueError
    if not isinstance(header, dict) or not isinstance(header.get("etag"), str) or not header["etag"]:
        raise ValueError("header has no ETag")
    if (header.get("tx"), header.get("ty")) != (key.tx, key.ty):
        raise ValueError(f"file of tile {key} holds tile ({header.get('tx')}, {header.get('ty')})")
    payload = data[8 + n :]
    tile = wire.decode_tile(payload, grid)  # exact size for this grid, finite values
    if hashlib.sha256(payload).hexdigest() != header.get("sha256"):
        raise ValueError("payload does not match its digest (a flipped bit?)")
    return header["etag"], tile.copy()


def fsync_dir(path: Path) -> None:
    """Make a folder's entries (a rename, a removal) durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes, *, durable: bool = False) -> None:
    """Write ``path`` through a temp file and ``os.replace``: a crash leaves the old file or the new, never half.

    ``durable`` also fsyncs the folder, so the new file survives a power loss once this returns.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}{_TEMP_SUFFIX}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)


def _remove(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        log.warning("disk cache: cannot remove %s: %s", path, exc)


class TileCache:
    """Tiles around the vehicle, fetched on demand and prefetched ahead; clean tiles evicted LRU."""

    def __init__(self, client: TileClient, *, capacity: int = 96) -> None:
        self.client = client
        self.capacity = capacity
        self.tiles: OrderedDict[TileKey, CachedTile] = OrderedDict()
        self._inflight: dict[TileKey, asyncio.Future] = {}
        self._prefetch_tasks: set[asyncio.Task] = set()
        self.hits = 0
        self.misses = 0
        self.offline_misses = 0
        self.disk_loaded = 0  # tiles taken from the disk cache at the start of the drive
        self.disk_saved = 0  # tiles kept on disk at the end of it
        self.disk_rejected = 0  # corrupt or foreign files skipped (and removed)
        self._on_disk: dict[TileKey, str] = {}  # ETag of each tile's file as loaded: unchanged ones are not rewritten

    def get(self, key: TileKey) -> CachedTile | None:
        return self.tiles.get(key)

    def views(self, keys: Iterable[TileKey]) -> dict[TileKey, np.ndarray | None]:
        return {k: (t.view if (t := self.tiles.get(k)) else None) for k in keys}

    def revisions(self, keys: Iterable[TileKey]) -> dict[TileKey, int]:
        return {k: (t.revision if (t := self.tiles.get(k)) else -1) for k in keys}

    def dirty_tiles(self) -> list[CachedTile]:
        return [t for t in self.tiles.values() if t.dirty]

    async def ensure(self, keys: Iterable[TileKey]) -> None:
        """Make every key present: fetch what is missing (or was only assumed empty) in one round trip.

        When the server is unreachable the missing tiles are taken as the empty prior, unconfirmed,
        and fetched again on a later call.
        """
        keys = list(keys)
        for k in keys:
            if k in self.tiles:
                self.tiles.move_to_end(k)
        wanted = [k for k in keys if (t := self.tiles.get(k)) is None or (not t.confirmed and not t.dirty)]
        waits = [self._inflight[k] for k in wanted if k in self._inflight]
        todo = [k for k in wanted if k not in self._inflight]
        self.hits += len(keys) - len(wanted)
        self.misses += len(todo)
        if todo:
            await self._fetch(todo)
        if waits:
            await asyncio.gather(*waits, return_exceptions=True)
        for k in keys:  # anything still missing (offline): the empty prior, unconfirmed
            self.tiles.setdefault(k, CachedTile(k))
        self._evict()

    def revalidate(self, keys: Iterable[TileKey] | None = None) -> int:
        """Ask the server again about clean tiles held (all, or ``keys``), e.g. at the start of a drive.

        They stay usable; the next :meth:`ensure` sends their ETags (``if_none_match``), so an
        unchanged tile costs a 304 item, not its bytes.  Returns how many were marked.
        """
        chosen = self.tiles.values() if keys is None else (t for k in keys if (t := self.tiles.get(k)))
        marked = 0
        for t in chosen:
            if t.confirmed and not t.dirty:
                t.confirmed = False
                marked += 1
        return marked

    def prefetch(self, keys: Iterable[TileKey]) -> None:
        """Fetch ``keys`` in the background (the frame loop does not wait)."""
        # Held tiles awaiting revalidation (loaded from disk) go too: their 304 then costs the frame no wait.
        todo = [
            k
            for k in keys
            if k not in self._inflight
            and ((t := self.tiles.get(k)) is None or (not t.confirmed and not t.dirty and t.etag is not None))
        ]
        if todo:
            task = asyncio.get_running_loop().create_task(self._fetch(todo))
            self._prefetch_tasks.add(task)
            task.add_done_callback(self._prefetch_tasks.discard)

    async def _fetch(self, keys: list[TileKey]) -> None:
        loop = asyncio.get_running_loop()
        futs = {k: loop.create_future() for k in keys}
        self._inflight.update(futs)
        # Tiles held from an earlier answer are revalidated: unchanged ones come back 304, without bytes.
        known = {k: t.etag for k in keys if (t := self.tiles.get(k)) is not None and t.etag is not None}
        try:
            # One batch read carrying the held ETags, or (freshness "heads") one heads request for the area
            # and only the changed tiles by immutable URL (TileClient.fetch).
            heads = getattr(self.client, "freshness", "batch") == "heads"
            fetched = await (self.client.fetch if heads else self.client.read)(keys, known)
        except ServerUnavailable as exc:
            self.offline_misses += len(keys)
            log.debug("fetch of %d tiles failed, using the empty prior: %s", len(keys), exc)
            fetched = {}
        except RequestRejected as exc:
            if exc.status != 404:
                raise
            fetched = {}  # the map layer does not exist (yet): its every tile is the empty prior
        finally:
            for k, f in futs.items():
                self._inflight.pop(k, None)
                f.set_result(None)
        for ft in fetched.values():
            self.install(ft)

    def install(self, fetched: FetchedTile) -> CachedTile:
        """Take the server's version of a tile as the new base (pending observations are not re-applied here)."""
        t = self.tiles.get(fetched.key)
        if t is None:
            t = self.tiles[fetched.key] = CachedTile(fetched.key)
        elif t.dirty:
            return t  # a fetch racing a local change: the uploader's rebase owns this tile now
        t.confirmed = True
        if not fetched.not_modified:  # a 304 leaves the view as it was
            t.base, t.etag = fetched.tile, fetched.etag
            t.revision += 1
        return t

    def _evict(self) -> None:
        while len(self.tiles) > self.capacity:
            victim = next((k for k, t in self.tiles.items() if not t.dirty), None)
            if victim is None:
                return  # everything is dirty: keep it until the uploader commits
            del self.tiles[victim]

    async def drain_prefetch(self) -> None:
        if self._prefetch_tasks:
            await asyncio.gather(*self._prefetch_tasks, return_exceptions=True)

    # -- the disk cache: between drives -----------------------------------------------------------

    def folder(self, root: Path) -> Path:
        return cache_folder(Path(root), self.client.map_id, self.client.grid, self.client.model_id)

    def load(self, root: Path) -> int:
        """Take the tiles of this map layer kept under ``root`` by :meth:`save`, unconfirmed; returns how many.

        At most as many as the cache holds (the most recently used first).  A file that is not an
        intact tile of this grid (truncated, wrong size, non-finite, unparsable) is skipped with a
        warning and removed: it is never used as a prior.
        """
        folder = self.folder(root)
        if not folder.is_dir():
            return 0
        found: list[tuple[int, TileKey, Path]] = []
        for path in folder.iterdir():
            if path.name.endswith(_TEMP_SUFFIX):
                _remove(path)  # a save that died mid-write
                continue
            if (m := _TILE_FILE.match(path.name)) is None:
                continue
            try:
                found.append((path.stat().st_mtime_ns, TileKey(int(m[1]), int(m[2])), path))
            except OSError:
                continue
        found.sort(key=lambda f: f[0], reverse=True)  # newest first: :meth:`save` stamps them in LRU order
        grid = self.client.grid
        room = max(0, self.capacity - len(self.tiles))
        loaded: list[CachedTile] = []
        for _, key, path in found:
            if len(loaded) >= room:
                break
            if key in self.tiles:
                continue  # what the cache holds is newer than any file
            try:
                if path.stat().st_size > 8 + _MAX_HEADER + grid.tile_nbytes:
                    raise ValueError("larger than any tile file of this grid")
                etag, base = decode_tile_file(path.read_bytes(), key, grid)
            except (OSError, ValueError) as exc:
                log.warning("disk cache: skipping and removing %s: %s", path, exc)
                self.disk_rejected += 1
                _remove(path)
                continue
            loaded.append(CachedTile(key, base=base, etag=etag, confirmed=False))
        for t in reversed(loaded):  # oldest first, as the LRU order wants
            self.tiles[t.key] = t
            self._on_disk[t.key] = t.etag
        self.disk_loaded += len(loaded)
        return len(loaded)

    def save(self, root: Path) -> int:
        """Keep this map layer's clean tiles under ``root`` for the next drive; returns how many are there.

        Call it once nothing changes the cache any more (uploads drained).  Dirty tiles are not
        kept: their bytes are not the server's.  The folder then holds exactly the tiles saved
        (others' files are removed), so the disk holds no more than the cache.  Disk errors are
        logged, never raised: a drive does not fail at its end for its cache.
        """
        folder = self.folder(root)
        kept: set[str] = set()
        # File times say which tile was used last (:meth:`load` takes the newest).  Set them one
        # microsecond apart: the clock of a file system ticks coarser than a save writes files.
        stamp = time.time_ns()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for t in list(self.tiles.values()):  # LRU order, oldest first
                # The server's bytes with their ETag, and nothing of ours on top.  Unconfirmed ones
                # (loaded, not revalidated this drive) qualify too: every loaded tile is revalidated.
                if t.dirty or t.etag is None or t.base is None:
                    continue
                path = folder / tile_file_name(t.key)
                try:
                    # The same version as its file (a 304) is not written again: only its time changes.
                    if self._on_disk.get(t.key) != t.etag or not path.is_file():
                        write_atomic(path, encode_tile_file(t.key, t.etag, t.base))
                    stamp += 1000
                    os.utime(path, ns=(stamp, stamp))
                except OSError as exc:
                    log.warning("disk cache: cannot keep tile %s in %s: %s", t.key, folder, exc)
                    continue
                self._on_disk[t.key] = t.etag
                kept.add(path.name)
            for path in folder.iterdir():
                if _TILE_FILE.match(path.name) and path.name not in kept:
                    _remove(path)  # evicted, dirty or stale: not a version this cache vouches for
        except OSError as exc:
            log.warning("disk cache: cannot save to %s: %s", folder, exc)
        self.disk_saved = len(kept)
        return len(kept)

    # -- the vehicle's side: observations ---------------------------------------------------------

    def add_observation(self, seq: int, written: Mapping[TileKey, np.ndarray]) -> None:
        """Observation ``seq`` produced these new local contents (``C × T × T`` each): they become pending."""
        for key, tile in written.items():
            t = self.tiles.get(key)
            if t is None:
                t = self.tiles[key] = CachedTile(key)
            t.local = tile
            t.pending.append(PendingObservation(seq))

    def squash(self, seq: int, keys: Iterable[TileKey]) -> None:
        """Observation ``seq`` lost its features: it stays in these tiles' content, marked unrebaseable."""
        for key in keys:
            if (t := self.tiles.get(key)) is not None:
                t.pending = [PendingObservation(p.seq, True) if p.seq == seq else p for p in t.pending]

    # -- the uploader's side: writes and their outcomes -------------------------------------------

    def uploads(self, limit: int) -> list[TileUpload]:
        """Snapshots of up to ``limit`` dirty tiles, for one batch write."""
        out = []
        for t in self.dirty_tiles()[:limit]:
            assert t.local is not None, "a dirty tile has local content"
            out.append(TileUpload(t.key, t.local, t.etag, tuple(t.pending)))
        return out

    def committed(self, upload: TileUpload, etag: str | None) -> list[int]:
        """``upload`` was acknowledged as ``etag``: its content is the new base; returns the seqs it committed."""
        t = self._tile(upload.key)
        done = set(upload.seqs)
        t.base, t.etag, t.confirmed = upload.tile, etag, True
        t.pending = [p for p in t.pending if p.seq not in done]
        if not t.pending:
            t.local = None
        # Nothing else can have committed on the base this write replaced (the log is a chain):
        # every unanswered write on that base is now known not to have committed.
        t.unanswered.clear()
        return upload.seqs

    def unanswered(self, upload: TileUpload) -> None:
        """``upload`` got no answer: it may or may not have committed."""
        self._tile(upload.key).unanswered.append(upload)

    def settled(self, key: TileKey, in_log: Collection[int]) -> list[int]:
        """The commit log shows these pending seqs already committed to the tile (a lost answer).

        They leave ``pending`` — a rebase must not apply them again — and the tile's unanswered
        writes are resolved.  ``base`` stays as it was: the caller rebases next (the write that
        committed them replaced ``base``, so a write on ``base`` can only get 412).  Returns the
        seqs removed.
        """
        t = self._tile(key)
        found = [p.seq for p in t.pending if p.seq in in_log]
        t.pending = [p for p in t.pending if p.seq not in in_log]
        t.unanswered.clear()
        return found

    def rebased(self, key: TileKey, base: np.ndarray | None, etag: str | None, local: np.ndarray | None) -> int:
        """The server's version (``base``, ``etag``) with the re-applied observations (``local``) installed.

        Squashed observations cannot be re-applied, so they leave ``pending``: their content is
        gone from this tile.  Returns how many were dropped that way.
        """
        t = self._tile(key)
        dropped = sum(p.squashed for p in t.pending)
        t.base, t.etag, t.confirmed = base, etag, True
        t.pending = [p for p in t.pending if not p.squashed]
        t.local = local if t.pending else None
        t.unanswered.clear()
        t.revision += 1
        return dropped

    def drop_pending(self, key: TileKey) -> list[int]:
        """The server refused the tile's write for good: forget its local changes; returns their seqs."""
        t = self._tile(key)
        dropped = t.seqs
        t.pending, t.local = [], None
        t.unanswered.clear()
        t.revision += 1
        return dropped

    def _tile(self, key: TileKey) -> CachedTile:
        t = self.tiles.get(key)
        if t is None:
            raise KeyError(f"tile {key} is not in the cache")  # dirty tiles are never evicted
        return t
