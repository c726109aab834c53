"""Instance quality of vector maps: Chamfer-distance AP per class at 0.5 / 1.0 / 1.5 m, and mAP.

The protocol of VectorMapNet and MapTR (HDMapNet's Table 2 uses the same thresholds):

1. Each instance is sampled every ``spacing_m`` along its line (a crossing along its outline),
   both ends included.
2. The Chamfer distance between a prediction ``P`` and a GT instance ``G`` of the same class is the
   mean of the two directed means: ``½ (mean_{p∈P} min_{g∈G} |p−g| + mean_{g∈G} min_{p∈P} |p−g|)``.
3. Per frame and class, predictions are taken in descending score order; each goes to the GT
   instance nearest to it (smallest Chamfer distance).  It is a true positive when that distance is
   at most the threshold and that GT instance is not yet taken, otherwise a false positive.
4. Over the whole evaluation set, the predictions of a class are ranked by score; AP is the area
   under the precision–recall curve with precision made monotone (VOC "area" AP).  mAP is the mean
   over classes and thresholds.  APs are in percent, like the IoUs of :mod:`evaluation.metrics`.

Matching happens per frame and the precision–recall curve is pooled over all frames (as IoU sums
intersections and unions over the set); HDMapNet's own code instead averages per-frame APs, which
lets near-empty frames weigh as much as busy ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.spatial.distance import cdist
from shapely.geometry import LineString, Polygon

from nmp.contract.scene import CLASSES
from nmp.maps.vectors import MapElement

__all__ = ["THRESHOLDS_M", "VectorAPAccumulator", "average_precision", "chamfer_distance", "sample_points"]

#: Chamfer-distance thresholds of the AP, metres.
THRESHOLDS_M = (0.5, 1.0, 1.5)


def sample_points(geometry: LineString | Polygon, spacing_m: float) -> np.ndarray:
    """Points every ``spacing_m`` along a line (a polygon's outline), both ends included: ``(N, 2)`` metres."""
    line = geometry.exterior if isinstance(geometry, Polygon) else geometry
    length = line.length
    steps = np.append(np.arange(0.0, length, spacing_m), length)
    return shapely.get_coordinates(shapely.line_interpolate_point(line, steps))


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance (mean of the two directed mean nearest-point distances) of ``(N, 2)``, ``(M, 2)``."""
    d = cdist(a, b)
    return 0.5 * (float(d.min(axis=1).mean()) + float(d.min(axis=0).mean()))


def _box_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between the bounding boxes of two point sets: a lower bound of their Chamfer distance."""
    gap = np.maximum(0.0, np.maximum(a.min(axis=0) - b.max(axis=0), b.min(axis=0) - a.max(axis=0)))
    return float(np.hypot(*gap))


def average_precision(scores: np.ndarray, true_positive: np.ndarray, n_gt: int) -> float:
    """VOC "area" AP in percent of a ranked detection list; NaN when there is no GT instance.

    Args:
        scores: ``(N,)`` prediction scores; ties keep the given order.
        true_positive: ``(N,)`` bool, whether each prediction was matched.
        n_gt: number of GT instances.
    """
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    tp = np.asarray(true_positive, dtype=bool)[order]
    tps, fps = np.cumsum(tp), np.cumsum(~tp)
    recall = tps / n_gt
    precision = tps / np.maximum(tps + fps, 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]  # the best precision at this recall or beyond
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return 100.0 * float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


@dataclass
class _ClassRecord:
    scores: list[float] = field(default_factory=list)
    true_positive: list[np.ndarray] = field(default_factory=list)  # one (T,) bool row per prediction
    n_gt: int = 0


@dataclass
class VectorAPAccumulator:
    """Add each frame's predicted and GT :class:`MapElement` lists (same frame, metres); read AP and mAP.

    ``thresholds`` are the Chamfer-distance thresholds (m); ``spacing_m`` the sampling step along
    each instance (small against the smallest threshold).
    """

    thresholds: tuple[float, ...] = THRESHOLDS_M
    spacing_m: float = 0.15
    frames: int = 0
    _records: dict[str, _ClassRecord] = field(
        init=False, repr=False, default_factory=lambda: {c: _ClassRecord() for c in CLASSES}
    )

    def __post_init__(self) -> None:
        self.thresholds = tuple(float(t) for t in self.thresholds)
        if not self.thresholds or min(self.thresholds) <= 0 or self.spacing_m <= 0:
            raise ValueError("thresholds and spacing_m must be positive")

    def add(self, pred: Sequence[MapElement], gt: Sequence[MapElement]) -> None:
        """One frame: match ``pred`` to ``gt`` per class, greedily in descending score order."""
        for name, rec in self._records.items():
            p = sorted((e for e in pred if e.label == name), key=lambda e: -e.score)
            g = [e for e in gt if e.label == name]
            rec.n_gt += len(g)
            if not p:
                continue
            rec.scores += [e.score for e in p]
            rec.true_positive += list(self._match(p, g))
        self.frames += 1

    def _match(self, pred: list[MapElement], gt: list[MapElement]) -> np.ndarray:
        """``(P, T)`` bool: whether each prediction (in the given order) is a true positive at each threshold."""
        tp = np.zeros((len(pred), len(self.thresholds)), dtype=bool)
        if not gt:
            return tp
        pts_p = [sample_points(e.geometry, self.spacing_m) for e in pred]
        pts_g = [sample_points(e.geometry, self.spacing_m) for e in gt]
        cutoff = max(self.thresholds)
        cd = np.full((len(pred), len(gt)), np.inf)
        for i, a in enumerate(pts_p):
            for j, b in enumerate(pts_g):
                if _box_gap(a, b) <= cutoff:  # farther pairs cannot match at any threshold
                    cd[i, j] = chamfer_distance(a, b)
        nearest = cd.argmin(axis=1)
        for t, threshold in enumerate(self.thresholds):
            taken = np.zeros(len(gt), dtype=bool)
            for i, j in enumerate(nearest):
                if cd[i, j] <= threshold and not taken[j]:
                    taken[j] = True
                    tp[i, t] = True
        return tp

    def ap(self) -> dict[str, dict[float, float]]:
        """Class → threshold (m) → AP in percent (NaN for a class with no GT instance in the whole set)."""
        out: dict[str, dict[float, float]] = {}
        for name, rec in self._records.items():
            tp = np.array(rec.true_positive, dtype=bool).reshape(-1, len(self.thresholds))
            scores = np.asarray(rec.scores, dtype=np.float64)
            out[name] = {t: average_precision(scores, tp[:, k], rec.n_gt) for k, t in enumerate(self.thresholds)}
        return out

    def mean_ap(self) -> float:
        """mAP: the mean over classes (that have GT) and thresholds, percent."""
        vals = [v for per in self.ap().values() for v in per.values() if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def summary(self) -> dict[str, float | int]:
        """Flat, JSON-ready: ``ap_<class>@<t>``, ``ap_<class>`` (mean over thresholds), ``map@<t>``, ``map``, counts."""
        ap = self.ap()
        out: dict[str, float | int] = {}
        for name, per in ap.items():
            for t, v in per.items():
                out[f"ap_{name}@{t:.1f}"] = v
            vals = [v for v in per.values() if not np.isnan(v)]
            out[f"ap_{name}"] = float(np.mean(vals)) if vals else float("nan")
        for t in self.thresholds:
            vals = [ap[name][t] for name in ap if not np.isnan(ap[name][t])]
            out[f"map@{t:.1f}"] = float(np.mean(vals)) if vals else float("nan")
        out["map"] = self.mean_ap()
        for name, rec in self._records.items():
            out[f"gt_{name}"] = rec.n_gt
            out[f"pred_{name}"] = len(rec.scores)
        out["frames"] = self.frames
        return out
