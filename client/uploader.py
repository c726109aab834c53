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

Bandwidth (:class:`UploadPolicy`).  By default a dirty tile is held until the car's footprint has
left it, or until its oldest pending observation is ``max_staleness_s`` old (drive time), so each
cell goes out about once per pass; it is sent as a *delta* — only the cells that differ from the
version it is built on (8 bits per channel by default, float16 without ``quantise``) — in a
zstd-coded batch.  The server applies the delta to that version and commits the full tile; the
uploader computes the same bytes with the same function (``contract.wire.apply_delta``), so its
cached base is exactly the server's version.
``FULL_TILES`` is the path before deltas: every dirty tile, whole, every ``flush_interval_s``.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import random
import secrets
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import httpx
import numpy as np

from nmp.client.cache import TileCache, TileUpload
from nmp.client.errors import RequestRejected, ServerUnavailable
from nmp.client.spool import UploadSpool
from nmp.client.tiles import TileClient, TileWrite
from nmp.contract import wire
from nmp.contract.geometry import Pose, TileKey
from nmp.contract.observations import ObservationIds

log = logging.getLogger(__name__)


@dataclass
class Observation:
    """One frame's contribution: the BEV features it saw, where, and which tiles it wrote."""

    seq: int
    pose: Pose
    current: np.ndarray  # C × H × W float16: the encoder output ``o`` (what a rebase re-fuses)
    keys: frozenset[TileKey]
    time_s: float = 0.0  # the frame's timestamp (drive time): what staleness is measured from
    outstanding: set[TileKey] = field(default_factory=set)
    # Taken back from the upload spool of an earlier process (client/spool.py): its time is another
    # drive's, so it counts as stale at once and is left out of the staleness figures.
    recovered: bool = False

    def __post_init__(self) -> None:
        if not self.outstanding:
            self.outstanding = set(self.keys)


# (observation, tile contents by key, which of them to update) -> updated contents of those tiles
Reapply = Callable[[Observation, dict[TileKey, np.ndarray | None], list[TileKey]], dict[TileKey, np.ndarray]]


@dataclass(frozen=True)
class UploadPolicy:
    """When a dirty tile is sent, and in what form."""

    hold: bool = True  # keep a tile until the car's footprint has left it, or ...
    max_staleness_s: float = 12.0  # ... its oldest pending observation is this old (drive time, seconds)
    delta: bool = True  # only the cells that differ from the base version (else the whole tile)
    quantise: bool = True  # the delta's values in 8 bits per channel (lossy: within scale/2; else float16)
    compress: bool = True  # zstd on the batch body


# The path before deltas: every dirty tile, whole and uncompressed, every flush interval.
FULL_TILES = UploadPolicy(hold=False, delta=False, quantise=False, compress=False)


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
    # Drive time (s) from each observation's frame to the commit of the last tile it touched.
    staleness_s: list[float] = field(default_factory=list)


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
        policy: UploadPolicy | None = None,
        spool: UploadSpool | None = None,
    ) -> None:
        self.client = client
        self.cache = cache
        self.reapply = reapply
        self.max_pending = max_pending
        self.flush_interval_s = flush_interval_s
        self.batch_max = batch_max
        self.max_backoff_s = max_backoff_s
        self.run = run or secrets.token_hex(6)
        self.policy = policy or UploadPolicy()
        # The observations on disk (None: in memory only); an observation's file goes once no tile needs it.
        self.spool = spool
        client.compress_writes = self.policy.compress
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
        self._now = float("-inf")  # drive time of the latest frame
        self._current: frozenset[TileKey] = frozenset()  # tiles under the car's footprint now
        # Per tile committed while it still had pending changes: (that commit's ETag, the tile as
        # built locally).  Cells unchanged since then hold the unquantised values of what was sent,
        # which are not changes (the base has them quantised).
        self._sent: dict[TileKey, tuple[str | None, np.ndarray]] = {}

    # -- frame loop side -------------------------------------------------------------------------
    def submit(self, obs: Observation) -> None:
        """Register an observation already applied to the cache (the tiles in ``obs.keys`` are dirty)."""
        self.observations[obs.seq] = obs
        self._now, self._current = max(self._now, obs.time_s), obs.keys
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
            ready: Callable[[TileUpload], bool] | None = None  # None: every dirty tile
            if self.policy.hold:
                # Each frame says where the car is; no frame for a while (parked): send everything.
                if await self._nap(self.policy.max_staleness_s, self._wake):
                    ready = self._ready
                self._wake.clear()
            else:
                await self._nap(self.flush_interval_s, self._wake)  # until a frame submits (or a timeout)
                self._wake.clear()
                await self._nap(self.flush_interval_s, self._stop)  # let a few more frames coalesce
            while not self._closing and any(ready is None or ready(u) for u in self._snapshots()):
                if not await self.flush_once(ready):
                    await self._nap(self._backoff, self._stop)
                    break

    def _ready(self, u: TileUpload) -> bool:
        """Whether a held tile goes out now: the footprint has left it, or its oldest change is stale."""
        if u.key not in self._current:
            return True
        times = [obs.time_s for s in u.seqs if (obs := self.observations.get(s)) is not None and not obs.recovered]
        return len(times) < len(u.seqs) or self._now - min(times) >= self.policy.max_staleness_s  # squashed: send

    def _snapshots(self) -> list[TileUpload]:
        return self.cache.uploads(len(self.cache.tiles))

    @staticmethod
    async def _nap(seconds: float, event: asyncio.Event) -> bool:
        """Sleep up to ``seconds``, or until ``event`` is set; whether it was."""
        # asyncio.timeout rather than wait_for: on 3.11, wait_for can swallow a cancellation.
        try:
            async with asyncio.timeout(seconds):
                await event.wait()
        except TimeoutError:
            return False
        return True

    async def close(self, *, drain_timeout_s: float = 30.0, offline_grace_s: float | None = None) -> bool:
        """Stop the loop after trying to commit everything; True if nothing is left pending.

        With ``offline_grace_s`` (a spool keeps what is left) the drain stops once the service has
        been unreachable that long during it, instead of waiting out ``drain_timeout_s``.
        """
        if self._task is not None:
            self._closing = True
            self._stop.set()
            self._wake.set()
            await self._task  # it finishes its current request, then sees _closing
            self._task = None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + drain_timeout_s
        offline_since: float | None = None
        while self.cache.dirty_tiles() and loop.time() < deadline:
            if await self.flush_once():
                offline_since = None
                continue
            offline_since = loop.time() if offline_since is None else offline_since
            if offline_grace_s is not None and loop.time() - offline_since >= offline_grace_s:
                break
            await asyncio.sleep(min(self._backoff, max(0.0, deadline - loop.time())))
        return not self.cache.dirty_tiles()

    # -- one flush --------------------------------------------------------------------------------
    async def flush_once(self, ready: Callable[[TileUpload], bool] | None = None) -> bool:
        """Send one batch of dirty tiles (those ``ready`` picks; default all) and rebase the conflicting ones.

        False when the server is down.
        """
        uploads = [u for u in self._snapshots() if ready is None or ready(u)][: self.batch_max]
        if not uploads:
            return True
        if self.client.outages > self._outages_seen:  # the frame loop's fetches may have seen it first
            self._outages_seen, self._recovering = self.client.outages, True
        built = {u.key: u.tile for u in uploads}
        encoded = [self._encode(u) for u in uploads]
        uploads = [u for u, _ in encoded]  # with the tiles the server will store (a delta's result)
        writes = [
            TileWrite(
                u.key,
                u.tile,
                u.base_etag,
                idempotency_key=self._idempotency_key(u),
                observations=str(ObservationIds.of(self.run, u.seqs)),
                delta=delta,
            )
            for u, delta in encoded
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
                if (t := self.cache.get(u.key)) is not None and t.dirty:
                    self._sent[u.key] = (res.etag, built[u.key])
                else:
                    self._sent.pop(u.key, None)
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

    def _encode(self, u: TileUpload) -> tuple[TileUpload, bytes | None]:
        """The upload as a delta against its base, with the tile that delta makes (None: send it whole)."""
        if not self.policy.delta:
            return u, None
        t = self.cache.get(u.key)
        base = t.base if t is not None else None
        mask = wire.changed_cells(u.tile, base)
        sent = self._sent.get(u.key)
        if sent is not None and sent[0] is not None and sent[0] == u.base_etag:
            mask &= wire.changed_cells(u.tile, sent[1])  # unchanged since that commit: nothing new to send
        delta = wire.encode_delta(u.tile, mask, quantise=self.policy.quantise)
        grid = self.client.grid
        if not self.policy.quantise and len(delta) >= grid.tile_nbytes:
            return u, None  # almost every cell changed: the whole tile is no larger, and says the same
        return replace(u, tile=wire.apply_delta(base, wire.decode_delta(delta, grid), grid)), delta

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
        self._release(key, seqs, committed=True)

    def _release(self, key: TileKey, seqs: list[int], *, committed: bool = False) -> None:
        """``key`` no longer needs these observations; an observation no tile needs is forgotten."""
        for seq in seqs:
            obs = self.observations.get(seq)
            if obs is not None:
                obs.outstanding.discard(key)
                if not obs.outstanding:
                    del self.observations[seq]
                    if committed and not obs.recovered:
                        self.stats.staleness_s.append(max(0.0, self._now - obs.time_s))
            if self.spool is not None:
                self.spool.release(seq, (key,))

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
        committed already and must not be re-applied.  ``commits?run=`` answers only this
        vehicle's own commits (the server scopes a run to the caller's token subject), so another
        subject naming this run id cannot make it drop observations it never committed.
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
            squashed = [p.seq for p in self.cache.get(key).pending if p.squashed]
            self.stats.squashed_dropped += bool(self.cache.rebased(key, *bases[key], local=contents[key]))
            if self.spool is not None:  # their content left this tile: it no longer waits for them
                for seq in squashed:
                    self.spool.release(seq, (key,))
            self.stats.rebases += 1
            self._sent.pop(key, None)

    def _neighbours(self, keys: list[TileKey]) -> set[TileKey]:
        return {
            k
            for key in keys
            for s in self.cache.get(key).reapplicable
            if (obs := self.observations.get(s))
            for k in obs.keys
        }
