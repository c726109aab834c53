"""Pictures for people: a frame's six cameras as one grid, a GT raster in colour, a world map."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw

from sim.cameras import CAMERA_NAMES

__all__ = ["GRID_LAYOUT", "camera_grid", "gt_image"]

#: nuScenes-style layout: front row left-to-right, back row as seen from behind (mirrored).
GRID_LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT"))
_CLASS_COLOURS = np.array([[255, 90, 60], [60, 200, 255], [255, 230, 80]], dtype=np.uint8)


def camera_grid(
    images: Mapping[str, np.ndarray], layout: Sequence[Sequence[str]] = GRID_LAYOUT, label: bool = True
) -> np.ndarray:
    """Tile camera images ``H × W × 3`` into a grid (names not in ``images`` are left black)."""
    h, w = next(iter(images.values())).shape[:2]
    grid = np.zeros((h * len(layout), w * max(len(r) for r in layout), 3), dtype=np.uint8)
    for i, row in enumerate(layout):
        for j, name in enumerate(row):
            if name in images:
                grid[i * h : (i + 1) * h, j * w : (j + 1) * w] = images[name]
    if label:
        im = Image.fromarray(grid)
        draw = ImageDraw.Draw(im)
        for i, row in enumerate(layout):
            for j, name in enumerate(row):
                draw.text((j * w + 3, i * h + 2), name.removeprefix("CAM_"), fill=(255, 255, 0))
        grid = np.asarray(im)
    return grid


def gt_image(gt: np.ndarray, *, ego_up: bool = True) -> np.ndarray:
    """``3 × H × W`` masks → an RGB picture; with ``ego_up`` the car drives up the page (x up, y left)."""
    h, w = gt.shape[1:]
    img = np.full((h, w, 3), 24, dtype=np.uint8)
    for c in range(3):
        img[gt[c]] = _CLASS_COLOURS[c]
    if ego_up:
        # rows are ego y ascending, columns ego x ascending: rotate so +x points up and +y left.
        img = img.transpose(1, 0, 2)[::-1, ::-1]
    return np.ascontiguousarray(img)


assert {n for row in GRID_LAYOUT for n in row} == set(CAMERA_NAMES)
