"""A world that changes between traversals: crossings painted or removed, lanes re-painted, road works.

A map prior is only worth having if it never makes the car see the old road.  These changes let the
datasets measure that (docs/changing-world.md): :func:`place_changes` puts one change on the stretch of road an area
drives, a short way ahead of where its drives start, and the area's traversals from ``traversal`` on
are rendered — cameras and GT — from the changed world (:meth:`WorldChange.apply`).  The dataset writes,
for every frame of a changed area, which GT cells differ between the two worlds (``changed/*.png``).

A change is placed only where no other area drives within :data:`CLEAR_M`, so the world an area sees
depends on its own traversals alone and every drive stays consistent in time.

=====================  ========================================================================
``crossing-added``     a zebra crossing painted across the road, curb to curb
``crossing-removed``   the crossing nearest the drive taken away (paint and GT)
``relane``             the dividers over 60 m re-painted into a layout with one more lane
``road-works``         the curb-side lane closed over 40 m by a line of cones with tapers; the cone
                       line is a GT boundary (the road's edge for now), and the area's drives after
                       the change keep to the other lanes (other traffic does not: it may drive
                       through the cones)
=====================  ========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from nmp.maps.polyline import cut, offset, point_at
from nmp.maps.world import Line, World
from nmp.sim.drive import LANE_WIDTH_M, RoutePath

__all__ = ["CHANGE_KINDS", "CLEAR_M", "ChangeSpec", "WorldChange", "place_change"]

ChangeKind = Literal["crossing-added", "crossing-removed", "relane", "road-works"]
CHANGE_KINDS: tuple[str, ...] = ("crossing-added", "crossing-removed", "relane", "road-works")

#: No other area's drive within this of a change: the 60 × 30 m BEV's half-diagonal (34 m) and the change's own reach.
CLEAR_M = 60.0
_AHEAD_M = (20.0, 80.0)  # where on the drive a change may go: metres ahead of the drive's start
_STRETCH_M = 20.0  # half the length of re-painted dividers / of the closed lane
_CROSSING_DEPTH_M = 3.5
_TAPER_M = 6.0
_REACH_M = 25.0  # how far across the road to look for its curbs


class ChangeSpec(BaseModel):
    """What to change in a dataset (``DatasetConfig.changes``): one change of ``kind`` per chosen area."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: ChangeKind
    traversal: int = Field(2, ge=1, description="the area's traversals from this index on see the changed world")
    areas: Literal["test", "all"] = Field("test", description="which areas get one")


@dataclass(frozen=True)
class WorldChange:
    """One change on one area's road: what, from which traversal on, and where (map frame, metres)."""

    kind: str
    area: str
    traversal: int
    at: tuple[float, float]
    removed_crossing: int | None = None  # crossing-removed: the index in world.crossings
    dividers: tuple[np.ndarray, ...] = ()  # relane: the new paint
    corridor: np.ndarray | None = None  # relane: the polygon whose old dividers go
    crossing: np.ndarray | None = None  # crossing-added
    works: np.ndarray | None = None  # road-works: the cone line
    max_lane: int | None = None  # road-works: the drives after the change keep out of the closed lane

    def apply(self, world: World) -> World:
        """The world after the change (a new World; ``world`` is unchanged)."""
        if self.kind == "crossing-added":
            return replace(world, crossings=[*world.crossings, self.crossing])
        if self.kind == "crossing-removed":
            return replace(world, crossings=[c for i, c in enumerate(world.crossings) if i != self.removed_crossing])
        if self.kind == "relane":
            keep = _outside(world.dividers, Polygon(self.corridor))
            return replace(world, dividers=keep + [Line(p, dashed=True) for p in self.dividers])
        if self.kind == "road-works":
            return replace(world, works=[*world.works, Line(self.works)])
        raise ValueError(f"unknown change kind {self.kind!r}")

    def describe(self) -> dict:
        return {"kind": self.kind, "area": self.area, "traversal": self.traversal, "at": [round(v, 2) for v in self.at]}


def place_change(
    world: World,
    spec: ChangeSpec,
    area: str,
    path: RoutePath,
    start_s: float,
    others: list[np.ndarray],
) -> WorldChange | None:
    """A change of ``spec.kind`` on ``path`` (lane 0 of the area) a little ahead of ``start_s``; None if none fits.

    ``others``: the paths other areas drive; a change within :data:`CLEAR_M` of them is not placed.
    """
    avoid = unary_union([LineString(p) for p in others]) if others else None
    for ahead in np.arange(*_AHEAD_M, 2.5):
        s = start_s + float(ahead)
        if s + _STRETCH_M + _TAPER_M > path.length_m or s - _STRETCH_M - _TAPER_M < 0:
            continue
        p, _ = point_at(path.points, s)
        if avoid is not None and avoid.distance(Point(p)) < CLEAR_M:
            continue
        change = _PLACERS[spec.kind](world, path, s)
        if change is not None:
            return WorldChange(spec.kind, area, spec.traversal, (float(p[0]), float(p[1])), **change)
    return None


# ----------------------------------------------------------------------------- placing each kind


def _curbs(world: World, path: RoutePath, s: float) -> tuple[float, float] | None:
    """Distances from the path at ``s`` to the nearest curb on its left and on its right (None: not both found)."""
    p, t = point_at(path.points, s)
    n = np.array([-t[1], t[0]])
    across = LineString([p - n * _REACH_M, p + n * _REACH_M])
    sides: dict[int, float] = {}
    for ln in world.boundaries:
        hit = across.intersection(LineString(ln.points))
        for q in getattr(hit, "geoms", [hit]):
            if q.is_empty or q.geom_type != "Point":
                continue
            d = float(np.dot(np.array(q.coords[0]) - p, n))
            side = 1 if d > 0 else -1
            sides[side] = min(sides.get(side, np.inf), abs(d))
    return (sides[1], sides[-1]) if len(sides) == 2 else None


def _uniform_road(world: World, path: RoutePath, s: float) -> tuple[float, float] | None:
    """Curb distances at ``s`` if the road keeps its width (within 0.3 m) over the whole stretch: no junction."""
    widths = [_curbs(world, path, s + d) for d in np.linspace(-_STRETCH_M - _TAPER_M, _STRETCH_M + _TAPER_M, 9)]
    if any(w is None for w in widths):
        return None
    left, right = np.array(widths).T
    if np.ptp(left) > 0.3 or np.ptp(right) > 0.3:
        return None
    return float(np.median(left)), float(np.median(right))


def _near_crossing(world: World, p: np.ndarray, radius_m: float) -> list[int]:
    return [i for i, c in enumerate(world.crossings) if np.linalg.norm(c.mean(axis=0) - p) < radius_m]


def _crossing_added(world: World, path: RoutePath, s: float) -> dict | None:
    curbs = _uniform_road(world, path, s)
    p, t = point_at(path.points, s)
    if curbs is None or _near_crossing(world, p, _STRETCH_M):  # mid-block, clear of the junction's crossings
        return None
    left, right = curbs
    n = np.array([-t[1], t[0]])
    half = t * _CROSSING_DEPTH_M / 2
    a, b = p + n * left, p - n * right
    return {"crossing": np.array([a - half, a + half, b + half, b - half])}


def _crossing_removed(world: World, path: RoutePath, s: float) -> dict | None:
    stretch = LineString(cut(path.points, max(s - _STRETCH_M, 0.0), min(s + _STRETCH_M, path.length_m)))
    near = [(stretch.distance(Point(c.mean(axis=0))), i) for i, c in enumerate(world.crossings)]
    near = [(d, i) for d, i in near if d < 8.0]
    return {"removed_crossing": min(near)[1]} if near else None


def _band(path: RoutePath, s0: float, s1: float, left: float, right: float) -> np.ndarray:
    """The polygon between ``left`` of and ``right`` of the path from ``s0`` to ``s1``."""
    piece = cut(path.points, s0, s1)
    return np.vstack([offset(piece, left), offset(piece, -right)[::-1]])


def _relane(world: World, path: RoutePath, s: float) -> dict | None:
    curbs = _uniform_road(world, path, s)
    p, _ = point_at(path.points, s)
    if curbs is None or _near_crossing(world, p, 2 * _STRETCH_M):
        return None
    left, right = curbs
    corridor = _band(path, s - _STRETCH_M, s + _STRETCH_M, left - 0.3, right - 0.3)  # the curbs stay
    old = sum(1 for ln in world.dividers if LineString(ln.points).intersects(Polygon(corridor)))
    if old == 0:
        return None
    lanes = round((left + right) / LANE_WIDTH_M) + 1  # one more lane, each narrower
    width = left + right
    piece = cut(path.points, s - _STRETCH_M, s + _STRETCH_M)
    dividers = tuple(offset(piece, -right + width * j / lanes) for j in range(1, lanes))
    return {"corridor": corridor, "dividers": dividers}


def _road_works(world: World, path: RoutePath, s: float) -> dict | None:
    curbs = _uniform_road(world, path, s)
    if curbs is None:
        return None
    _, right = curbs
    lanes = round((right + LANE_WIDTH_M / 2) / LANE_WIDTH_M)  # of this carriageway; lane 0's centre is the path
    if lanes < 2:
        return None  # closing the only lane would close the road
    line = -(right - LANE_WIDTH_M)  # the inner edge of the curb-side lane
    s0, s1 = s - _STRETCH_M - _TAPER_M, s + _STRETCH_M + _TAPER_M
    along = np.linspace(s0, s1, int((s1 - s0) / 1.0) + 1)
    # Cones from the curb, out over the taper, along the lane, and back in.
    lateral = np.interp(along, [s0, s0 + _TAPER_M, s1 - _TAPER_M, s1], [-right + 0.3, line, line, -right + 0.3])
    pts = []
    for a, d in zip(along, lateral, strict=True):
        q, t = point_at(path.points, float(a))
        pts.append(q + np.array([-t[1], t[0]]) * d)
    return {"works": np.array(pts), "max_lane": lanes - 2}


_PLACERS = {
    "crossing-added": _crossing_added,
    "crossing-removed": _crossing_removed,
    "relane": _relane,
    "road-works": _road_works,
}


def _outside(lines: list[Line], region: Polygon) -> list[Line]:
    """The parts of ``lines`` outside ``region`` (pieces shorter than 0.5 m dropped)."""
    out = []
    for ln in lines:
        geom = LineString(ln.points)
        if not geom.intersects(region):
            out.append(ln)
            continue
        rest = geom.difference(region)
        for part in getattr(rest, "geoms", [rest]):
            if part.geom_type == "LineString" and part.length >= 0.5:
                out.append(Line(np.asarray(part.coords, dtype=np.float64), ln.dashed))
    return out
