"""The background uploader: coalesce, write conditionally, rebase on conflict, ride out outages.

Each flush takes the dirty tiles of the cache (several frames' updates to one tile are one
write: coalescing) and sends them in one batch, each conditional on the ETag of the version it
was built on.  On 412 it does **not** resend its bytes with the new ETag — that would erase the
other vehicle's work.  It fetches the new version and re-applies its own pending observations
(the stored BEV features ``o`` run through the fusion again) on top, then retries: a rebase.
When the server is unreachable it backs off and keeps everything; inference goes on from the
cache.  An observation's features are kept until every tile it touched has committed it.

Exactly once.  Every write names the observations its bytes add (``"<run>:<ranges>"``); the
server records them in the commit.  A write that got no answer (the server died after
committing, a 5xx) may have committed: if its retry meets a 412, the uploader first asks the
commit log which of the tile's pending observations this run already committed there, and
re-applies only the others.  So an observation is in each tile it touched exactly once, which
the fleet audit checks (``client/audit.py``).
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import random
import secrets
from collections.abc import Callable
from dataclasses import dataclass, field

import httpx
import numpy as np

from client.cache import TileCache, TileUpload
from client.errors import RequestRejected, ServerUnavailable
from client.tiles import TileClient, TileWrite
from contract.geometry import Pose, TileKey
from contract.observations import ObservationIds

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
    squashed_dropped: int = 0  # tiles where a rebase had to drop a squashed observation's content
    rejected: int = 0
    unanswered: int = 0  # tile writes that got no answer (they may or may not have committed)
    found_in_log: int = 0  # of those, tiles whose commit log showed the write had committed


class Uploader:
    """The background writer of one vehicle's dirty tiles.

    ``run`` names this vehicle run in observation ids (random by default, so a restarted vehicle
    never reuses one); ``acknowledged`` records, per tile, the seqs this run saw committed there
    (by an answer or by the log) — what the fleet audit checks against the commit log.
    """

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
        run: str | None = None,
    ) -> None:
        self.client = client
        self.cache = cache
        self.reapply = reapply
        self.max_pending = max_pending
        self.flush_interval_s = flush_interval_s
        self.batch_max = batch_max
        self.max_backoff_s = max_backoff_s
        self.run = run or secrets.token_hex(6)
        self.observations: dict[int, Observation] = {}
        self.acknowledged: dict[TileKey, list[int]] = {}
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
        self.cache.squash(seq, obs.outstanding)
        self.stats.squashed += 1
        log.warning("upload queue full (%d observations): squashed observation %d", self.max_pending, seq)

    @property
    def pending_tiles(self) -> int:
        return len(self.cache.dirty_tiles())

    def acknowledged_ids(self) -> dict[TileKey, ObservationIds]:
        """Per tile, the observations of this run known to be committed there."""
        return {k: ObservationIds.of(self.run, seqs) for k, seqs in self.acknowledged.items() if seqs}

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
        uploads = self.cache.uploads(self.batch_max)
        if not uploads:
            return True
        if self.client.outages > self._outages_seen:  # the frame loop's fetches may have seen it first
            self._outages_seen, self._recovering = self.client.outages, True
        writes = [
            TileWrite(
                u.key,
                u.tile,
                u.base_etag,
                idempotency_key=self._idempotency_key(u),
                observations=str(ObservationIds.of(self.run, u.seqs)),
            )
            for u in uploads
        ]
        self.stats.flushes += 1
        try:
            results = await self.client.write(writes)
        except ServerUnavailable as exc:
            if not isinstance(exc.__cause__, httpx.ConnectError):  # refused: never sent, so never committed
                for u in uploads:  # sent, then no answer: each tile may have committed
                    self.cache.unanswered(u)
                self.stats.unanswered += len(uploads)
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
            log.error("server rejected a batch of %d tiles: %s; dropping their local changes", len(uploads), exc)
            for u in uploads:
                self.stats.rejected += 1
                self._drop_pending(u.key)
            return True
        conflicted: list[TileKey] = []
        failed: str | None = None
        for u in uploads:
            res = results.get(u.key)
            if res is not None and res.status in (200, 201):
                self._committed(u, res.etag)
            elif res is not None and res.status == 412:
                self.stats.conflicts += 1
                conflicted.append(u.key)
            elif res is not None and res.status >= 500:
                # The server failed this tile (storage error, outcome unknown): it may have committed; retry later.
                self.cache.unanswered(u)
                self.stats.unanswered += 1
                failed = f"tile {u.key}: {res.status} {res.error}"
            else:
                detail = "no result" if res is None else f"{res.status} {res.error}"
                log.error("server rejected tile %s (%s): dropping its local changes", u.key, detail)
                self.stats.rejected += 1
                self._drop_pending(u.key)
        if conflicted:
            try:
                await self._settle_unanswered(conflicted)
                await self._rebase(conflicted)
            except ServerUnavailable as exc:
                self._went_offline(exc)
                return False
        if failed is not None:
            self._went_offline(ServerUnavailable(failed))
            return False
        if self._outage:
            log.info("tile service reachable again")
        self._outage = False
        self._backoff = 0.0
        if not self.cache.dirty_tiles():
            self._recovering = False
        return True

    def _idempotency_key(self, u: TileUpload) -> str:
        # Same logical write (same tile, base and pending set) → same key: a retry after a lost
        # response gets the earlier commit back instead of a 412.  Printable ASCII, well under 255.
        digest = hashlib.sha256(f"{u.base_etag}|{ObservationIds.of(self.run, u.seqs)}".encode()).hexdigest()[:24]
        return f"{self.run}/{u.key.tx}/{u.key.ty}/{digest}"

    def _went_offline(self, exc: Exception) -> None:
        self.stats.offline_errors += 1
        self._backoff = min(self.max_backoff_s, max(0.25, self._backoff * 2)) * random.uniform(0.8, 1.2)
        if not self._outage:
            log.warning("tile service unavailable, keeping %d tiles queued: %s", self.pending_tiles, exc)
        self._outage = True
        self._recovering = True  # until the backlog from this outage has been committed

    def _acknowledge(self, key: TileKey, seqs: list[int]) -> None:
        """These observations are committed to ``key``: record it, and release what no tile needs any more."""
        self.acknowledged.setdefault(key, []).extend(seqs)
        self._release(key, seqs)

    def _release(self, key: TileKey, seqs: list[int]) -> None:
        """``key`` no longer needs these observations; an observation no tile needs is forgotten."""
        for seq in seqs:
            obs = self.observations.get(seq)
            if obs is not None:
                obs.outstanding.discard(key)
                if not obs.outstanding:
                    del self.observations[seq]

    def _committed(self, u: TileUpload, etag: str | None) -> None:
        if self._recovering:
            self.stats.committed_after_outage += 1
        self._acknowledge(u.key, self.cache.committed(u, etag))
        self.stats.tiles_committed += 1

    def _drop_pending(self, key: TileKey) -> None:
        self._release(key, self.cache.drop_pending(key))

    async def _settle_unanswered(self, keys: list[TileKey]) -> None:
        """Before rebasing: learn from the commit log which pending observations an unanswered write committed.

        A 412 after an unanswered write may mean that write did commit (the retry carried another
        Idempotency-Key because new frames arrived, so the server could not replay it).  Every
        commit of this run on the tile names its observations; the pending ones among them are
        committed already and must not be re-applied.
        """
        doubtful = [k for k in keys if (t := self.cache.get(k)) is not None and t.unanswered]
        logs = await asyncio.gather(*(self.client.commits(k, run=self.run) for k in doubtful))
        for key, commits in zip(doubtful, logs):
            ids = [ObservationIds.parse(c.observations) for c in commits if c.observations]
            pending = self.cache.get(key).seqs
            in_log = {s for s in pending if any(s in i for i in ids)}
            found = self.cache.settled(key, in_log)
            if found:
                self.stats.found_in_log += 1
                self._acknowledge(key, found)
                log.info("tile %s: a write whose answer was lost had committed observations %s", key, found)

    async def _rebase(self, keys: list[TileKey]) -> None:
        """Take the server's current version of each tile and re-apply this vehicle's pending observations."""
        fetched = await self.client.read(keys)
        bases: dict[TileKey, tuple[np.ndarray | None, str | None]] = {}
        for key in keys:
            ft = fetched.get(key)
            bases[key] = (ft.tile, ft.etag) if ft is not None else (None, None)
        contents: dict[TileKey, np.ndarray | None] = {k: base for k, (base, _) in bases.items()}
        for k, v in self.cache.views(self._neighbours(keys)).items():
            contents.setdefault(k, v)
        reapplicable = {k: set(self.cache.get(k).reapplicable) for k in keys}
        for seq in sorted(set().union(*reapplicable.values())):
            obs = self.observations.get(seq)
            if obs is None:
                continue
            targets = [k for k in keys if seq in reapplicable[k]]
            contents.update(self.reapply(obs, contents, targets))
            self.stats.observations_reapplied += 1
        for key in keys:
            self.stats.squashed_dropped += bool(self.cache.rebased(key, *bases[key], local=contents[key]))
            self.stats.rebases += 1

    def _neighbours(self, keys: list[TileKey]) -> set[TileKey]:
        return {
            k
            for key in keys
            for s in self.cache.get(key).reapplicable
            if (obs := self.observations.get(s))
            for k in obs.keys
        }
