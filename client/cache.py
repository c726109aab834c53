"""The vehicle's tile cache: the server's version of each tile plus this vehicle's pending changes.

Per tile it keeps ``base`` (the last version the server acknowledged or sent, with its ETag) and
``local`` = ``base`` with this vehicle's pending observations applied, in order.  Inference reads
``local``; the uploader writes ``local`` conditionally on ``base``'s ETag, and on a conflict
replaces ``base`` with the server's version and re-applies the pending observations (rebase).
"""

from __future__ import annotations

import asyncio
import logging
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from client.errors import RequestRejected, ServerUnavailable
from client.tiles import FetchedTile, TileClient
from contract.geometry import TileKey

log = logging.getLogger(__name__)


@dataclass
class CachedTile:
    key: TileKey
    base: np.ndarray | None = None  # the server's content; None = empty prior
    etag: str | None = None  # ETag of ``base``; None = not on the server as far as we know
    confirmed: bool = False  # base/etag come from a server answer (False: assumed empty while offline)
    local: np.ndarray | None = None  # base + pending; None = identical to base
    pending: list[int] = field(default_factory=list)  # observation seqs applied on top of base, in order
    revision: int = 0  # bumped whenever ``view`` changes under a reader (fetch, rebase)

    @property
    def view(self) -> np.ndarray | None:
        return self.base if self.local is None else self.local

    @property
    def dirty(self) -> bool:
        return bool(self.pending)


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
        try:
            fetched = await self.client.read(keys)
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
        if not fetched.not_modified:
            t.base, t.etag = fetched.tile, fetched.etag
        t.confirmed = True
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
