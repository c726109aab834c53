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
"""

from __future__ import annotations

import asyncio
import logging
from collections import OrderedDict
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from client.errors import RequestRejected, ServerUnavailable
from client.tiles import FetchedTile, TileClient
from contract.geometry import TileKey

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
        todo = [k for k in keys if k not in self.tiles and k not in self._inflight]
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
            fetched = await self.client.read(keys, known)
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
