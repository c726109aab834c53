"""The per-frame loop of one vehicle: footprint → tiles → prior → frozen model → updated tiles → uploader.

pose ──► footprint tiles ──► cache (fetch missing, prefetch ahead)
                               │ read_prior (bilinear)
images ──► encoder ──► o ──► fuse(o, p_{t-1}) ──► p_t ──► decoder ──► local map
                               │ write_prior (inverse warp)
                               └──► dirty tiles ──► uploader (coalesce, rebase, retry)
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nmp.client.cache import TileCache
from nmp.client.errors import ServerUnavailable
from nmp.client.inference import CameraBatch, FrozenModel
from nmp.client.spool import SPOOL_DIRNAME, SpooledObservation, UploadSpool
from nmp.client.tiles import TileClient
from nmp.client.uploader import Observation, Uploader
from nmp.contract.geometry import BevSpec, GridSpec, Pose, TileKey, footprint_tiles, read_prior, write_prior

log = logging.getLogger(__name__)


@dataclass
class FrameResult:
    probabilities: np.ndarray  # 3 × sH × sW in [0, 1] (s = gt_scale): divider, crossing, boundary at the GT resolution
    prior: np.ndarray  # C × H × W: p_{t-1} as read from the tiles
    updated: np.ndarray  # C × H × W: p_t as written back
    tiles: list[TileKey]
    prior_coverage: float  # fraction of BEV cells where the prior was non-empty
    latency_s: float  # wall time of the whole step, waiting for tiles included
    wait_s: float  # time spent waiting for tile fetches


@dataclass
class VehicleStats:
    frames: int = 0
    latencies_s: list[float] = field(default_factory=list)
    waits_s: list[float] = field(default_factory=list)
    recomputed: int = 0  # frames re-fused because a rebase changed their tiles during inference


class Vehicle:
    """One car: a frozen model, its tile cache and its uploader, sharing one :class:`TileClient`."""

    def __init__(
        self,
        model: FrozenModel,
        client: TileClient,
        *,
        bev: BevSpec | None = None,
        prefetch_horizon_s: tuple[float, ...] = (1.0, 2.0),
        compute_lock: asyncio.Lock | None = None,
        uploader_options: dict | None = None,
        cache_dir: Path | None = None,
        spool: bool = True,
        spool_options: dict | None = None,
    ) -> None:
        self.model = model
        self.client = client
        self.grid: GridSpec = client.grid
        self.bev = bev or model.bev
        self.cache = TileCache(client)
        self.cache_dir = cache_dir  # the tile cache kept on disk between drives (None: none)
        self.uploader = Uploader(client, self.cache, self._reapply, **(uploader_options or {}))
        # With a cache folder, pending observations are kept on disk until committed (client/spool.py).
        self.use_spool = spool and cache_dir is not None
        self.spool_options = spool_options or {}
        self.spool: UploadSpool | None = None
        self.prefetch_horizon_s = prefetch_horizon_s
        self.compute_lock = compute_lock or asyncio.Lock()
        self.stats = VehicleStats()
        self._seq = 0
        self._track: deque[tuple[float, Pose]] = deque(maxlen=2)

    async def start(self) -> None:
        """Load the disk cache and the spool, create the map layer if needed, start uploading.

        An unreachable server is not fatal; an unusable spool folder is (:class:`SpoolError`).
        """
        if self.cache_dir is not None:
            if self.use_spool:  # first: it refuses a second process on the same folder
                self.spool = UploadSpool(self.spool_folder, **self.spool_options)
                self.uploader.spool = self.spool
            # Loaded tiles are unconfirmed: each is revalidated (If-None-Match) when first needed.
            loaded = await asyncio.to_thread(self.cache.load, self.cache_dir)
            log.info("disk cache: %d tiles loaded from %s", loaded, self.cache.folder(self.cache_dir))
        if self.spool is not None:
            recovered = await asyncio.to_thread(self.spool.recover)
            self._restore(recovered)
        try:
            await self.client.ensure_map()
        except ServerUnavailable as exc:
            # Drive on the empty prior; the uploader creates the map once the server answers.
            log.warning("tile service unreachable at start, driving offline: %s", exc)
        self.uploader.start()

    @property
    def spool_folder(self) -> Path:
        assert self.cache_dir is not None  # beside the map layer's tile folder, named like it
        return Path(self.cache_dir) / SPOOL_DIRNAME / self.cache.folder(self.cache_dir).name

    def _restore(self, recovered: list[SpooledObservation]) -> None:
        """Continue the run the spool belongs to, and put its observations back as pending.

        Each is fused again, in seq order, into the tiles it still owes, on what the cache holds
        (the disk cache's version, else the empty prior), and those tiles are marked as written
        without an answer: the process that spooled them may have committed some of them before it
        died, so a 412 first asks the commit log (``Uploader._settle_unanswered``), then rebases.
        """
        assert self.spool is not None and self.spool.run is not None
        self.uploader.run = self.spool.run
        self._seq = self.spool.last_seq
        if not recovered:
            return
        for s in recovered:
            obs = Observation(s.seq, s.pose, s.features, s.keys, s.time_s, recovered=True)
            keys = sorted(s.keys)
            contents = self.cache.views(set(footprint_tiles(s.pose, self.bev, self.grid)) | s.keys)
            self.cache.add_observation(s.seq, self._reapply(obs, contents, keys))
            self.uploader.observations[s.seq] = obs
        for upload in self.cache.uploads(len(self.cache.tiles)):
            self.cache.unanswered(upload)
        while len(self.uploader.observations) > self.uploader.max_pending:
            self.uploader._squash_oldest()  # their content is in the tiles; their files stay in the spool
        log.warning(
            "upload spool: %d observations of run %s left by an earlier run (%d tile updates) are pending again",
            len(recovered),
            self.spool.run,
            self.spool.stats.recovered_tiles,
        )

    async def close(self, *, drain_timeout_s: float = 30.0) -> bool:
        """Drain prefetches and uploads, then keep the clean tiles on disk; returns whether every upload committed.

        With a spool, what is still pending stays in it, and the drain gives up after a few seconds
        of the service being unreachable instead of waiting out ``drain_timeout_s``.
        """
        await self.cache.drain_prefetch()
        grace = 5.0 if self.spool is not None else None
        drained = await self.uploader.close(drain_timeout_s=drain_timeout_s, offline_grace_s=grace)
        if self.cache_dir is not None:  # after the drain: more tiles are clean, and nothing changes them now
            saved = await asyncio.to_thread(self.cache.save, self.cache_dir)
            log.info("disk cache: %d tiles kept in %s", saved, self.cache.folder(self.cache_dir))
        if self.spool is not None:
            self.spool.close()
        return drained

    # -- the frame loop ---------------------------------------------------------------------------
    async def step(self, cameras: CameraBatch, pose: Pose, timestamp: float) -> FrameResult:
        t0 = time.perf_counter()
        keys = footprint_tiles(pose, self.bev, self.grid)
        await self.cache.ensure(keys)
        wait = time.perf_counter() - t0
        self._prefetch_ahead(pose, timestamp)

        prior, revisions = self._read(keys, pose)
        async with self.compute_lock:
            current, updated, probs = await asyncio.to_thread(self.model.run, cameras, prior)
            if self.cache.revisions(keys) != revisions:
                # A rebase landed while the model ran: fuse again on the new prior so that
                # writing p_t back cannot erase what the rebase brought in.
                self.stats.recomputed += 1
                prior, _ = self._read(keys, pose)
                updated = await asyncio.to_thread(self.model.fuse, current, prior)
                probs = await asyncio.to_thread(self.model.decode, updated)

        written = write_prior(updated, pose, self.bev, self.grid, self.cache.views(keys))
        seq = self._seq = self._seq + 1
        features = current.astype(np.float16)
        # Durable before it is acknowledged: on disk first, then into the tiles and the upload queue.
        # A full spool refuses it: this frame's update is not recorded (counted, logged), never half-kept.
        kept = self.spool is None or await asyncio.to_thread(
            self.spool.add, SpooledObservation(self.uploader.run, seq, pose, timestamp, frozenset(written), features)
        )
        if kept:
            self.cache.add_observation(seq, written)
            self.uploader.submit(Observation(seq, pose, features, frozenset(written), timestamp))

        latency = time.perf_counter() - t0
        self.stats.frames += 1
        self.stats.latencies_s.append(latency)
        self.stats.waits_s.append(wait)
        coverage = float((np.abs(prior).sum(axis=0) > 0).mean())
        return FrameResult(probs, prior, updated, keys, coverage, latency, wait)

    def _read(self, keys: list[TileKey], pose: Pose) -> tuple[np.ndarray, dict[TileKey, int]]:
        return read_prior(self.cache.views(keys), pose, self.bev, self.grid), self.cache.revisions(keys)

    def _prefetch_ahead(self, pose: Pose, timestamp: float) -> None:
        """Constant-velocity extrapolation of the trajectory: fetch the tiles of where the car will be."""
        self._track.append((timestamp, pose))
        if len(self._track) < 2:
            return
        (ta, a), (tb, b) = self._track
        dt = tb - ta
        if dt <= 0:
            return
        vx, vy = (b.x - a.x) / dt, (b.y - a.y) / dt
        if math.hypot(vx, vy) < 0.5:
            return
        ahead: set[TileKey] = set()
        for h in self.prefetch_horizon_s:
            ahead.update(footprint_tiles(Pose(b.x + vx * h, b.y + vy * h, b.yaw), self.bev, self.grid))
        self.cache.prefetch(ahead)

    # -- rebase: the uploader's way back into the model -------------------------------------------
    def _reapply(
        self, obs: Observation, contents: dict[TileKey, np.ndarray | None], targets: list[TileKey]
    ) -> dict[TileKey, np.ndarray]:
        """Re-run this observation's fusion on new tile contents and write it into ``targets``."""
        keys = footprint_tiles(obs.pose, self.bev, self.grid)
        tiles = {k: contents[k] if k in contents else self.cache.views([k])[k] for k in keys}
        prior = read_prior(tiles, obs.pose, self.bev, self.grid)
        updated = self.model.fuse(obs.current.astype(np.float32), prior)
        return write_prior(updated, obs.pose, self.bev, self.grid, tiles, keys=targets)
