"""Map elements as vectors: a predicted BEV raster → polylines and polygons, and GeoJSON in and out.

A :class:`MapElement` is one instance of a map class in the **ego frame** (metres, x forward, y
left): dividers and boundaries are shapely ``LineString``s, crossings ``Polygon``s (their exterior;
a crossing has no holes).  :func:`vectorize` reads masks on a :class:`contract.geometry.BevSpec`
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

:func:`to_geojson` writes a frame's elements in the **map frame** (the pose's transform from
:mod:`contract.geometry`); :func:`from_geojson` reads them back.  Coordinates are map-frame metres
(a local Cartesian frame, not WGS84 longitude/latitude as RFC 7946 assumes): a GIS tool opens the
file as a planar layer.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, mapping, shape
from skimage.measure import find_contours, label
from skimage.morphology import skeletonize

from contract.geometry import BevSpec, Pose
from contract.scene import CLASSES

__all__ = [
    "LINE_CLASSES",
    "MapElement",
    "VectorFormatError",
    "from_geojson",
    "read_geojson",
    "to_geojson",
    "vectorize",
]

#: Classes drawn as polylines; the other one (crossing) is a polygon.
LINE_CLASSES = ("divider", "boundary")


class VectorFormatError(ValueError):
    """A GeoJSON document that is not a map-element FeatureCollection; the message names the feature."""


@dataclass(frozen=True, eq=False)
class MapElement:
    """One map instance: ``label`` (a class of :data:`contract.scene.CLASSES`), its geometry, a confidence in [0, 1].

    ``geometry`` is a ``LineString`` for dividers and boundaries, a ``Polygon`` for crossings, in metres
    (the ego frame unless a function says otherwise).
    """

    label: str
    geometry: LineString | Polygon
    score: float = 1.0

    def __post_init__(self) -> None:
        if self.label not in CLASSES:
            raise ValueError(f"label must be one of {CLASSES}, got {self.label!r}")
        want = Polygon if self.label == "crossing" else LineString
        if not isinstance(self.geometry, want):
            raise ValueError(f"a {self.label} is a {want.__name__}, got {self.geometry.geom_type}")
        if not math.isfinite(self.score):
            raise ValueError(f"score must be a finite number, got {self.score}")

    @property
    def points(self) -> np.ndarray:
        """Its vertices ``(N, 2)``: the line's, or the crossing's outline closed (first point repeated)."""
        ring = self.geometry.exterior if isinstance(self.geometry, Polygon) else self.geometry
        return np.asarray(ring.coords, dtype=np.float64)

    def transformed(self, fn) -> MapElement:
        """The same element with ``fn`` (``(N, 2)`` → ``(N, 2)`` points) applied to its coordinates."""
        return MapElement(self.label, shapely.transform(self.geometry, fn), self.score)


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


def to_geojson(elements: Sequence[MapElement], pose: Pose, **frame: Any) -> dict[str, Any]:
    """Ego-frame ``elements`` seen at ``pose`` → a GeoJSON FeatureCollection in the map frame (metres).

    ``frame`` (e.g. ``scene_id``, ``frame``, ``timestamp``) goes into every feature's properties and,
    with the pose, into the collection's foreign members, so one file says where it came from.
    """
    features = []
    for el in elements:
        geom = shapely.transform(el.geometry, pose.ego_to_global)
        props = {"class": el.label, "score": round(float(el.score), 4), **frame}
        features.append(
            {"type": "Feature", "geometry": mapping(shapely.set_precision(geom, 0.001)), "properties": props}
        )
    return {
        **frame,
        "type": "FeatureCollection",
        "reference_frame": "map",  # coordinates are map-frame metres (x east, y north), not longitude/latitude
        "pose": {"x": pose.x, "y": pose.y, "yaw": pose.yaw},
        "features": features,
    }


def from_geojson(doc: Mapping[str, Any], pose: Pose | None = None) -> list[MapElement]:
    """A FeatureCollection written by :func:`to_geojson` → elements (map frame, or ego frame at ``pose``)."""
    if not isinstance(doc, Mapping) or doc.get("type") != "FeatureCollection":
        raise VectorFormatError("not a GeoJSON FeatureCollection")
    features = doc.get("features")
    if not isinstance(features, list):
        raise VectorFormatError("FeatureCollection without a 'features' list")
    out = []
    for k, feat in enumerate(features):
        where = f"features[{k}]"
        if not isinstance(feat, Mapping) or feat.get("type") != "Feature":
            raise VectorFormatError(f"{where}: not a Feature")
        props = feat.get("properties") or {}
        name = props.get("class") if isinstance(props, Mapping) else None
        if name not in CLASSES:
            raise VectorFormatError(f"{where}.properties.class: must be one of {CLASSES}, got {name!r}")
        score = props.get("score", 1.0)
        if isinstance(score, bool) or not isinstance(score, int | float) or not math.isfinite(score):
            raise VectorFormatError(f"{where}.properties.score: must be a finite number, got {score!r}")
        try:
            geom = shape(feat.get("geometry"))
        except (AttributeError, TypeError, ValueError, KeyError, IndexError, shapely.errors.ShapelyError) as exc:
            raise VectorFormatError(f"{where}.geometry: not a GeoJSON geometry ({exc})") from None
        if geom.is_empty or not np.isfinite(shapely.get_coordinates(geom)).all():
            raise VectorFormatError(f"{where}.geometry: empty, or coordinates that are not finite numbers")
        try:
            el = MapElement(name, geom, float(score))
        except ValueError as exc:
            raise VectorFormatError(f"{where}: {exc}") from None
        out.append(el if pose is None else el.transformed(pose.global_to_ego))
    return out


def read_geojson(path: Path, pose: Pose | None = None) -> list[MapElement]:
    """:func:`from_geojson` of a file; every problem is a :class:`VectorFormatError` naming the file."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise VectorFormatError(f"{path}: cannot read: {exc.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise VectorFormatError(f"{path}: not JSON ({exc})") from None
    try:
        return from_geojson(doc, pose)
    except VectorFormatError as exc:
        raise VectorFormatError(f"{path}: {exc}") from None
