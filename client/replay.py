"""Replay a recorded drive through one vehicle: predictions, pictures and ``summary.json``."""

from __future__ import annotations

import json
import math
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import httpx
import numpy as np
from tqdm import tqdm

from nmp.client.inference import CameraBatch, FrozenModel
from nmp.client.tiles import TileClient
from nmp.client.vehicle import Vehicle
from nmp.client.visualize import PriorPainter, frame_picture
from nmp.contract.scene import CLASSES, LoadedScene, load_gt, save_masks
from nmp.evaluation import ChangedCellsAccumulator, IoUAccumulator
from nmp.evaluation.vectors import vectorize
from nmp.maps.vectors import to_geojson

FrameHook = Callable[[int], Awaitable[None] | None]

#: A cell is predicted on where its probability exceeds this (the PNGs, the IoU and the vectors).
ON_THRESHOLD = 0.5


@dataclass
class ReplayOptions:
    out_dir: Path | None = None
    writer: str = "vehicle-0"
    token: str | None = None  # bearer token (its subject is the writer the server records)
    pictures: bool = True
    progress: bool = True
    drain_timeout_s: float = 30.0
    tile_cells: int = 128
    on_frame: FrameHook | None = None  # called after each frame (tests use it to stop the server)
    uploader: dict[str, Any] | None = None  # Uploader options, e.g. flush_interval_s (tests shorten it)
    cache_dir: Path | None = None  # keep the tile cache here between drives (None: start empty, keep nothing)
    vectors: bool = False  # also write each frame's local map as GeoJSON (map frame) to out_dir/vectors/
    spool: dict[str, Any] | None = None  # UploadSpool options (max_entries, max_bytes); the spool lives in cache_dir
    # How the tile cache learns what changed (TileClient): "heads" — one request for the area's ETags, then
    # only changed tiles by immutable URL (a front or bucket serves them); a server without it: "batch".
    freshness: Literal["batch", "heads"] = "heads"


def percentiles_ms(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    v = np.asarray(values) * 1000.0
    return {f"p{q}": round(float(np.percentile(v, q)), 2) for q in (50, 90, 99)} | {"max": round(float(v.max()), 2)}


def percentiles_s(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    v = np.asarray(values)
    return {f"p{q}": round(float(np.percentile(v, q)), 2) for q in (50, 95)} | {"max": round(float(v.max()), 2)}


def per_km(n: int, km: float) -> int | None:
    return round(n / km) if km > 0 else None


def distance_km(loaded: LoadedScene) -> float:
    poses = [f.pose() for f in loaded.scene.frames]
    return sum(math.hypot(b.x - a.x, b.y - a.y) for a, b in zip(poses, poses[1:])) / 1000.0


async def replay_scene(
    loaded: LoadedScene,
    model: FrozenModel,
    http: httpx.AsyncClient,
    options: ReplayOptions,
    *,
    compute_lock=None,
) -> dict[str, Any]:
    """Run every frame of ``loaded`` in order; returns the summary (also written to ``out_dir/summary.json``)."""
    scene = loaded.scene
    client = TileClient(
        http,
        scene.map_id,
        model.grid(options.tile_cells),
        writer=options.writer,
        model_id=model.model_id,
        token=options.token,
        freshness=options.freshness,
    )
    vehicle = Vehicle(
        model,
        client,
        compute_lock=compute_lock,
        uploader_options=options.uploader,
        cache_dir=options.cache_dir,
        spool_options=options.spool,
    )
    out = options.out_dir
    write_vectors = out is not None and options.vectors
    if out is not None:
        for sub in ("predictions", "frames", *(("vectors",) if write_vectors else ())):
            (out / sub).mkdir(parents=True, exist_ok=True)
    pred_bev = model.net.config.gt_bev  # the decoder's grid, which the probabilities are on
    vector_counts = dict.fromkeys(CLASSES, 0)
    await vehicle.start()
    ious = IoUAccumulator()
    changed_cells = ChangedCellsAccumulator()  # a scene of a changing world marks the cells that changed
    touched: set = set()
    frames_with_prior = 0
    coverage: list[float] = []
    # One PCA basis for the prior panel per map and model, kept beside the tile cache for the next drive.
    basis_path = None
    if options.cache_dir is not None:
        basis_path = options.cache_dir / "prior-pca" / f"{scene.map_id}.{model.model_id}.npz"
    painter = PriorPainter(basis_path)
    title_tag = "" if model.trained else "  [UNTRAINED WEIGHTS: predictions are not meaningful]"
    bar = tqdm(scene.frames, desc=f"{options.writer} {scene.scene_id}", unit="frame", disable=not options.progress)
    for k, frame in enumerate(bar):
        cams = CameraBatch.from_frame(loaded, frame)
        result = await vehicle.step(cams, frame.pose(), frame.timestamp)
        touched.update(result.tiles)
        coverage.append(result.prior_coverage)
        frames_with_prior += result.prior_coverage > 0
        pred = result.probabilities > ON_THRESHOLD
        gt_path = loaded.gt_path(frame)
        gt = load_gt(gt_path) if gt_path is not None else None
        if gt is not None:
            ious.add(pred, gt)
            changed_path = loaded.changed_path(frame)
            if changed_path is not None:
                changed_cells.add(pred, gt, load_gt(changed_path))
        if out is not None:
            save_masks(out / "predictions" / f"{k:06d}.png", pred)
            if write_vectors:
                elements = vectorize(result.probabilities, pred_bev, threshold=ON_THRESHOLD)
                for el in elements:
                    vector_counts[el.label] += 1
                doc = to_geojson(
                    elements,
                    frame.pose(),
                    scene_id=scene.scene_id,
                    map_id=scene.map_id,
                    frame=k,
                    timestamp=frame.timestamp,
                )
                (out / "vectors" / f"{k:06d}.geojson").write_text(json.dumps(doc))
            if options.pictures:
                title = f"{scene.scene_id} frame {k} t={frame.timestamp:.1f}s {frame.weather}{title_tag}"
                frame_picture(
                    cams.raw, result.probabilities, result.prior, gt, title=title, prior_painter=painter
                ).save(out / "frames" / f"{k:06d}.png")
        bar.set_postfix(prior=f"{result.prior_coverage:.0%}", queued=vehicle.uploader.pending_tiles)
        if options.on_frame is not None:
            maybe = options.on_frame(k)
            if maybe is not None:
                await maybe
    drained = await vehicle.close(drain_timeout_s=options.drain_timeout_s)

    traffic, up = client.traffic, vehicle.uploader.stats
    km = distance_km(loaded)
    summary: dict[str, Any] = {
        "scene_id": scene.scene_id,
        "map_id": scene.map_id,
        "writer": options.writer,
        "weights": {"trained": model.trained, "description": model.description},
        "frames": vehicle.stats.frames,
        "km_driven": round(km, 4),
        "tiles": {
            "touched": len(touched),
            "read": traffic.tiles_read,
            "not_modified": traffic.tiles_not_modified,
            "written": traffic.tiles_written,
            "written_as_delta": traffic.deltas_written,
        },
        "upload_policy": asdict(vehicle.uploader.policy),
        "bytes": {
            "down": traffic.bytes_down,
            "up": traffic.bytes_up,
            "per_km_down": per_km(traffic.bytes_down, km),
            "per_km_up": per_km(traffic.bytes_up, km),
            "by_kind": {
                kind: asdict(t) | {"per_km_up": per_km(t.up, km), "per_km_down": per_km(t.down, km)}
                for kind, t in sorted(traffic.by_kind.items())
            },
        },
        "requests": traffic.requests,
        "requests_per_km": per_km(traffic.requests, km),
        "staleness_s": percentiles_s(up.staleness_s),
        "conflicts": up.conflicts,
        "rebases": up.rebases,
        "uploads": {k: v for k, v in asdict(up).items() if k != "staleness_s"},
        "pending_tiles_at_exit": vehicle.uploader.pending_tiles,
        "all_uploads_committed": drained,
        "spool": spool_summary(vehicle),
        "prior": {
            "frames_with_prior": int(frames_with_prior),
            "mean_coverage": round(float(np.mean(coverage)), 4),
        },
        "cache": {
            "hits": vehicle.cache.hits,
            "misses": vehicle.cache.misses,
            "offline": vehicle.cache.offline_misses,
            "freshness": client.freshness,  # as used at the end: "batch" when the server had no heads request
            "disk": {
                "loaded": vehicle.cache.disk_loaded,
                "saved": vehicle.cache.disk_saved,
                "rejected": vehicle.cache.disk_rejected,
            },
        },
        "latency_ms": percentiles_ms(vehicle.stats.latencies_s),
        "tile_wait_ms": percentiles_ms(vehicle.stats.waits_s),
        "recomputed_after_rebase": vehicle.stats.recomputed,
        "acked_etags": traffic.acked_etags,
        "acked_observations": vehicle.uploader.acknowledged_ids(),  # tile → ObservationIds, for the audit
    }
    if ious.frames:
        summary["metrics"] = ious.summary()
    if changed_cells.cells:
        summary["metrics_changed_cells"] = changed_cells.summary()
    if write_vectors:
        summary["vectors"] = {"files": len(scene.frames), "elements": vector_counts}
    if out is not None:
        (out / "summary.json").write_text(json.dumps(public_summary(summary), indent=2))
    return summary


_AUDIT_ONLY = ("acked_etags", "acked_observations")


def spool_summary(vehicle: Vehicle) -> dict[str, Any] | None:
    """The upload spool at exit (None: the vehicle kept none): what waits on disk for the next start."""
    spool = vehicle.spool
    if spool is None:
        return None
    pending = spool.pending()
    return {
        "folder": str(spool.folder),
        "run": spool.run,
        "pending_observations": len(pending),
        "pending_tile_updates": sum(len(k) for k in pending.values()),
        "bytes": spool.bytes,
        **asdict(spool.stats),
    }


def public_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary without the bookkeeping that only the fleet audit needs."""
    return {k: v for k, v in summary.items() if k not in _AUDIT_ONLY}
