"""A predicted BEV raster → map elements: polylines and polygons (:class:`nmp.maps.vectors.MapElement`).

:func:`vectorize` reads masks on a :class:`contract.geometry.BevSpec`
(rows = ego y ascending, columns = ego x ascending, as :mod:`sim.gt` draws them):

* lines — each connected stroke is thinned to its one-pixel skeleton (scikit-image), the skeleton
  pixels are joined to their 8-neighbours and merged into maximal paths (shapely ``line_merge``,
  which splits at junctions), spurs shorter than ``spur_m`` that the thinning leaves at a line's
  side are dropped, and each path is simplified (Douglas–Peucker, one cell by default);
* crossings — each 8-connected component is traced along its pixel edges (marching squares at 0.5)
  into a polygon, then simplified by at most 0.4 cell: marching squares cuts each pixel corner by
  half a cell, and a coarser tolerance would let a whole straight edge move inwards by that half.

Scores: with probabilities, the mean probability over the skeleton pixels of a line or the pixels
of a crossing; with boolean masks every element scores 1.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from skimage.measure import find_contours, label
from skimage.morphology import skeletonize

from nmp.contract.geometry import BevSpec
from nmp.contract.scene import CLASSES
from nmp.maps.vectors import LINE_CLASSES, MapElement

__all__ = ["vectorize"]


def _pixels_to_ego(bev: BevSpec):
    """``(N, 2)`` ``(row, col)`` pixel coordinates (cell centres at integers) → ego ``(x, y)`` metres."""
    r = bev.resolution_m

    def fn(rc: np.ndarray) -> np.ndarray:
        return np.stack([bev.x_range[0] + (rc[:, 1] + 0.5) * r, bev.y_range[0] + (rc[:, 0] + 0.5) * r], axis=-1)

    return fn


def _skeleton_graph(skeleton: np.ndarray) -> list[LineString]:
    """Two-point segments joining every skeleton pixel to its 8-neighbours, in ``(row, col)`` coordinates.

    A diagonal is left out where the two pixels also share a 4-neighbour on the skeleton: it would
    close a three-pixel triangle, which ``line_merge`` would read as a junction.
    """
    s = skeleton
    steps = [
        ((0, 1), s[:, :-1] & s[:, 1:]),
        ((1, 0), s[:-1, :] & s[1:, :]),
        ((1, 1), s[:-1, :-1] & s[1:, 1:] & ~s[:-1, 1:] & ~s[1:, :-1]),
        ((1, -1), s[:-1, 1:] & s[1:, :-1] & ~s[:-1, :-1] & ~s[1:, 1:]),
    ]
    segments = []
    for (dr, dc), on in steps:
        rr, cc = np.nonzero(on)
        if dc < 0:
            cc = cc + 1  # the anti-diagonal mask is indexed from column 1
        start = np.stack([rr, cc], axis=-1).astype(np.float64)
        segments.append(np.stack([start, start + (dr, dc)], axis=1))
    segs = np.concatenate(segments) if segments else np.zeros((0, 2, 2))
    return list(shapely.linestrings(segs)) if len(segs) else []


def _merge(segments: Sequence[LineString]) -> list[LineString]:
    if not segments:
        return []
    return [g for g in shapely.get_parts(shapely.line_merge(shapely.MultiLineString(list(segments)))) if g.length > 0]


def _prune_spurs(paths: list[LineString], spur_px: float) -> list[LineString]:
    """Drop short paths that end free on one side and at a junction on the other (thinning artefacts)."""
    ends = Counter()
    for p in paths:
        c = p.coords
        ends[c[0]] += 1
        ends[c[-1]] += 1
    kept = []
    for p in paths:
        a, b = ends[p.coords[0]], ends[p.coords[-1]]
        spur = p.length < spur_px and min(a, b) == 1 and max(a, b) >= 3
        if not spur:
            kept.append(p)
    return kept


def _lines(
    on: np.ndarray,
    prob: np.ndarray,
    bev: BevSpec,
    label_: str,
    *,
    simplify_m: float,
    spur_m: float,
    min_length_m: float,
) -> list[MapElement]:
    paths = _merge(_skeleton_graph(skeletonize(on)))
    spur_px = spur_m / bev.resolution_m
    for _ in range(2):  # a pruned spur leaves its junction as a joint: merge the two sides again
        pruned = _prune_spurs(paths, spur_px)
        if len(pruned) == len(paths):
            break
        paths = _merge(pruned)
    to_ego = _pixels_to_ego(bev)
    out = []
    for path in paths:
        px = np.asarray(path.coords)  # skeleton pixel centres, exactly
        line = shapely.transform(path, to_ego)
        if line.length < min_length_m:
            continue
        rr, cc = px[:, 0].astype(np.int64), px[:, 1].astype(np.int64)
        score = float(prob[rr, cc].mean())
        out.append(MapElement(label_, line.simplify(simplify_m, preserve_topology=False), score))
    return out


def _polygons(
    on: np.ndarray, prob: np.ndarray, bev: BevSpec, label_: str, *, simplify_m: float, min_area_m2: float
) -> list[MapElement]:
    components = label(on, connectivity=2)
    to_ego = _pixels_to_ego(bev)
    out = []
    for k in range(1, int(components.max()) + 1):
        inside = components == k
        # Marching squares at 0.5 on the padded component runs along its pixel edges; the longest ring
        # is the outline (inner rings would be holes, which a crossing does not have).
        contours = find_contours(np.pad(inside, 1).astype(np.float32), 0.5)
        ring = max(contours, key=len) - 1.0
        if len(ring) < 4:
            continue
        poly = shapely.make_valid(Polygon(to_ego(ring)))
        parts = [g for g in shapely.get_parts(poly) if isinstance(g, Polygon)]
        if not parts:
            continue
        poly = max(parts, key=lambda g: g.area)
        if poly.area < min_area_m2:
            continue
        poly = poly.simplify(min(simplify_m, 0.4 * bev.resolution_m), preserve_topology=True)
        out.append(MapElement(label_, Polygon(poly.exterior), float(prob[inside].mean())))
    return out


def vectorize(
    masks: np.ndarray,
    bev: BevSpec,
    *,
    threshold: float = 0.5,
    simplify_m: float | None = None,
    spur_m: float = 1.0,
    min_length_m: float = 1.0,
    min_area_m2: float = 1.0,
) -> list[MapElement]:
    """A ``3 × H × W`` BEV raster (divider, crossing, boundary) → map elements in the ego frame.

    Args:
        masks: boolean masks, or probabilities in [0, 1] (a cell is on where ``p > threshold``).
        bev: the raster's grid; ``(H, W)`` must be ``bev.shape``.
        simplify_m: Douglas–Peucker tolerance of the lines (default: one cell); crossings use at most 0.4 cell.
        spur_m: side branches of a skeleton shorter than this are thinning artefacts and dropped.
        min_length_m, min_area_m2: smaller lines and crossings are dropped as noise.
    """
    masks = np.asarray(masks)
    if masks.shape != (len(CLASSES), *bev.shape):
        raise ValueError(f"masks must be {(len(CLASSES), *bev.shape)} for this BEV grid, got {masks.shape}")
    if masks.dtype == bool:
        on, prob = masks, masks.astype(np.float32)
    else:
        prob = masks.astype(np.float32)
        if not np.isfinite(prob).all():
            raise ValueError("probabilities contain NaN or Inf")
        on = prob > threshold
    tol = bev.resolution_m if simplify_m is None else simplify_m
    out: list[MapElement] = []
    for c, name in enumerate(CLASSES):
        if not on[c].any():
            continue
        if name in LINE_CLASSES:
            out += _lines(on[c], prob[c], bev, name, simplify_m=tol, spur_m=spur_m, min_length_m=min_length_m)
        else:
            out += _polygons(on[c], prob[c], bev, name, simplify_m=tol, min_area_m2=min_area_m2)
    return out
