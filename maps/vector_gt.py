"""Vector ground truth: the world's map elements clipped to the BEV footprint, in the ego frame.

The instance counterpart of :mod:`sim.gt`'s raster: each divider and boundary ``Line`` and each
crossing polygon of a :class:`sim.world.World` is moved into the ego frame at a pose and cut to the
BEV rectangle.  A line that leaves and re-enters the rectangle gives one instance per piece, as a
detector sees it.  Dashed dividers are one line, as in the raster GT.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from nmp.contract.geometry import BevSpec, Pose
from nmp.maps.gt import GT_BEV
from nmp.maps.raster import SpatialIndex
from nmp.maps.vectors import MapElement
from nmp.maps.world import World

__all__ = ["VectorGt", "vector_gt"]


class VectorGt:
    """Clips one world's map at many poses; builds the spatial index once (like :class:`sim.gt.GtRasterizer`).

    Lines are cut to the footprint grown by half the raster GT's stroke (``line_px`` cells): a curb
    just outside the footprint shows in the raster the model is trained on as half a stroke, so it is
    an instance here too.  Crossings are filled in the raster, so they are cut to the footprint itself.
    Pieces shorter than ``min_length_m`` (lines) or smaller than ``min_area_m2`` (crossings) are left
    out: a line that clips a corner of the footprint for a few centimetres is not an instance anyone
    can detect.  The defaults match :func:`evaluation.vectors.vectorize`'s noise filter.
    """

    def __init__(self, world: World, *, line_px: int = 5, min_length_m: float = 1.0, min_area_m2: float = 1.0) -> None:
        self.line_px = line_px
        self.min_length_m = min_length_m
        self.min_area_m2 = min_area_m2
        self._index = {
            "divider": SpatialIndex([ln.points for ln in world.dividers]),
            "crossing": SpatialIndex(world.crossings),
            # Road-works cone lines are boundaries in the raster GT (sim.gt), so they are here too.
            "boundary": SpatialIndex([ln.points for ln in world.boundaries + world.works]),
        }

    def __call__(self, pose: Pose, bev: BevSpec = GT_BEV) -> list[MapElement]:
        """Map elements (ego frame, metres, score 1) inside ``bev`` seen from ``pose``."""
        corners = pose.ego_to_global(bev.corners())
        margin = self.line_px * bev.resolution_m
        (x0, y0), (x1, y1) = corners.min(axis=0) - margin, corners.max(axis=0) + margin
        window = box(bev.x_range[0], bev.y_range[0], bev.x_range[1], bev.y_range[1])
        stroke = window.buffer(self.line_px * bev.resolution_m / 2, join_style="mitre")
        out: list[MapElement] = []
        for name, index in self._index.items():
            for pts in index.query(x0, y0, x1, y1):
                ego = pose.global_to_ego(np.asarray(pts, dtype=np.float64))
                if name == "crossing":
                    if len(ego) < 3:
                        continue
                    clipped = shapely.make_valid(Polygon(ego)).intersection(window)
                    parts = [g for g in shapely.get_parts(clipped) if isinstance(g, Polygon)]
                    out += [MapElement(name, Polygon(g.exterior)) for g in parts if g.area >= self.min_area_m2]
                else:
                    if len(ego) < 2:
                        continue
                    out += [MapElement(name, g) for g in _clip_line(ego, stroke) if g.length >= self.min_length_m]
        return out


def _clip_line(pts: np.ndarray, window: Polygon) -> list[LineString]:
    """The pieces of polyline ``pts`` inside ``window``; GEOS may split a piece at a self-crossing, so merge them."""
    parts = [g for g in shapely.get_parts(LineString(pts).intersection(window)) if isinstance(g, LineString)]
    if len(parts) > 1:
        parts = list(shapely.get_parts(shapely.line_merge(shapely.MultiLineString(parts))))
    return parts


def vector_gt(world: World, pose: Pose, bev: BevSpec = GT_BEV, **options) -> list[MapElement]:
    """One-off :class:`VectorGt` call; prefer the class for many frames."""
    return VectorGt(world, **options)(pose, bev)
