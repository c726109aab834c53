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
from collections.abc import Callable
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


def controlled_table(acc: dict[tuple[str, str], IoUAccumulator]) -> dict[str, Any]:
    """``{"k": {"nmp": summary}, …, "baseline": summary}`` of the controlled curve (baseline: the same frames)."""
    ks = sorted(int(g.split(":")[1]) for m, g in acc if m == "nmp" and g.startswith("prior:") and g != "prior:target")
    table: dict[str, Any] = {str(k): {"nmp": acc[("nmp", f"prior:{k}")].summary()} for k in ks}
    for method in ("baseline", "nmp_empty_prior"):
        if (method, "prior:target") in acc:
            table[method] = acc[(method, "prior:target")].summary()
    return table


def controlled_curve(
    dataset: SimDataset,
    replay: list[str],
    nmp_step: Callable[[FrameRef], tuple[np.ndarray, torch.Tensor]],
    prior: GlobalPrior,
    *,
    score_fn: Callable[[str, FrameRef, torch.Tensor], None],
) -> None:
    """mIoU against the number of earlier traversals with everything else held fixed (acceptance C2).

    For every area, its *last* traversal is the target; for ``k = 0 … K`` the prior is reset, the
    area's first ``k`` traversals are replayed to build it, then the target is run and scored as
    ``nmp`` in group ``prior:k``.  The frames, weather and traffic scored are the same for every
    ``k`` (unlike grouping frames by their traversal index), so the curve shows the prior alone.
    """
    by_area: dict[str, list[str]] = defaultdict(list)
    for rel in replay:
        by_area[dataset.record(rel)["area"]].append(rel)
    for scenes in by_area.values():
        target = dataset.frames(scenes[-1:])
        for k in range(len(scenes)):
            prior.reset()
            for ref in dataset.frames(scenes[:k]):
                nmp_step(ref)
            for ref in target:
                score_fn(f"prior:{k}", ref, nmp_step(ref)[1])
    prior.reset()


def evaluate_base(
    config: ExperimentConfig,
    base: BaseModelSpec,
    data: DataSpec,
    *,
    controlled_traversals: bool = False,
    progress: bool = True,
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
    last_traversal: dict[str, int] = {}
    for ref in refs:
        last_traversal[ref.area] = max(last_traversal.get(ref.area, 0), ref.traversal)

    def score(method: str, ref: FrameRef, logits: torch.Tensor) -> None:
        pred = (torch.sigmoid(logits) > threshold).numpy()
        gt = cache.gt(ref)
        if method.startswith("prior:"):  # the controlled curve: its own groups only
            acc[("nmp", method)].add(pred, gt)
            return
        if ref.traversal == last_traversal.get(ref.area):
            acc[(method, "prior:target")].add(pred, gt)  # the controlled curve's frames, without the prior
        acc[(method, f"traversals:{ref.traversal}")].add(pred, gt)
        if ref.scene in scored:
            acc[(method, "all")].add(pred, gt)
            acc[(method, f"weather:{ref.weather}")].add(pred, gt)
            acc[(method, "range:near")].add(pred[..., ~far], gt[..., ~far])
            acc[(method, "range:far")].add(pred[..., far], gt[..., far])

    def nmp_step(ref: FrameRef) -> tuple[np.ndarray, torch.Tensor]:
        """Read the prior at the frame's pose, fuse, write ``p_t`` back; ``(p_{t-1}, logits)``."""
        pose = cache.pose(ref)
        current = torch.from_numpy(cache.features(ref).astype(np.float32))[None]
        before = prior.read(dataset.map_id, pose)
        fused = nmp.fuse(current, torch.from_numpy(before)[None])
        prior.write(dataset.map_id, pose, fused.prior_next[0].numpy())
        return before, nmp.decode(fused.prior_next)[0]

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
            before, logits = nmp_step(ref)
            coverage[ref.traversal].append(float((np.abs(before).sum(axis=0) > 0).mean()))
            score("nmp", ref, logits)
            pb.update(1)
        if controlled_traversals:
            controlled_curve(dataset, replay, nmp_step, prior, score_fn=score)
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
        "by_prior_traversals": controlled_table(acc) if controlled_traversals else None,
        "seconds": round(seconds, 1),
    }
    base_m, nmp_m = result["methods"]["baseline"], result["methods"]["nmp"]
    result["gain"] = {k: round(nmp_m[k] - base_m[k], 3) for k in base_m if k != "frames"}
    return result


def evaluate_experiment(
    config: ExperimentConfig, *, bases: list[str] | None = None, progress: bool = True
) -> dict[str, Any]:
    """Every base model (or those named) on the main dataset's test areas and on each held-out dataset."""
    chosen = config.bases if bases is None else [config.base(b) for b in bases]
    out: dict[str, Any] = {"experiment": config.name, "datasets": {}}
    for data in [config.data, *config.eval.heldout]:
        controlled = config.eval.controlled_traversals and data is config.data
        out["datasets"][data.name] = {
            b.name: evaluate_base(config, b, data, controlled_traversals=controlled, progress=progress) for b in chosen
        }
    return out
