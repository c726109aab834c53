"""Polylines in the map frame: ``(N, 2)`` arrays of metres, walked by arc length.

One convention for every module that builds or drives roads (sim/procedural.py, sim/drive.py,
sim/changes.py): arc length from the first vertex; a positive sideways offset is to the **left**
of the direction of travel (the map frame is x east, y north, counter-clockwise angles).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["arc_lengths", "cut", "offset", "point_at", "points_at", "resample"]


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative length at each vertex, ``(N,)``, starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def point_at(points: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit tangent at arc length ``s`` (clamped to the polyline)."""
    arc = arc_lengths(points)
    s = min(max(s, 0.0), arc[-1])
    k = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(points) - 2))
    seg = points[k + 1] - points[k]
    t = seg / float(np.linalg.norm(seg))
    return points[k] + t * (s - arc[k]), t


def points_at(points: np.ndarray, s: np.ndarray, arc: np.ndarray | None = None) -> np.ndarray:
    """The points at arc lengths ``s`` ``(M,)`` (linear between vertices, clamped), ``(M, 2)``."""
    arc = arc_lengths(points) if arc is None else arc
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=-1)


def cut(points: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The piece between arc lengths ``s0 < s1``: its end points interpolated, the vertices between kept."""
    arc = arc_lengths(points)
    inner = (arc > s0) & (arc < s1)
    return points_at(points, np.concatenate([[s0], arc[inner], [s1]]), arc)


def offset(points: np.ndarray, d: float, *, mitre: bool = False) -> np.ndarray:
    """Shift a polyline sideways by ``d`` metres (positive = left of its direction), along per-vertex mean normals.

    ``mitre`` scales the shift at a bend by 1/cos of half the turn, so that the offset line stays ``d`` from
    both segments (painted lines parallel to a centreline); without it a vertex moves exactly ``d`` (a lane's
    centre as a car follows it).
    """
    if d == 0 or len(points) < 2:
        return points.copy()
    seg = np.diff(points, axis=0)
    seg /= np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
    tangents = np.vstack([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-9)
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    if not mitre:
        return points + normals * d
    cos_half = np.ones(len(points))
    cos_half[1:-1] = np.clip(np.einsum("ij,ij->i", tangents[1:-1], seg[1:]), 0.5, 1.0)
    return points + normals * (d / cos_half)[:, None]


def resample(points: np.ndarray, values: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices every ~``step_m`` of arc length (ends kept), with per-vertex ``values`` interpolated alike."""
    arc = arc_lengths(points)
    keep = np.concatenate([[True], np.diff(arc) > 1e-6])  # repeated vertices would stall the interpolation
    points, values, arc = points[keep], values[keep], arc[keep]
    s = np.linspace(0.0, arc[-1], max(2, int(math.ceil(arc[-1] / step_m)) + 1))
    return points_at(points, s, arc), np.interp(s, arc, values)
