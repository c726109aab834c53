"""Rasterising map-frame vector geometry into pixel grids (PIL draws; we only place the coordinates).

Both the BEV ground truth (:mod:`sim.gt`) and the camera textures (:mod:`sim.texture`) are a raster
whose pixel centres are an affine image of the map frame.  Pixel ``(col, row)`` follows PIL's
convention: integer coordinates are pixel centres, so array element ``[row, col]`` is what PIL
drew at ``(col, row)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from PIL import ImageDraw

from nmp.contract.geometry import BevSpec, Pose
from nmp.maps.polyline import arc_lengths, cut

__all__ = ["Affine2", "SpatialIndex", "dash_segments", "draw_polygons", "draw_polylines"]


@dataclass(frozen=True, eq=False)
class Affine2:
    """``q = m @ p + b``: map-frame metres ``p`` → pixel coordinates ``q = (col, row)``."""

    m: np.ndarray  # (2, 2)
    b: np.ndarray  # (2,)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        return np.asarray(pts, dtype=np.float64) @ self.m.T + self.b

    def inverse(self, q: np.ndarray) -> np.ndarray:
        return (np.asarray(q, dtype=np.float64) - self.b) @ np.linalg.inv(self.m).T

    def supersampled(self, factor: int) -> Affine2:
        """The same placement on a raster ``factor`` times finer (pixel edges, not centres, line up)."""
        return Affine2(self.m * factor, (self.b + 0.5) * factor - 0.5)

    @classmethod
    def for_bev(cls, pose: Pose, bev: BevSpec) -> Affine2:
        """Map frame → BEV raster at ``pose``: column along ego x, row along ego y (contract convention)."""
        c, s = np.cos(pose.yaw), np.sin(pose.yaw)
        rot = np.array([[c, s], [-s, c]])  # global → ego rotation
        r = bev.resolution_m
        m = rot / r
        b = -(rot @ np.array([pose.x, pose.y])) / r - np.array([bev.x_range[0], bev.y_range[0]]) / r - 0.5
        return cls(m, b)

    @classmethod
    def for_axis_aligned(cls, x0: float, y0: float, texel_m: float) -> Affine2:
        """Map frame → a raster whose cell ``[row, col]`` covers ``x0 + col·texel``, ``y0 + row·texel``."""
        return cls(np.eye(2) / texel_m, -np.array([x0, y0]) / texel_m - 0.5)


class SpatialIndex:
    """Bounding boxes of a list of shapes, for picking the ones that touch a window (linear scan, vectorised)."""

    def __init__(self, shapes: Sequence[np.ndarray], pad_m: float = 0.0) -> None:
        self.shapes = list(shapes)
        if self.shapes:
            lo = np.array([s.reshape(-1, 2).min(axis=0) for s in self.shapes]) - pad_m
            hi = np.array([s.reshape(-1, 2).max(axis=0) for s in self.shapes]) + pad_m
            self._boxes = np.concatenate([lo, hi], axis=1)
        else:
            self._boxes = np.zeros((0, 4))

    def query(self, x0: float, y0: float, x1: float, y1: float) -> list[np.ndarray]:
        b = self._boxes
        hit = (b[:, 0] <= x1) & (b[:, 2] >= x0) & (b[:, 1] <= y1) & (b[:, 3] >= y0)
        return [self.shapes[k] for k in np.flatnonzero(hit)]


def _xy(q: np.ndarray) -> list[tuple[float, float]]:
    # PIL truncates wide-line coordinates; rounding first keeps strokes centred on the true line (±½ px).
    return [(float(c), float(r)) for c, r in np.round(q)]


def draw_polylines(
    draw: ImageDraw.ImageDraw, lines: Iterable[np.ndarray], to_px: Affine2, width_px: int, fill: int
) -> None:
    """Stroke polylines ``(N, 2)`` (map frame) ``width_px`` pixels wide, with round joints where they bend.

    PIL's own ``joint="curve"`` draws a pie slice in Python at every vertex, which is slow for the
    dense polylines of imported maps; a disc at the vertices that turn by more than 10° fills the
    same notches.
    """
    width = max(1, int(width_px))
    for pts in lines:
        if len(pts) < 2:
            continue
        q = np.round(to_px(pts))
        draw.line([(float(c), float(r)) for c, r in q], fill=fill, width=width)
        if width >= 3 and len(q) > 2:
            d = np.diff(q, axis=0)
            d1, d2 = d[:-1], d[1:]
            cross = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
            dot = (d1 * d2).sum(axis=1)
            turn = np.arctan2(cross, dot) > np.radians(10)
            half = width / 2
            for c, r in q[1:-1][turn]:
                draw.ellipse((c - half, r - half, c + half, r + half), fill=fill)


def draw_polygons(draw: ImageDraw.ImageDraw, polygons: Iterable[np.ndarray], to_px: Affine2, fill: int) -> None:
    """Fill polygons ``(N, 2)`` (map frame)."""
    for poly in polygons:
        if len(poly) >= 3:
            draw.polygon(_xy(to_px(poly)), fill=fill)


def dash_segments(points: np.ndarray, dash_m: float, gap_m: float, phase_m: float = 0.0) -> list[np.ndarray]:
    """Cut a polyline into its painted dashes: pieces ``dash_m`` long every ``dash_m + gap_m`` of arc length."""
    length = float(arc_lengths(points)[-1])
    out = []
    start = -phase_m
    while start < length:
        a, b = max(start, 0.0), min(start + dash_m, length)
        if b > a:
            out.append(cut(points, a, b))
        start += dash_m + gap_m
    return out
