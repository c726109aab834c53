"""Evaluation (DESIGN §8, paper Table 1): baseline vs +NMP from the same frozen base model.

Per dataset and base model, the evaluation scenes are replayed in chronological order with the
global prior starting empty.  Every frame is encoded once (the two models share the frozen
encoder, checked by weight digest); the baseline decodes ``o``, the NMP model reads the prior,
fuses, decodes ``p_t`` and writes ``p_t`` back.  The control ``nmp_empty_prior`` runs the same NMP
model with the prior always empty: it separates what the prior brings from what the retrained
decoder brings.  IoU per class sums intersections and unions over every scored frame.

Scored frames (the ``test`` split, or every later traversal of a held-out dataset) make the main
table; all replayed frames are also grouped by how many earlier traversals of their area exist
(0 = the first drive, whose prior is only what it wrote itself a moment ago).
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch

from contract.geometry import GridSpec
from evaluation import IoUAccumulator
from model import NMPModel, load_checkpoint
from training.config import BaseModelSpec, DataSpec, ExperimentConfig
from training.data import FrameRef, SimDataset, batches
from training.features import FeatureCache, encoder_digest
from training.prior import GlobalPrior
from training.progress import bar
from training.stage2 import TILE_CELLS, feature_folder

__all__ = ["METHODS", "evaluate_base", "evaluate_experiment"]

METHODS = ("baseline", "nmp", "nmp_empty_prior")


def _far_columns(model: NMPModel, far_m: float) -> np.ndarray:
    gt_bev = model.config.gt_bev
    xs = gt_bev.x_range[0] + (np.arange(gt_bev.width) + 0.5) * gt_bev.resolution_m
    return np.abs(xs) >= far_m


def evaluate_base(
    config: ExperimentConfig, base: BaseModelSpec, data: DataSpec, *, progress: bool = True
) -> dict[str, Any]:
    """Score ``base``'s baseline and +NMP models on ``data``; returns the JSON-able results."""
    baseline = load_checkpoint(config.run_dir(base.name, "stage1") / "model.pt").model
    nmp = load_checkpoint(config.run_dir(base.name, "stage2") / "model.pt").model
    if encoder_digest(baseline) != encoder_digest(nmp):
        raise ValueError(f"{base.name}: the +NMP model's encoder differs from the baseline's; stage 2 must freeze it")
    dataset = SimDataset(data.path)
    replay, scored = dataset.eval_scenes(data.areas)
    refs = dataset.frames(replay)
    cache = FeatureCache.build(
        feature_folder(config, base.name, data.name, "eval"),
        nmp,
        dataset,
        refs,
        progress=progress,
        desc=f"{base.name} encoding {data.name} frames",
    )
    cfg = nmp.config
    prior = GlobalPrior(GridSpec(cfg.bev.resolution_m, TILE_CELLS, cfg.channels), cfg.bev)
    far = _far_columns(nmp, config.eval.far_m)
    methods = [m for m in METHODS if m != "nmp_empty_prior" or config.eval.empty_prior_control]
    acc: dict[tuple[str, str], IoUAccumulator] = defaultdict(IoUAccumulator)
    coverage: dict[int, list[float]] = defaultdict(list)
    threshold = config.eval.threshold

    def score(method: str, ref: FrameRef, logits: torch.Tensor) -> None:
        pred = (torch.sigmoid(logits) > threshold).numpy()
        gt = cache.gt(ref)
        acc[(method, f"traversals:{ref.traversal}")].add(pred, gt)
        if ref.scene in scored:
            acc[(method, "all")].add(pred, gt)
            acc[(method, f"weather:{ref.weather}")].add(pred, gt)
            acc[(method, "range:near")].add(pred[..., ~far], gt[..., ~far])
            acc[(method, "range:far")].add(pred[..., far], gt[..., far])

    t0 = time.perf_counter()
    with torch.inference_mode(), bar(total=2 * len(refs), desc=f"{base.name} eval {data.name}", enabled=progress) as pb:
        # Without the prior the order does not matter: batch the baseline and the empty-prior control.
        for chunk in batches(refs, 8):
            current = torch.from_numpy(np.stack([cache.features(r) for r in chunk]).astype(np.float32))
            outputs = {"baseline": baseline.decode(current)}
            if "nmp_empty_prior" in methods:
                outputs["nmp_empty_prior"] = nmp.decode(nmp.fuse(current, torch.zeros_like(current)).prior_next)
            for method, logits in outputs.items():
                for ref, row in zip(chunk, logits):
                    score(method, ref, row)
            pb.update(len(chunk))
        # With the prior: one frame at a time, in time order, each reading what the earlier ones wrote.
        for ref in refs:
            pose = cache.pose(ref)
            current = torch.from_numpy(cache.features(ref).astype(np.float32))[None]
            before = prior.read(dataset.map_id, pose)
            coverage[ref.traversal].append(float((np.abs(before).sum(axis=0) > 0).mean()))
            fused = nmp.fuse(current, torch.from_numpy(before)[None])
            prior.write(dataset.map_id, pose, fused.prior_next[0].numpy())
            score("nmp", ref, nmp.decode(fused.prior_next)[0])
            pb.update(1)
    seconds = time.perf_counter() - t0

    def table(group: str) -> dict[str, Any]:
        return {m: acc[(m, group)].summary() for m in METHODS if (m, group) in acc}

    group_names = sorted({g for _, g in acc})
    by = defaultdict(dict)
    for g in group_names:
        kind, _, value = g.partition(":")
        if value:
            by[kind][value] = table(g)
    by_traversal = dict(sorted(by.get("traversals", {}).items(), key=lambda kv: int(kv[0])))
    for k, row in by_traversal.items():
        row["prior_coverage"] = round(float(np.mean(coverage[int(k)])), 4)
    result = {
        "dataset": str(data.path),
        "areas": data.areas,
        "map_id": dataset.map_id,
        "replayed_frames": len(refs),
        "scored_frames": acc[("baseline", "all")].frames,
        "methods": table("all"),
        "by_traversals": by_traversal,
        "by_weather": by.get("weather", {}),
        "by_range": {**by.get("range", {}), "far_m": config.eval.far_m},
        "seconds": round(seconds, 1),
    }
    base_m, nmp_m = result["methods"]["baseline"], result["methods"]["nmp"]
    result["gain"] = {k: round(nmp_m[k] - base_m[k], 3) for k in base_m if k != "frames"}
    return result


def evaluate_experiment(config: ExperimentConfig, *, progress: bool = True) -> dict[str, Any]:
    """Every base model on the main dataset's test areas and on each held-out dataset."""
    out: dict[str, Any] = {"experiment": config.name, "datasets": {}}
    for data in [config.data, *config.eval.heldout]:
        out["datasets"][data.name] = {b.name: evaluate_base(config, b, data, progress=progress) for b in config.bases}
    return out
