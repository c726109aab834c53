"""The nuScenes map expansion (``maps/expansion/<location>.json``, v1.3) ↔ the project's vector map.

Reading follows HDMapNet, which defines the map-segmentation task on nuScenes:

* divider  — ``lane_divider`` and ``road_divider`` lines;
* crossing — ``ped_crossing`` polygons;
* boundary — the outline (exterior and hole rings) of the union of the ``road_segment`` and
  ``lane`` polygons.  Polygons that touch no other are outlined as they are: the union would only
  re-start their rings at another vertex.

The result is a :class:`sim.world.World` (no road graph), so the one GT rasteriser
(:class:`sim.gt.GtRasterizer`) draws nuScenes GT exactly as it draws the simulator's.

Writing is the inverse for a simulated world: dashed dividers → ``lane_divider``, solid ones →
``road_divider``, crossings → ``ped_crossing``, and the road surface → ``road_segment`` polygons
whose rings are the world's boundaries (exterior counter-clockwise, holes clockwise, as
:func:`sim.surface.surface_to_world_parts` makes them), plus one ``drivable_area`` over them.
A world whose boundaries are not closed rings (a hand-made road) falls back to its
``road_surface`` polygons, whose outline then also closes the road's open ends.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pydantic import BaseModel, ConfigDict, Field
from shapely.geometry import LinearRing, Polygon
from shapely.strtree import STRtree

from nmp.interop.nuscenes.tables import NuScenesFormatError, validate_records
from nmp.maps.surface import hole_free_parts, polygons_of
from nmp.maps.world import Line, World

__all__ = ["MAP_VERSION", "expansion_from_world", "load_expansion", "world_from_expansion"]

MAP_VERSION = "1.3"

#: Every layer the devkit's ``NuScenesMap`` loads (an exported map has them all, most empty).
LAYERS = (
    "polygon",
    "line",
    "node",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)


class _Rec(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True, frozen=True)
    token: str = Field(min_length=1)


class _Node(_Rec):
    x: float
    y: float


class _Line(_Rec):
    node_tokens: list[str] = Field(min_length=2)


class _Hole(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True, frozen=True)
    node_tokens: list[str]


class _Polygon(_Rec):
    exterior_node_tokens: list[str] = Field(min_length=3)
    holes: list[_Hole] = Field(default_factory=list)


class _OnLine(_Rec):
    line_token: str


class _OnPolygon(_Rec):
    polygon_token: str


def load_expansion(path: Path) -> dict[str, Any]:
    """Read and validate a map expansion JSON: the layers the importer uses, every reference resolved."""
    what = f"maps/expansion/{path.name}"
    try:
        doc = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise NuScenesFormatError(f"{what}: missing (the map expansion of this location is required)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NuScenesFormatError(f"{what}: not readable JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise NuScenesFormatError(f"{what}: must be a JSON object of layers")
    version = doc.get("version", "1.0")
    if not isinstance(version, str) or version < MAP_VERSION:
        raise NuScenesFormatError(f"{what}: field version: map version {version!r}, {MAP_VERSION} or later needed")
    models = {
        "node": _Node,
        "line": _Line,
        "polygon": _Polygon,
        "lane_divider": _OnLine,
        "road_divider": _OnLine,
        "ped_crossing": _OnPolygon,
        "road_segment": _OnPolygon,
        "lane": _OnPolygon,
    }
    layers: dict[str, dict[str, Any]] = {}
    for name, model in models.items():
        if name not in doc:
            raise NuScenesFormatError(f"{what}: field {name}: missing layer")
        layers[name] = {r.token: r for r in validate_records(doc[name], model, f"{what} layer {name}")}

    def get(layer: str, token: str, src: str, rec: _Rec, field: str) -> Any:
        try:
            return layers[layer][token]
        except KeyError:
            raise NuScenesFormatError(
                f"{what}: layer {src} record (token {rec.token!r}) field {field}: no {layer} with token {token!r}"
            ) from None

    nodes = layers["node"]

    def points(tokens: list[str], src: str, rec: _Rec, field: str) -> np.ndarray:
        return np.array([(n.x, n.y) for n in (get("node", t, src, rec, field) for t in tokens)], dtype=np.float64)

    lines = {t: points(r.node_tokens, "line", r, "node_tokens") for t, r in layers["line"].items()}
    polygons = {
        t: (
            points(r.exterior_node_tokens, "polygon", r, "exterior_node_tokens"),
            [points(h.node_tokens, "polygon", r, "holes") for h in r.holes if len(h.node_tokens) >= 3],
        )
        for t, r in layers["polygon"].items()
    }
    credit = doc.get("attribution", "")  # not a nuScenes field: the exporter keeps a source's credit here
    out: dict[str, Any] = {"nodes": len(nodes), "attribution": credit if isinstance(credit, str) else ""}
    for name in ("lane_divider", "road_divider"):
        out[name] = [lines[get("line", r.line_token, name, r, "line_token").token] for r in layers[name].values()]
    for name in ("ped_crossing", "road_segment", "lane"):
        out[name] = [
            polygons[get("polygon", r.polygon_token, name, r, "polygon_token").token] for r in layers[name].values()
        ]
    return out


def _polygon(rings: tuple[np.ndarray, list[np.ndarray]]) -> Polygon:
    exterior, holes = rings
    return Polygon(exterior, holes)


def _outline(polygons: list[Polygon]) -> list[Polygon]:
    """The parts of the union of ``polygons``; one that touches no other is kept as it is (same rings)."""
    valid = [q for p in polygons for q in polygons_of(p)]
    if not valid:
        return []
    tree = STRtree(valid)
    left, right = tree.query(valid, predicate="intersects")
    degree = np.bincount(left[left != right], minlength=len(valid))
    alone = [p for p, d in zip(valid, degree) if d == 0]
    touching = [p for p, d in zip(valid, degree) if d > 0]
    return alone + (polygons_of(shapely.union_all(touching)) if touching else [])


def world_from_expansion(path: Path, map_id: str, *, attribution: str = "") -> World:
    """The map expansion at ``path`` as a :class:`World` in the location's own frame (``map_id``)."""
    layers = load_expansion(path)
    surface = _outline([_polygon(r) for r in layers["road_segment"] + layers["lane"]])
    return World(
        map_id=map_id,
        dividers=[Line(p, dashed=True) for p in layers["lane_divider"]]
        + [Line(p, dashed=False) for p in layers["road_divider"]],
        crossings=[ext for ext, _ in layers["ped_crossing"]],
        boundaries=[Line(np.asarray(r.coords, dtype=np.float64)) for p in surface for r in (p.exterior, *p.interiors)],
        road_surface=[
            np.asarray(q.exterior.coords, dtype=np.float64)[:-1] for p in surface for q in hole_free_parts(p)
        ],
        attribution=attribution or layers["attribution"],
    )


def _token(*parts: object) -> str:
    """A stable 32-hex token (nuScenes tokens look like this) for the thing named by ``parts``."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _surface_polygons(world: World) -> list[Polygon]:
    """The road surface as polygons with holes, from the boundary rings when they are closed."""
    rings = [ln.points for ln in world.boundaries]
    closed = rings and all(len(r) >= 4 and np.allclose(r[0], r[-1]) for r in rings)
    if not closed:
        return [Polygon(p) for p in world.road_surface if len(p) >= 3]
    outer = [LinearRing(r) for r in rings if LinearRing(r).is_ccw]
    holes = [LinearRing(r) for r in rings if not LinearRing(r).is_ccw]
    shells = [Polygon(r) for r in outer]
    assigned: list[list[LinearRing]] = [[] for _ in shells]
    for hole in holes:
        inside = [k for k, s in enumerate(shells) if s.contains(hole.representative_point())]
        if inside:  # the smallest shell around it
            assigned[min(inside, key=lambda k: shells[k].area)].append(hole)
    return [Polygon(s, h) for s, h in zip(outer, assigned)]


def expansion_from_world(world: World) -> dict[str, Any]:
    """A v1.3 map expansion document (every layer ``NuScenesMap`` loads) of ``world``'s vector map."""
    doc: dict[str, Any] = {name: [] for name in LAYERS}
    node_ids: dict[tuple[float, float], str] = {}

    def node(x: float, y: float) -> str:
        key = (float(x), float(y))
        if key not in node_ids:
            node_ids[key] = _token("node", len(node_ids))
            doc["node"].append({"token": node_ids[key], "x": key[0], "y": key[1]})
        return node_ids[key]

    def ring(points: np.ndarray) -> list[str]:
        pts = np.asarray(points)
        if len(pts) > 1 and np.array_equal(pts[0], pts[-1]):
            pts = pts[:-1]  # nuScenes rings are implicitly closed
        return [node(x, y) for x, y in pts]

    def polygon(exterior: np.ndarray, holes: list[np.ndarray] = ()) -> str:
        token = _token("polygon", len(doc["polygon"]))
        doc["polygon"].append(
            {"token": token, "exterior_node_tokens": ring(exterior), "holes": [{"node_tokens": ring(h)} for h in holes]}
        )
        return token

    def line(points: np.ndarray) -> str:
        token = _token("line", len(doc["line"]))
        doc["line"].append({"token": token, "node_tokens": [node(x, y) for x, y in np.asarray(points)]})
        return token

    drivable = _token("drivable_area", 0)
    segments = []
    for k, poly in enumerate(_surface_polygons(world)):
        pt = polygon(np.asarray(poly.exterior.coords), [np.asarray(h.coords) for h in poly.interiors])
        token = _token("road_segment", k)
        segments.append(pt)
        doc["road_segment"].append(
            {"token": token, "polygon_token": pt, "is_intersection": False, "drivable_area_token": drivable}
        )
    doc["drivable_area"].append({"token": drivable, "polygon_tokens": segments})
    for k, ln in enumerate(world.dividers):
        if len(ln.points) < 2:
            continue
        lt = line(ln.points)
        if ln.dashed:
            doc["lane_divider"].append(
                {
                    "token": _token("lane_divider", k),
                    "line_token": lt,
                    "lane_divider_segments": [
                        {"node_token": t, "segment_type": "DOUBLE_DASHED_WHITE"} for t in doc["line"][-1]["node_tokens"]
                    ],
                }
            )
        else:
            doc["road_divider"].append({"token": _token("road_divider", k), "line_token": lt, "road_segment_token": ""})
    for k, c in enumerate(world.crossings):
        if len(c) >= 3:
            doc["ped_crossing"].append(
                {"token": _token("ped_crossing", k), "polygon_token": polygon(c), "road_segment_token": ""}
            )
    x0, y0, x1, y1 = world.bounds()
    doc.update(
        version=MAP_VERSION,
        canvas_edge=[float(np.ceil(max(x1, 1.0) + 10)), float(np.ceil(max(y1, 1.0) + 10))],
        arcline_path_3={},
        connectivity={},
        attribution=world.attribution,
    )
    return doc
