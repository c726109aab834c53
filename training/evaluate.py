"""Evaluation (paper Tables 1 and 4): the stage-1 base, the matched baseline and +NMP on the same frames.

Per dataset and base model the evaluation scenes are replayed in chronological order (refused if
they are not) with the global prior starting empty.  Every frame is encoded once: all models of a
base share its frozen encoder (checked by weight digest).  Methods, each scored on the same frames:

=================  ==============================================================================
``base``           the stage-1 model (encoder + decoder), no prior
``baseline``       the matched baseline: stage 2 with the fusion off (same epochs, dropout, data)
``nmp``            +NMP, inter-trip: the prior accumulates over every earlier traversal
``nmp_intra``      +NMP, intra-trip: the prior reset at the start of every traversal (paper Table 4)
``nmp_no_prior``   +NMP with the prior always empty: a car on an unmapped road, or the client's
                   outage path (it drives on the empty prior)
=================  ==============================================================================

The prior is read and written at the pose the car *believes* (:mod:`sim.localization`, one
error draw per traversal), while images and GT stay at the true pose.  A frame reads the prior
*before* its own observation is written (:func:`replay`): nothing of a frame reaches the prior it
is scored with.  IoU per class sums intersections and unions over every scored frame.

Groups: ``all`` (the scored frames: the ``test`` split, or every later traversal of a held-out
dataset), ``first_drive`` (each area's first traversal, whose prior is only what it wrote itself),
per traversal index, weather and near/far range, and the controlled curve (the last traversal of
each area after ``k`` earlier ones, same frames for every ``k``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nmp.contract.geometry import GridSpec, Pose
from nmp.evaluation import IoUAccumulator
from nmp.model import NMPModel, load_checkpoint
from nmp.sim.localization import PoseError
from nmp.training.data import FrameRef, SimDataset, batches, believed_poses
from nmp.training.features import FeatureCache, encoder_digest
from nmp.training.prior import GlobalPrior
from nmp.training.progress import bar
from nmp.training.stage2 import TILE_CELLS

__all__ = [
    "METHODS",
    "ModelSet",
    "OutOfOrderError",
    "check_time_order",
    "decode_without_prior",
    "evaluate_models",
    "new_prior",
    "prior_step",
    "replay",
]

METHODS = ("base", "baseline", "nmp", "nmp_intra", "nmp_no_prior")

Step = Callable[[FrameRef], tuple[np.ndarray, torch.Tensor]]


class OutOfOrderError(ValueError):
    """Frames handed to a replay with the prior are not in time order (a future frame would leak)."""


@dataclass(frozen=True)
class ModelSet:
    """The models of one base and seed: stage 1, the matched baseline, and +NMP (one frozen encoder)."""

    base: NMPModel
    baseline: NMPModel
    nmp: NMPModel

    def __post_init__(self) -> None:
        digests = {encoder_digest(m) for m in (self.base, self.baseline, self.nmp)}
        if len(digests) != 1:
            raise ValueError("the three models must share one frozen encoder (stage 2 freezes the stage-1 encoder)")
        if self.baseline.config.uses_prior or not self.nmp.config.uses_prior:
            raise ValueError("baseline must be a model without prior fusion and nmp one with it")

    @classmethod
    def load(cls, base: Path, baseline: Path, nmp: Path) -> ModelSet:
        return cls(*(load_checkpoint(p).model.eval() for p in (base, baseline, nmp)))


def check_time_order(dataset: SimDataset, refs: Sequence[FrameRef]) -> None:
    """Refuse frames out of time order: replaying them would let a later drive's map reach an earlier frame."""
    last: tuple[float, float] | None = None
    for ref in refs:
        key = (float(dataset.record(ref.scene)["start_time"]), float(ref.timestamp))
        if last is not None and key < last:
            raise OutOfOrderError(
                f"frame {ref.scene}[{ref.index}] (t={ref.timestamp}) comes after a later frame; "
                "evaluation with a prior replays frames in time order only"
            )
        last = key


def replay(
    refs: Iterable[FrameRef], step: Step, prior: GlobalPrior, *, reset_per_traversal: bool = False
) -> Iterable[tuple[FrameRef, np.ndarray, torch.Tensor]]:
    """Run ``step`` frame by frame (``(ref, p_{t-1}, logits)`` each); the prior is reset at the start,
    and with ``reset_per_traversal`` at the start of every traversal (intra-trip only)."""
    prior.reset()
    scene = None
    for ref in refs:
        if reset_per_traversal and ref.scene != scene:
            prior.reset()
        scene = ref.scene
        before, logits = step(ref)
        yield ref, before, logits
    prior.reset()


def new_prior(model: NMPModel) -> GlobalPrior:
    """An empty global prior on ``model``'s grid (the tiles stage 2 trains on)."""
    cfg = model.config
    return GlobalPrior(GridSpec(cfg.bev.resolution_m, TILE_CELLS, model.prior_shape[0]), cfg.bev)


def prior_step(
    model: NMPModel, cache: FeatureCache, prior: GlobalPrior, map_id: str, poses: Mapping[FrameRef, Pose] | None = None
) -> Step:
    """One frame with the prior: read it at the pose the car believes (``poses``; default the true pose), fuse,
    write ``p_t`` back; ``(p_{t-1}, logits)``."""

    def step(ref: FrameRef) -> tuple[np.ndarray, torch.Tensor]:
        current = torch.from_numpy(cache.features(ref).astype(np.float32))[None]
        pose = cache.pose(ref) if poses is None else poses[ref]
        before = prior.read(map_id, pose)
        out = model.step(current, torch.from_numpy(before)[None])
        prior.write(map_id, pose, out.prior_next[0].numpy())
        return before, out.logits[0]

    return step


def decode_without_prior(model: NMPModel, current: torch.Tensor) -> torch.Tensor:
    """Logits of a batch of encoded frames with an empty prior (a model without fusion ignores it)."""
    return model.step(current).logits


PRIOR_TRAVERSALS = 5  # Table 3: a distance band "with ≥ 5 earlier traversals in the prior"


def _bands(model: NMPModel, edges_m: Sequence[float]) -> dict[str, np.ndarray]:
    """GT columns per distance band ahead or behind (``|x|``): ``{"0-30": mask, "30-50": …}``; empty bands left out."""
    if not edges_m:
        return {}
    gt_bev = model.config.gt_bev
    x = np.abs(gt_bev.x_range[0] + (np.arange(gt_bev.width) + 0.5) * gt_bev.resolution_m)
    lows = [0.0, *edges_m[:-1]]
    out = {f"{lo:g}-{hi:g}": (x >= lo) & (x < hi) for lo, hi in zip(lows, edges_m, strict=True)}
    return {k: cols for k, cols in out.items() if cols.any()}


def _far_columns(model: NMPModel, far_m: float) -> np.ndarray:
    gt_bev = model.config.gt_bev
    xs = gt_bev.x_range[0] + (np.arange(gt_bev.width) + 0.5) * gt_bev.resolution_m
    return np.abs(xs) >= far_m


def controlled_curve(
    dataset: SimDataset, replayed: list[str], step: Step, prior: GlobalPrior, score: Callable[..., None]
) -> None:
    """For every area, its *last* traversal scored after replaying its first ``k`` into an empty prior.

    The frames, weather and traffic scored are the same for every ``k`` (unlike grouping frames by
    traversal index), so the curve shows the prior alone.
    """
    by_area: dict[str, list[str]] = defaultdict(list)
    for rel in replayed:
        by_area[dataset.record(rel)["area"]].append(rel)
    for scenes in by_area.values():
        target = dataset.frames(scenes[-1:])
        for k in range(len(scenes)):
            for ref, _, logits in replay([*dataset.frames(scenes[:k]), *target], step, prior):
                if ref.scene == scenes[-1]:
                    score("nmp", f"prior:{k}", ref, logits)


def evaluate_models(
    models: ModelSet,
    dataset: SimDataset,
    cache: FeatureCache,
    refs: list[FrameRef],
    scored: set[str],
    *,
    pose_errors: Sequence[PoseError] = (PoseError(),),
    seed: int = 0,
    threshold: float = 0.5,
    far_m: float = 15.0,
    bands_m: Sequence[float] = (),
    controlled: bool = False,
    progress: bool = True,
    desc: str = "eval",
) -> dict[str, dict[str, Any]]:
    """Score every method on ``refs`` (chronological); returns ``{pose error label: results}``.

    Methods without a prior are the same at every pose error and are computed once; ``nmp_intra``
    and the controlled curve only at exact poses.
    """
    check_time_order(dataset, refs)
    prior = new_prior(models.nmp)
    far = _far_columns(models.nmp, far_m)
    bands = _bands(models.nmp, bands_m)
    last_traversal: dict[str, int] = {}
    for ref in refs:
        last_traversal[ref.area] = max(last_traversal.get(ref.area, 0), ref.traversal)
    acc: dict[tuple[str, str], IoUAccumulator] = defaultdict(IoUAccumulator)
    coverage: dict[int, list[float]] = defaultdict(list)

    def score(method: str, group: str | None, ref: FrameRef, logits: torch.Tensor) -> None:
        pred = (torch.sigmoid(logits) > threshold).numpy()
        gt = cache.gt(ref)
        if group is not None:  # the controlled curve: its own groups only
            acc[(method, group)].add(pred, gt)
            return
        if ref.traversal == last_traversal[ref.area]:
            acc[(method, "prior:target")].add(pred, gt)  # the controlled curve's frames
        if ref.traversal == 0:
            acc[(method, "first_drive")].add(pred, gt)
        acc[(method, f"traversals:{ref.traversal}")].add(pred, gt)
        if ref.scene in scored:
            acc[(method, "all")].add(pred, gt)
            acc[(method, f"weather:{ref.weather}")].add(pred, gt)
            acc[(method, "range:near")].add(pred[..., ~far], gt[..., ~far])
            acc[(method, "range:far")].add(pred[..., far], gt[..., far])
            for name, cols in bands.items():
                acc[(method, f"band:{name}")].add(pred[..., cols], gt[..., cols])
                if ref.traversal >= PRIOR_TRAVERSALS:  # the prior holds this many earlier drives (Table 3)
                    acc[(method, f"band_prior:{name}")].add(pred[..., cols], gt[..., cols])

    out: dict[str, dict[str, Any]] = {}
    passes = 3 + 2 + (len(pose_errors) - 1)
    t0 = time.perf_counter()
    with torch.inference_mode(), bar(total=passes * len(refs), desc=desc, enabled=progress) as pb:
        # Without a prior the order does not matter: batch them.
        for chunk in batches(refs, 8):
            current = torch.from_numpy(np.stack([cache.features(r) for r in chunk]).astype(np.float32))
            logits = {
                "base": models.base.decode(current),
                "baseline": decode_without_prior(models.baseline, current),
                "nmp_no_prior": decode_without_prior(models.nmp, current),
            }
            for method, rows in logits.items():
                for ref, row in zip(chunk, rows):
                    score(method, None, ref, row)
            pb.update(3 * len(chunk))
        shared = dict(acc)
        for error in pose_errors:
            acc = defaultdict(IoUAccumulator, {k: v for k, v in shared.items()})
            coverage = defaultdict(list)
            step = prior_step(models.nmp, cache, prior, dataset.map_id, believed_poses(cache.pose, refs, error, seed))
            for ref, before, logits in replay(refs, step, prior):
                coverage[ref.traversal].append(float((np.abs(before).sum(axis=0) > 0).mean()))
                score("nmp", None, ref, logits)
                pb.update(1)
            if error.exact:
                for ref, _, logits in replay(refs, step, prior, reset_per_traversal=True):
                    score("nmp_intra", None, ref, logits)
                    pb.update(1)
                if controlled:
                    controlled_curve(dataset, list(dict.fromkeys(r.scene for r in refs)), step, prior, score)
            out[error.label] = _summarise(acc, coverage, error, len(refs), controlled and error.exact)
    seconds = round(time.perf_counter() - t0, 1)
    for result in out.values():
        result["seconds"] = seconds
    return out


def _summarise(
    acc: dict[tuple[str, str], IoUAccumulator],
    coverage: dict[int, list[float]],
    error: PoseError,
    replayed: int,
    controlled: bool,
) -> dict[str, Any]:
    def table(group: str) -> dict[str, Any]:
        return {m: acc[(m, group)].summary() for m in METHODS if (m, group) in acc}

    by: dict[str, dict[str, Any]] = defaultdict(dict)
    for _, g in acc:
        kind, _, value = g.partition(":")
        if value and kind != "prior":
            by[kind][value] = table(g)
    by_traversal = dict(sorted(by.get("traversals", {}).items(), key=lambda kv: int(kv[0])))
    for k, row in by_traversal.items():
        row["prior_coverage"] = round(float(np.mean(coverage[int(k)])), 4) if coverage[int(k)] else None
    curve = None
    if controlled:
        ks = sorted(int(g.split(":")[1]) for m, g in acc if m == "nmp" and g.startswith("prior:") and g[6:].isdigit())
        curve = {str(k): {"nmp": acc[("nmp", f"prior:{k}")].summary()} for k in ks}
        curve.update({m: acc[(m, "prior:target")].summary() for m in METHODS if (m, "prior:target") in acc})
    methods = table("all")
    first = table("first_drive")
    result = {
        "pose_error": error.model_dump(),
        "replayed_frames": replayed,
        "scored_frames": acc[("baseline", "all")].frames,
        "methods": methods,
        "first_drive": first,
        "by_traversals": by_traversal,
        "by_weather": by.get("weather", {}),
        "by_range": by.get("range", {}),
        "by_band": by.get("band", {}),
        "by_band_prior": by.get("band_prior", {}),
        "by_prior_traversals": curve,
    }

    def gain(rows: dict[str, Any], of: str, over: str) -> dict[str, float] | None:
        if of not in rows or over not in rows:
            return None
        return {k: round(rows[of][k] - rows[over][k], 3) for k in rows[over] if k != "frames"}

    result["gain"] = gain(methods, "nmp", "baseline")  # the fair one: matched baseline
    result["gain_over_stage1"] = gain(methods, "nmp", "base")
    result["gain_inter_over_intra"] = gain(methods, "nmp", "nmp_intra")
    result["no_prior_vs_baseline"] = gain(methods, "nmp_no_prior", "baseline")
    result["first_drive_vs_baseline"] = gain(first, "nmp", "baseline")
    return result
