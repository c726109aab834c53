"""Ground truth: the vector map rasterised in the ego frame (HDMapNet protocol).

Each class is drawn into its own mask on the contract's BEV grid (rows = ego y ascending, columns =
ego x ascending) at the GT resolution, 0.15 m by default:

* divider — lane dividers, drawn as continuous lines ``line_px`` (5) pixels thick; dashed paint is
  one continuous divider in the map, as in HDMapNet;
* crossing — pedestrian crossings as **filled polygons**.  HDMapNet strokes the crossing outline
  as 5 px lines; we fill instead, because the area is what a crossing is (a planner asks "am I on
  a crossing?") and the rendered zebra paint covers it, so a filled mask is what the cameras can
  actually supervise.  ``crossing_style="outline"`` gives the HDMapNet variant for comparisons;
* boundary — road boundaries (curbs, and the cone lines of road works: the road ends there for now),
  lines ``line_px`` thick.

PIL snaps coordinates to whole pixels, so each mask is drawn ``subpixel`` (4) times finer and a
cell is on when at least half of it is covered: strokes stay centred on the true line to a
quarter pixel, and a millimetre change of the map does not shift a whole line by one pixel.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from PIL import Image, ImageDraw

from nmp.contract.geometry import BevSpec, Pose
from nmp.maps.raster import Affine2, SpatialIndex, draw_polygons, draw_polylines
from nmp.maps.world import World

__all__ = ["GT_BEV", "GT_RANGES", "GtRasterizer", "rasterize_gt"]

#: The evaluation grid: 60 m × 30 m at 0.15 m (200 rows × 400 columns).
GT_BEV = BevSpec().scaled(2)

#: The HDMapNet ranges at the GT resolution: name → BEV spec.
GT_RANGES: dict[str, BevSpec] = {
    "60x30": GT_BEV,
    # Table 3's ranges: 100 × 50 and 160 × 100 m rounded up to whole 0.6 m prior cells (and 3 m C2P windows)
    "102x51": BevSpec((-51.0, 51.0), (-25.5, 25.5), 0.15),
    "162x102": BevSpec((-81.0, 81.0), (-51.0, 51.0), 0.15),
    "100x100": BevSpec((-50.0, 50.0), (-50.0, 50.0), 0.15),
    "160x100": BevSpec((-80.0, 80.0), (-50.0, 50.0), 0.15),
}


class GtRasterizer:
    """Rasterises one world at many poses; builds the spatial index once."""

    def __init__(
        self,
        world: World,
        *,
        line_px: int = 5,
        crossing_style: Literal["fill", "outline"] = "fill",
        subpixel: int = 4,
    ) -> None:
        if crossing_style not in ("fill", "outline"):
            raise ValueError(f"crossing_style must be 'fill' or 'outline', got {crossing_style!r}")
        self.line_px = line_px
        self.crossing_style = crossing_style
        self.subpixel = subpixel
        self._dividers = SpatialIndex([ln.points for ln in world.dividers])
        self._crossings = SpatialIndex(world.crossings)
        self._boundaries = SpatialIndex([ln.points for ln in world.boundaries + world.works])

    def __call__(self, pose: Pose, bev: BevSpec = GT_BEV) -> np.ndarray:
        """``3 × H × W`` bool masks (divider, crossing, boundary) of the world seen from ``pose``."""
        f = self.subpixel
        to_px = Affine2.for_bev(pose, bev).supersampled(f)
        corners = pose.ego_to_global(bev.corners())
        margin = self.line_px * bev.resolution_m
        (x0, y0), (x1, y1) = corners.min(axis=0) - margin, corners.max(axis=0) + margin
        size = (bev.width * f, bev.height * f)
        masks = []
        for index, kind in ((self._dividers, "line"), (self._crossings, "polygon"), (self._boundaries, "line")):
            im = Image.new("L", size, 0)
            draw = ImageDraw.Draw(im)
            shapes = index.query(x0, y0, x1, y1)
            if kind == "polygon" and self.crossing_style == "fill":
                draw_polygons(draw, shapes, to_px, fill=255)
            else:
                closed = [np.vstack([s, s[:1]]) for s in shapes] if kind == "polygon" else shapes
                draw_polylines(draw, closed, to_px, self.line_px * f, fill=255)
            masks.append(np.asarray(im.reduce(f) if f > 1 else im) >= 128)
        return np.stack(masks)


def rasterize_gt(world: World, pose: Pose, bev: BevSpec = GT_BEV, **options) -> np.ndarray:
    """One-off :class:`GtRasterizer` call; prefer the class when rasterising many frames."""
    return GtRasterizer(world, **options)(pose, bev)
