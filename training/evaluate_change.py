"""A world that changes (the change table): once the road has changed, does the prior make the car see the old one?

A changing-world dataset (``nmp-sim dataset --change``) changes one stretch of road per area from a
chosen traversal on and marks, per frame, the GT cells the change altered.  Scored on those cells
only, by traversals since the change (0 = the first drive on the changed road):

=============  ==================================================================================
``baseline``   the matched baseline: no prior, so no memory of the old road
``nmp``        +NMP with the *stale* prior: it accumulated every earlier drive, before the change too
``nmp_fresh``  +NMP with a *fresh* prior: the drives before the change never happened (the prior an
               area would have if its map were rebuilt from scratch at the change)
=============  ==================================================================================

Two numbers per method and offset (:class:`evaluation.ChangedCellsAccumulator`, as ``nmp-client
replay`` reports them): mIoU on the changed cells (intersection and union counted inside them only;
a class with no union there is left out of the mean, as everywhere), and ``agreement``, the share of
changed cells (all classes) predicted as the new road — 0 % sees the old road, 100 % the new one.
Changes are placed where no other area drives (sim.changes.CLEAR_M), so an area's changed cells are
only ever written to the prior by that area's own drives.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
import torch

from nmp.evaluation import ChangedCellsAccumulator
from nmp.training.data import FrameRef, SimDataset, batches
from nmp.training.evaluate import ModelSet, check_time_order, decode_without_prior, new_prior, prior_step, replay
from nmp.training.features import FeatureCache
from nmp.training.progress import bar

__all__ = ["CHANGE_METHODS", "evaluate_change"]

CHANGE_METHODS = ("baseline", "nmp", "nmp_fresh")


def evaluate_change(
    models: ModelSet,
    dataset: SimDataset,
    cache: FeatureCache,
    refs: list[FrameRef],
    *,
    threshold: float = 0.5,
    progress: bool = True,
    desc: str = "change",
) -> dict[str, Any]:
    """Scores on the changed cells by traversals since the change, per method and pooled over every kind."""
    changes = dataset.changes
    if not changes:
        raise ValueError(f"{dataset.root}: the dataset records no change of the world (nmp-sim dataset --change)")
    check_time_order(dataset, refs)
    since = {r: r.traversal - changes[r.area]["traversal"] for r in refs if r.area in changes}
    acc: dict[tuple[str, str, int], ChangedCellsAccumulator] = defaultdict(ChangedCellsAccumulator)
    masks: dict[FrameRef, np.ndarray] = {}
    coverage: dict[tuple[str, int], list[float]] = defaultdict(list)  # share of the BEV the prior covered

    def score(method: str, ref: FrameRef, logits: torch.Tensor, before: np.ndarray | None = None) -> None:
        j = since.get(ref)
        if j is None or j < 0:
            return
        if before is not None:
            coverage[(method, j)].append(float((np.abs(before).sum(axis=0) > 0).mean()))
        mask = masks.get(ref)
        if mask is None:
            mask = masks[ref] = dataset.changed(ref)
        if mask is None or not mask.any():
            return
        pred = (torch.sigmoid(logits) > threshold).numpy()
        gt = cache.gt(ref)
        for kind in ("all", changes[ref.area]["kind"]):
            acc[(method, kind, j)].add(pred, gt, mask)

    prior = new_prior(models.nmp)
    step = prior_step(models.nmp, cache, prior, dataset.map_id)  # exact poses: the change is what is measured

    fresh = [r for r in refs if since.get(r, 0) >= 0]  # without the changed areas' drives before the change
    with torch.inference_mode(), bar(total=len(refs) * 2 + len(fresh), desc=desc, enabled=progress) as pb:
        for chunk in batches(refs, 8):
            current = torch.from_numpy(np.stack([cache.features(r) for r in chunk]).astype(np.float32))
            rows = decode_without_prior(models.baseline, current)
            for ref, row in zip(chunk, rows):
                score("baseline", ref, row)
            pb.update(len(chunk))
        for method, frames in (("nmp", refs), ("nmp_fresh", fresh)):
            for ref, before, logits in replay(frames, step, prior):
                score(method, ref, logits, before)
                pb.update(1)

    out: dict[str, Any] = {"changes": sorted(changes.values(), key=lambda c: c["area"]), "by_kind": {}}
    kinds = sorted({k for _, k, _ in acc})
    for kind in kinds:
        rows: dict[str, dict[str, Any]] = {}
        for j in sorted({j for _, k, j in acc if k == kind}):
            row = {m: acc[(m, kind, j)].summary() for m in CHANGE_METHODS if (m, kind, j) in acc}
            for m in row:
                if coverage[(m, j)]:
                    row[m]["prior_coverage"] = round(float(np.mean(coverage[(m, j)])), 4)
            rows[str(j)] = row
        out["by_kind"][kind] = rows
    return out
