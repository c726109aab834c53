"""Map elements as vectors: :class:`MapElement` (a divider, boundary or crossing instance) and GeoJSON in and out.

A :class:`MapElement` is one instance of a map class in the **ego frame** (metres, x forward, y
left): dividers and boundaries are shapely ``LineString``s, crossings ``Polygon``s (their exterior;
a crossing has no holes).

:func:`to_geojson` writes a frame's elements in the **map frame** (the pose's transform from
:mod:`nmp.contract.geometry`); :func:`from_geojson` reads them back.  Coordinates are map-frame metres
(a local Cartesian frame, not WGS84 longitude/latitude as RFC 7946 assumes): a GIS tool opens the
file as a planar layer.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, mapping, shape

from nmp.contract.geometry import Pose
from nmp.contract.scene import CLASSES

__all__ = ["LINE_CLASSES", "MapElement", "VectorFormatError", "from_geojson", "read_geojson", "to_geojson"]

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
