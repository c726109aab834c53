"""Vector output (paper Table 2 analogue): Chamfer-distance AP of the vectorised predictions.

The raster methods of :mod:`training.evaluate`, scored as instances instead of cells: each scored
frame's probabilities (sigmoid of the logits on the decoder's grid, ``config.gt_bev``) become
polylines and polygons (:func:`evaluation.vectors.vectorize`), matched against the world's own map
elements at the frame's true pose (:class:`evaluation.vector_gt.VectorGt`), AP at 0.5 / 1.0 / 1.5 m
per class and mAP (:class:`evaluation.vector_ap.VectorAPAccumulator`, pooled over every scored frame).

=============  ==============================================================================
``base``       the stage-1 model (encoder + decoder), no prior; only when asked for (``methods``)
``baseline``   the matched baseline: stage 2 with the fusion off
``nmp``        +NMP, inter-trip: the prior accumulates over every earlier traversal
=============  ==============================================================================

As in :func:`training.evaluate.evaluate_models`, the frames are replayed in time order (refused if
they are not) with the prior starting empty, and a frame reads the prior before its own observation
is written.  Poses are exact: the prior is read and written at the true pose, which is also where the
GT is cut (localisation error is :func:`~training.evaluate.evaluate_models`' business).

The GT comes from the dataset's ``world.json``, the world *before* any change of a changing-world
dataset (``nmp-sim dataset --change``): frames of a changed area from its change on are replayed
(they feed the prior) but not scored, since their GT would be the old road.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from nmp.contract.scene import CLASSES
from nmp.evaluation.vector_ap import VectorAPAccumulator
from nmp.evaluation.vectors import vectorize
from nmp.maps.vector_gt import VectorGt
from nmp.maps.vectors import MapElement
from nmp.maps.world import World
from nmp.training.data import FrameRef, SimDataset, batches
from nmp.training.evaluate import ModelSet, check_time_order, decode_without_prior, new_prior, prior_step, replay
from nmp.training.features import FeatureCache
from nmp.training.progress import bar

__all__ = ["VECTOR_METHODS", "evaluate_vectors"]

VECTOR_METHODS = ("base", "baseline", "nmp")


def evaluate_vectors(
    models: ModelSet,
    dataset: SimDataset,
    cache: FeatureCache,
    refs: list[FrameRef],
    scored: set[str],
    *,
    methods: Sequence[str] = ("baseline", "nmp"),
    threshold: float = 0.5,
    progress: bool = True,
    desc: str = "vectors",
) -> dict[str, Any]:
    """Vector AP of each method on the frames of ``scored`` scenes, replaying ``refs`` (chronological).

    Returns (JSON-ready; an AP is NaN for a class with no GT instance in the scored frames)::

        {"methods": {method: VectorAPAccumulator.summary()},    # ap_<class>@<t>, ap_<class>, map@<t>, map, counts
         "ap": {method: {row: {"0.5": AP, "1.0": AP, "1.5": AP, "mean": AP}}},  # rows: the classes, then "mAP"
         "gain": {metric: nmp − baseline} or None,             # the ap_* and map* metrics, percentage points
         "frames": scored frames, "replayed_frames": len(refs),
         "changed_frames_left_out": frames of changed areas not scored,
         "thresholds_m": [0.5, 1.0, 1.5], "threshold": threshold, "seconds": wall time}
    """
    unknown = [m for m in methods if m not in VECTOR_METHODS]
    if unknown or not methods:
        raise ValueError(f"methods must be a non-empty subset of {VECTOR_METHODS}, got {list(methods)}")
    check_time_order(dataset, refs)
    gt_bev = models.nmp.config.gt_bev
    world = World.load(dataset.root / dataset.manifest.get("world", "world.json"))
    vector_gt = VectorGt(world)
    # The manifest's changes (sim.changes): from its change on, an area drives a world that world.json is not.
    changes = {c["area"]: c["traversal"] for c in dataset.manifest.get("changes", [])}
    in_scored = [r for r in refs if r.scene in scored]
    targets = [r for r in in_scored if r.traversal < changes.get(r.area, r.traversal + 1)]
    target_set = set(targets)
    acc = {m: VectorAPAccumulator() for m in methods}
    gt: dict[FrameRef, list[MapElement]] = {}

    def score(method: str, ref: FrameRef, logits: torch.Tensor) -> None:
        if ref not in gt:
            gt[ref] = vector_gt(cache.pose(ref), gt_bev)  # the true pose, as the raster GT
        probabilities = torch.sigmoid(logits.float()).numpy()
        acc[method].add(vectorize(probabilities, gt_bev, threshold=threshold), gt[ref])

    prior = new_prior(models.nmp)
    step = prior_step(models.nmp, cache, prior, dataset.map_id)  # the true pose: vectors, not localisation

    without_prior = [m for m in ("base", "baseline") if m in methods]
    total = len(targets) * len(without_prior) + (len(refs) if "nmp" in methods else 0)
    t0 = time.perf_counter()
    with torch.inference_mode(), bar(total=total, desc=desc, enabled=progress) as pb:
        # Without a prior the order does not matter: only the scored frames, batched.
        for chunk in batches(targets if without_prior else [], 8):
            current = torch.from_numpy(np.stack([cache.features(r) for r in chunk]).astype(np.float32))
            logits = {}
            if "base" in methods:
                logits["base"] = models.base.decode(current)
            if "baseline" in methods:
                logits["baseline"] = decode_without_prior(models.baseline, current)
            for method, rows in logits.items():
                for ref, row in zip(chunk, rows):
                    score(method, ref, row)
            pb.update(len(without_prior) * len(chunk))
        if "nmp" in methods:
            for ref, _, logits in replay(refs, step, prior):  # every frame feeds the prior, scored or not
                if ref in target_set:
                    score("nmp", ref, logits)
                pb.update(1)

    summaries = {m: acc[m].summary() for m in methods}
    return {
        "methods": summaries,
        "ap": {m: _ap_table(acc[m], summaries[m]) for m in methods},
        "gain": _gain(summaries, "nmp", "baseline"),
        "frames": len(targets),
        "replayed_frames": len(refs),
        "changed_frames_left_out": len(in_scored) - len(targets),
        "thresholds_m": list(VectorAPAccumulator().thresholds),
        "threshold": threshold,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _ap_table(acc: VectorAPAccumulator, summary: dict[str, float | int]) -> dict[str, dict[str, float]]:
    """Rows: each class, then ``mAP``; columns: each threshold (m, as ``summary`` names it), then ``mean``."""
    per_class = acc.ap()
    table = {}
    for name in CLASSES:
        table[name] = {f"{t:.1f}": v for t, v in per_class[name].items()} | {"mean": summary[f"ap_{name}"]}
    table["mAP"] = {f"{t:.1f}": summary[f"map@{t:.1f}"] for t in acc.thresholds} | {"mean": summary["map"]}
    return table


def _gain(summaries: dict[str, dict[str, Any]], of: str, over: str) -> dict[str, float] | None:
    """``of − over`` for the AP metrics (not the instance counts); None without both methods."""
    if of not in summaries or over not in summaries:
        return None
    a, b = summaries[of], summaries[over]
    return {k: round(a[k] - b[k], 3) for k in b if k.startswith(("ap_", "map"))}
