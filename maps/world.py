"""A driving world: the vector map of one map frame (x east, y north, metres) plus a road graph for routing.

Sources build it (``sim.procedural``, ``sim.sumo``); cameras render it; GT rasterises it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Line:
    """A polyline, ``points`` shape ``(N, 2)``; ``dashed`` for broken lane paint."""

    points: np.ndarray
    dashed: bool = False


@dataclass
class RoadEdge:
    """A directed drivable edge of the road graph: its centreline from node ``start`` to node ``end``."""

    start: str
    end: str
    centerline: np.ndarray  # (N, 2)
    lanes: int = 1
    speed_mps: float = 13.9

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.centerline, axis=0), axis=1).sum())


@dataclass(frozen=True)
class GeoReference:
    """Where a map frame lies on the Earth: ``projected = map (x, y) + origin_m`` in the CRS ``proj`` (a PROJ string).

    A SUMO/OSM import carries one (netconvert's ``projParameter``, ``origin_m = -netOffset``); a procedural
    city has none.
    """

    proj: str
    origin_m: tuple[float, float] = (0.0, 0.0)

    def to_lonlat(self, xy: np.ndarray) -> np.ndarray:
        """``(N, 2)`` map-frame metres → ``(N, 2)`` WGS84 longitude, latitude in degrees (needs ``pyproj``)."""
        from pyproj import CRS, Transformer  # only georeferenced exports need it (the client extra)

        t = Transformer.from_crs(CRS.from_user_input(self.proj), CRS.from_epsg(4326), always_xy=True)
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2) + np.asarray(self.origin_m)
        lon, lat = t.transform(pts[:, 0], pts[:, 1])
        return np.column_stack([lon, lat])

    def from_lonlat(self, lonlat: np.ndarray) -> np.ndarray:
        """``(N, 2)`` WGS84 longitude, latitude in degrees → ``(N, 2)`` map-frame metres (:meth:`to_lonlat` undone)."""
        from pyproj import CRS, Transformer

        t = Transformer.from_crs(CRS.from_epsg(4326), CRS.from_user_input(self.proj), always_xy=True)
        pts = np.asarray(lonlat, dtype=np.float64).reshape(-1, 2)
        x, y = t.transform(pts[:, 0], pts[:, 1])
        return np.column_stack([x, y]) - np.asarray(self.origin_m)


@dataclass
class World:
    """The vector map: lane dividers, crossings (polygons), boundaries (curbs), road surface, and the graph."""

    map_id: str
    dividers: list[Line] = field(default_factory=list)
    crossings: list[np.ndarray] = field(default_factory=list)  # polygons (N, 2)
    boundaries: list[Line] = field(default_factory=list)
    road_surface: list[np.ndarray] = field(default_factory=list)  # polygons (N, 2), exterior rings
    edges: list[RoadEdge] = field(default_factory=list)
    attribution: str = ""
    # Road works (sim.changes): lines of traffic cones.  GT boundaries (the road ends there for now); the
    # cameras see the cones, not paint or a curb.
    works: list[Line] = field(default_factory=list)
    georef: GeoReference | None = None  # None: the map frame is a local frame with no place on the Earth

    def bounds(self) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` of everything in the map."""
        pts = [ln.points for ln in self.dividers + self.boundaries] + self.crossings + self.road_surface
        allp = np.concatenate([p.reshape(-1, 2) for p in pts]) if pts else np.zeros((1, 2))
        return (*allp.min(axis=0), *allp.max(axis=0))

    def road_length_m(self) -> float:
        """Length of the road graph's edges (each direction counted once per edge)."""
        return sum(e.length_m for e in self.edges)

    def save(self, path: Path) -> None:
        def line(ln: Line) -> dict:
            return {"points": ln.points.round(3).tolist(), "dashed": ln.dashed}

        doc = {
            "map_id": self.map_id,
            "attribution": self.attribution,
            "dividers": [line(ln) for ln in self.dividers],
            "boundaries": [line(ln) for ln in self.boundaries],
            "crossings": [p.round(3).tolist() for p in self.crossings],
            "road_surface": [p.round(3).tolist() for p in self.road_surface],
            "works": [line(ln) for ln in self.works],
            "edges": [
                {
                    "start": e.start,
                    "end": e.end,
                    "centerline": e.centerline.round(3).tolist(),
                    "lanes": e.lanes,
                    "speed_mps": e.speed_mps,
                }
                for e in self.edges
            ],
        }
        if self.georef is not None:  # only then, so the files of worlds without one stay as they were
            doc["georef"] = {"proj": self.georef.proj, "origin_m": list(self.georef.origin_m)}
        Path(path).write_text(json.dumps(doc))

    @classmethod
    def load(cls, path: Path) -> World:
        doc = json.loads(Path(path).read_text())

        def line(d: dict) -> Line:
            return Line(np.asarray(d["points"], dtype=np.float64).reshape(-1, 2), bool(d["dashed"]))

        return cls(
            map_id=doc["map_id"],
            attribution=doc.get("attribution", ""),
            dividers=[line(d) for d in doc["dividers"]],
            boundaries=[line(d) for d in doc["boundaries"]],
            crossings=[np.asarray(p, dtype=np.float64) for p in doc["crossings"]],
            road_surface=[np.asarray(p, dtype=np.float64) for p in doc["road_surface"]],
            works=[line(d) for d in doc.get("works", [])],
            georef=GeoReference(doc["georef"]["proj"], tuple(doc["georef"]["origin_m"])) if "georef" in doc else None,
            edges=[
                RoadEdge(
                    e["start"], e["end"], np.asarray(e["centerline"], dtype=np.float64), e["lanes"], e["speed_mps"]
                )
                for e in doc["edges"]
            ],
        )
