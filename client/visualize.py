"""Per-frame pictures: camera mosaic on top; prediction | prior | GT below (ego x to the right, ego y up)."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from PIL import Image, ImageDraw

CLASS_COLOURS = np.array(
    [[255, 140, 0], [60, 140, 255], [40, 200, 80]], dtype=np.float32
)  # divider, crossing, boundary
CAMERA_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


def _bev_to_display(img: np.ndarray) -> np.ndarray:
    return img[::-1]  # BEV rows run along ego y ascending; show ego y (left) up


def colour_classes(masks: np.ndarray) -> np.ndarray:
    """``3 × H × W`` probabilities or booleans → ``H × W × 3`` uint8 picture (dark background)."""
    m = np.clip(masks.astype(np.float32), 0, 1)
    rgb = np.full((*m.shape[1:], 3), 25.0, dtype=np.float32)
    for c in range(m.shape[0]):
        a = m[c][..., None]
        rgb = rgb * (1 - a) + CLASS_COLOURS[c] * a
    return _bev_to_display(rgb.astype(np.uint8))


def prior_picture(prior: np.ndarray, scale: float = 0.5) -> np.ndarray:
    """``C × H × W`` features → RMS magnitude in a colour map: black where the prior is empty."""
    rms = np.sqrt((prior.astype(np.float32) ** 2).mean(axis=0))
    rgba = colormaps["magma"](np.clip(rms / scale, 0, 1))
    rgba[rms == 0] = (0, 0, 0, 1)
    return _bev_to_display((rgba[..., :3] * 255).astype(np.uint8))


def camera_mosaic(raw: dict[str, np.ndarray]) -> Image.Image:
    first = next(iter(raw.values()))
    h, w = first.shape[:2]
    canvas = Image.new("RGB", (3 * w, 2 * h))
    names = list(raw)
    layout = CAMERA_LAYOUT if all(n in raw for row in CAMERA_LAYOUT for n in row) else (names[:3], names[3:6])
    for r, row in enumerate(layout):
        for c, name in enumerate(row):
            canvas.paste(Image.fromarray(raw[name]).resize((w, h)), (c * w, r * h))
    return canvas


def frame_picture(
    raw: dict[str, np.ndarray],
    probabilities: np.ndarray,
    prior: np.ndarray,
    gt: np.ndarray | None,
    *,
    title: str,
) -> Image.Image:
    top = camera_mosaic(raw)
    panel_w = top.width // 3
    panels = [("prediction", colour_classes(probabilities)), ("prior p(t-1)", prior_picture(prior))]
    panels.append(("GT", colour_classes(gt)) if gt is not None else ("GT: none", np.zeros((10, 20, 3), np.uint8)))
    panel_h = panel_w // 2
    out = Image.new("RGB", (top.width, 18 + top.height + panel_h + 16), (12, 12, 12))
    draw = ImageDraw.Draw(out)
    draw.text((4, 3), title, fill=(255, 255, 255))
    out.paste(top, (0, 18))
    y = 18 + top.height
    for k, (label, img) in enumerate(panels):
        out.paste(Image.fromarray(img).resize((panel_w, panel_h), Image.NEAREST), (k * panel_w, y))
        draw.text((k * panel_w + 4, y + panel_h + 2), label, fill=(220, 220, 220))
    return out
