"""The background uploader: coalesce, write conditionally, rebase on conflict, ride out outages.

Each flush takes the dirty tiles of the cache (several frames' updates to one tile are one
write: coalescing) and sends them in one batch, each conditional on the ETag of the version it
was built on.  On 412 it does **not** resend its bytes with the new ETag — that would erase the
other vehicle's work.  It fetches the new version and re-applies its own pending observations
(the stored BEV features ``o`` run through the fusion again) on top, then retries: a rebase.
When the server is unreachable it backs off and keeps everything; inference goes on from the
cache.  An observation's features are kept until every tile it touched has committed it.
"""

from __future__ import annotations

import asyncio
import logging
import random
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from client.cache import CachedTile, TileCache
from client.errors import RequestRejected, ServerUnavailable
from client.tiles import TileClient, TileWrite
from contract.geometry import Pose, TileKey

log = logging.getLogger(__name__)


@dataclass
class Observation:
    """One frame's contribution: the BEV features it saw, where, and which tiles it wrote."""

    seq: int
    pose: Pose
    current: np.ndarray  # C × H × W float16: the encoder output ``o`` (what a rebase re-fuses)
    keys: frozenset[TileKey]
    outstanding: set[TileKey] = field(default_factory=set)

    def __post_init__(self) -> None:
        self.outstanding = set(self.keys)


# (observation, tile contents by key, which of them to update) -> updated contents of those tiles
Reapply = Callable[[Observation, dict[TileKey, np.ndarray | None], list[TileKey]], dict[TileKey, np.ndarray]]


@dataclass
class UploadStats:
    flushes: int = 0
    tiles_committed: int = 0
    conflicts: int = 0
    rebases: int = 0
    observations_reapplied: int = 0
    offline_errors: int = 0
    committed_after_outage: int = 0
    squashed: int = 0
    rejected: int = 0


class Uploader:
    def __init__(
        self,
        client: TileClient,
        cache: TileCache,
        reapply: Reapply,
        *,
        max_pending: int = 48,
        flush_interval_s: float = 2.0,
        batch_max: int = 16,
        max_backoff_s: float = 4.0,
    ) -> None:
        self.client = client
        self.cache = cache
        self.reapply = reapply
        self.max_pending = max_pending
        self.flush_interval_s = flush_interval_s
        self.batch_max = batch_max
        self.max_backoff_s = max_backoff_s
        self.observations: dict[int, Observation] = {}
        self.stats = UploadStats()
        self._wake = asyncio.Event()  # a frame submitted work
        self._stop = asyncio.Event()  # close() was called
        self._task: asyncio.Task | None = None
        self._closing = False
        self._outage = False
        self._recovering = False
        self._outages_seen = 0
        self._backoff = 0.0

    # -- frame loop side -------------------------------------------------------------------------
    def submit(self, obs: Observation) -> None:
        """Register an observation already applied to the cache (the tiles in ``obs.keys`` are dirty)."""
        self.observations[obs.seq] = obs
        while len(self.observations) > self.max_pending:
            self._squash_oldest()
        self._wake.set()

    def _squash_oldest(self) -> None:
        # Memory bound while offline: the oldest observation stays baked into the local tiles but
        # can no longer be re-applied if one of its tiles conflicts later. Counted, never silent.
        seq = min(self.observations)
        obs = self.observations.pop(seq)
        for key in obs.outstanding:
            if (t := self.cache.get(key)) is not None and seq in t.pending:
                t.pending.remove(seq)
                if not t.pending:  # nothing left to re-apply: keep the content, write it on base
                    t.pending.append(-seq)  # a marker so the tile stays dirty until written
        self.stats.squashed += 1
        log.warning("upload queue full (%d observations): squashed observation %d", self.max_pending, seq)

    @property
    def pending_tiles(self) -> int:
        return len(self.cache.dirty_tiles())

    # -- background loop -------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        while not self._closing:
            await self._nap(self.flush_interval_s, self._wake)  # until a frame submits (or a timeout)
            self._wake.clear()
            await self._nap(self.flush_interval_s, self._stop)  # let a few more frames coalesce
            while self.cache.dirty_tiles() and not self._closing:
                if not await self.flush_once():
                    await self._nap(self._backoff, self._stop)
                    break

    @staticmethod
    async def _nap(seconds: float, event: asyncio.Event) -> None:
        """Sleep up to ``seconds``, or until ``event`` is set."""
        # asyncio.timeout rather than wait_for: on 3.11, wait_for can swallow a cancellation.
        try:
            async with asyncio.timeout(seconds):
                await event.wait()
        except TimeoutError:
            pass

    async def close(self, *, drain_timeout_s: float = 30.0) -> bool:
        """Stop the loop after trying to commit everything; True if nothing is left pending."""
        if self._task is not None:
            self._closing = True
            self._stop.set()
            self._wake.set()
            await self._task  # it finishes its current request, then sees _closing
            self._task = None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + drain_timeout_s
        while self.cache.dirty_tiles() and loop.time() < deadline:
            if not await self.flush_once():
                await asyncio.sleep(min(self._backoff, max(0.0, deadline - loop.time())))
        return not self.cache.dirty_tiles()

    # -- one flush --------------------------------------------------------------------------------
    async def flush_once(self) -> bool:
        """Send one batch of dirty tiles and rebase the conflicting ones; False when the server is down."""
        dirty = self.cache.dirty_tiles()[: self.batch_max]
        if not dirty:
            return True
        if self.client.outages > self._outages_seen:  # the frame loop's fetches may have seen it first
            self._outages_seen, self._recovering = self.client.outages, True
        snapshots = {t.key: (t.view, list(t.pending), t.etag) for t in dirty}
        writes = []
        for t in dirty:
            view, pending, etag = snapshots[t.key]
            writes.append(TileWrite(t.key, view, etag, idempotency_key=self._idempotency_key(t, pending, etag)))
        self.stats.flushes += 1
        try:
            results = await self.client.write(writes)
        except ServerUnavailable as exc:
            self._went_offline(exc)
            return False
        except RequestRejected as exc:
            if exc.status == 404:  # no such map layer (a new or wiped store): create it, retry
                log.warning("map %r missing on the server: creating it", self.client.map_id)
                try:
                    await self.client.ensure_map()
                except ServerUnavailable as exc2:
                    self._went_offline(exc2)
                    return False
                return True
            log.error("server rejected a batch of %d tiles: %s; dropping their local changes", len(dirty), exc)
            for t in dirty:
                self.stats.rejected += 1
                self._drop_pending(t)
            return True
        conflicted: list[CachedTile] = []
        for t in dirty:
            res = results.get(t.key)
            if res is not None and res.status in (200, 201):
                self._committed(t, *snapshots[t.key][:2], res.etag)
            elif res is not None and res.status == 412:
                self.stats.conflicts += 1
                conflicted.append(t)
            else:
                detail = "no result" if res is None else f"{res.status} {res.error}"
                log.error("server rejected tile %s (%s): dropping its local changes", t.key, detail)
                self.stats.rejected += 1
                self._drop_pending(t)
        if conflicted:
            try:
                await self._rebase(conflicted)
            except ServerUnavailable as exc:
                self._went_offline(exc)
                return False
        if self._outage:
            log.info("tile service reachable again")
        self._outage = False
        self._backoff = 0.0
        if not self.cache.dirty_tiles():
            self._recovering = False
        return True

    def _idempotency_key(self, t: CachedTile, pending: list[int], base: str | None) -> str:
        # Same logical write (same tile, base and pending set) → same key: a retry after a lost
        # response gets the earlier commit back instead of applying the observations twice.
        return f"{self.client.writer}/{t.key.tx}/{t.key.ty}/{base}/{pending[0]}-{pending[-1]}-{len(pending)}"

    def _went_offline(self, exc: Exception) -> None:
        self.stats.offline_errors += 1
        self._backoff = min(self.max_backoff_s, max(0.25, self._backoff * 2)) * random.uniform(0.8, 1.2)
        if not self._outage:
            log.warning("tile service unavailable, keeping %d tiles queued: %s", self.pending_tiles, exc)
        self._outage = True
        self._recovering = True  # until the backlog from this outage has been committed

    def _committed(self, t: CachedTile, sent: np.ndarray | None, sent_pending: list[int], etag: str | None) -> None:
        if self._recovering:
            self.stats.committed_after_outage += 1
        t.base, t.etag, t.confirmed = sent, etag, True
        done = set(sent_pending)
        t.pending = [s for s in t.pending if s not in done]
        if not t.pending:
            t.local = None
        self.stats.tiles_committed += 1
        for seq in done:
            obs = self.observations.get(seq)
            if obs is not None:
                obs.outstanding.discard(t.key)
                if not obs.outstanding:
                    del self.observations[seq]

    def _drop_pending(self, t: CachedTile) -> None:
        for seq in t.pending:
            if (obs := self.observations.get(seq)) is not None:
                obs.outstanding.discard(t.key)
                if not obs.outstanding:
                    del self.observations[seq]
        t.pending, t.local = [], None
        t.revision += 1

    async def _rebase(self, tiles: list[CachedTile]) -> None:
        """Take the server's current version of each tile and re-apply this vehicle's pending observations."""
        fetched = await self.client.read([t.key for t in tiles])
        contents: dict[TileKey, np.ndarray | None] = {}
        for t in tiles:
            ft = fetched.get(t.key)
            t.base, t.etag, t.confirmed = (ft.tile, ft.etag, True) if ft is not None else (None, None, True)
            contents[t.key] = t.base
        for k, v in self.cache.views(self._neighbours(tiles)).items():
            contents.setdefault(k, v)
        seqs = sorted({s for t in tiles for s in t.pending if s >= 0})
        for seq in seqs:
            obs = self.observations.get(seq)
            if obs is None:
                continue
            targets = [t.key for t in tiles if seq in t.pending]
            contents.update(self.reapply(obs, contents, targets))
            self.stats.observations_reapplied += 1
        for t in tiles:
            t.pending = [s for s in t.pending if s >= 0]  # squashed markers: their content is gone now
            t.local = contents[t.key] if t.pending else None
            t.revision += 1
            self.stats.rebases += 1

    def _neighbours(self, tiles: list[CachedTile]) -> set[TileKey]:
        return {k for t in tiles for s in t.pending if (obs := self.observations.get(s)) for k in obs.keys}
