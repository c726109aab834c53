"""Pictures for people: a frame's six cameras as one grid, map elements drawn into them, a GT raster in colour."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw

from nmp.contract.geometry import Pose
from nmp.contract.palette import BACKGROUND_RGB, CLASS_RGB, DRAW_ORDER
from nmp.contract.scene import CLASSES, Camera
from nmp.maps.polyline import arc_lengths, points_at
from nmp.sim.cameras import CAMERA_NAMES, project

__all__ = ["GRID_LAYOUT", "camera_grid", "draw_on_cameras", "gt_image"]

#: nuScenes-style layout: front row left-to-right, back row as seen from behind (mirrored).
GRID_LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT"))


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


def draw_on_cameras(
    images: Mapping[str, np.ndarray],
    cameras: Sequence[Camera],
    pose: Pose,
    polylines: Sequence[tuple[str, np.ndarray]],
    *,
    step_m: float = 0.25,
    near_m: float = 0.5,
    width_px: int = 2,
) -> dict[str, np.ndarray]:
    """Draw map-frame polylines on the ground (z = 0) into each camera image seen from ``pose``.

    Args:
        images: camera name → ``H × W × 3`` uint8 (any size; pixels scale from the calibration's).
        polylines: ``(class, (N, 2) map-frame points)``; close a crossing's ring by repeating its first point.
        step_m: the lines are sampled this finely before projection, so they bend with the lens'
            perspective and are cut where they pass behind the camera.
        near_m: points closer than this in front of a camera are not drawn (their projection explodes).
    Returns:
        camera name → a new image with the lines drawn in the class colours of :mod:`contract.palette`.
    """
    ego = []
    for name, pts in polylines:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if name not in CLASSES or len(pts) < 2:
            continue
        arc = arc_lengths(pts)
        dense = points_at(pts, np.append(np.arange(0.0, arc[-1], step_m), arc[-1]), arc)
        xy = pose.global_to_ego(dense)
        ego.append((CLASSES.index(name), np.column_stack([xy, np.zeros(len(xy))])))
    out = {}
    for cam in cameras:
        if cam.name not in images:
            continue
        im = Image.fromarray(np.ascontiguousarray(images[cam.name]))
        sx, sy = im.width / cam.width, im.height / cam.height
        draw = ImageDraw.Draw(im)
        for c, pts in ego:
            uv, depth = project(cam, pts)
            # Far off-image points are dropped too: PIL draws them, slowly, and nothing of them shows.
            seen = (depth > near_m) & (np.abs(uv[:, 0]) < 50 * cam.width) & (np.abs(uv[:, 1]) < 50 * cam.height)
            colour = CLASS_RGB[CLASSES[c]]
            for run in np.split(np.arange(len(pts)), np.flatnonzero(np.diff(seen.astype(np.int8)) != 0) + 1):
                if seen[run[0]] and len(run) > 1:
                    draw.line([(float(u * sx), float(v * sy)) for u, v in uv[run]], fill=colour, width=width_px)
        out[cam.name] = np.asarray(im)
    return out


def gt_image(gt: np.ndarray, *, ego_up: bool = True) -> np.ndarray:
    """``3 × H × W`` masks → an RGB picture in the class colours of :mod:`contract.palette`.

    With ``ego_up`` the car drives up the page (x up, y left).  Add the legend with ``contract.palette.with_legend``.
    """
    h, w = gt.shape[1:]
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[...] = BACKGROUND_RGB
    for name in DRAW_ORDER:
        img[np.asarray(gt[CLASSES.index(name)], dtype=bool)] = CLASS_RGB[name]
    if ego_up:
        # rows are ego y ascending, columns ego x ascending: rotate so +x points up and +y left.
        img = img.transpose(1, 0, 2)[::-1, ::-1]
    return np.ascontiguousarray(img)


assert {n for row in GRID_LAYOUT for n in row} == set(CAMERA_NAMES)
