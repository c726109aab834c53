"""Per-frame pictures: the camera mosaic (named) on top; prediction | prior | GT below, captioned, with the legend.

BEV panels show ego x to the right and ego y up.  Class colours are the project's one scheme
(:mod:`contract.palette`).  The prior panel shows the first three principal components of the
prior's features as RGB; the basis (:class:`PriorBasis`) is fitted once per map and reused, so a
colour means the same features in every frame (and, kept in the cache folder, in every drive).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from nmp.contract.palette import LEGEND_HEIGHT_PX, colour_masks, draw_legend

CAMERA_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
#: The fewest non-empty prior cells a basis is fitted on (fewer: the panel waits for a later frame).
MIN_FIT_CELLS = 64
PANEL_BACKGROUND = (12, 12, 12)


def _bev_to_display(img: np.ndarray) -> np.ndarray:
    return img[::-1]  # BEV rows run along ego y ascending; show ego y (left) up


def colour_classes(masks: np.ndarray) -> np.ndarray:
    """``3 × H × W`` probabilities or booleans → ``H × W × 3`` uint8 picture (dark background), ego y up."""
    return _bev_to_display(colour_masks(masks))


@dataclass(frozen=True)
class PriorBasis:
    """A fixed projection of ``C``-channel prior features onto three principal components, scaled to RGB.

    ``mean`` (C,), ``components`` (3 × C), and ``lo``/``hi`` (3,): the 2nd and 98th percentiles of each
    component over the cells it was fitted on, which map to 0 and 255.
    """

    mean: np.ndarray
    components: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, prior: np.ndarray) -> PriorBasis | None:
        """Fit on the non-empty cells of ``C × H × W`` ``prior``; None when there are too few of them."""
        x = prior.reshape(prior.shape[0], -1).astype(np.float64).T
        x = x[np.any(x != 0, axis=1)]
        if len(x) < MIN_FIT_CELLS:
            return None
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        comps = np.zeros((3, x.shape[1]))
        comps[: min(3, len(vt))] = vt[:3]
        # An eigenvector's sign is arbitrary: fix it so the largest loading is positive (a stable colour).
        signs = np.sign(comps[np.arange(3), np.abs(comps).argmax(axis=1)])
        comps *= np.where(signs == 0, 1.0, signs)[:, None]
        proj = (x - mean) @ comps.T
        lo, hi = np.percentile(proj, 2, axis=0), np.percentile(proj, 98, axis=0)
        return cls(mean, comps, lo, np.maximum(hi, lo + 1e-6))

    def rgb(self, prior: np.ndarray) -> np.ndarray:
        """``C × H × W`` → ``H × W × 3`` uint8 (BEV orientation); empty cells black."""
        c, h, w = prior.shape
        x = prior.reshape(c, -1).astype(np.float64).T
        proj = (x - self.mean) @ self.components.T
        rgb = np.clip((proj - self.lo) / (self.hi - self.lo), 0.0, 1.0) * 255.0
        rgb[~np.any(x != 0, axis=1)] = 0.0
        return np.rint(rgb).astype(np.uint8).reshape(h, w, 3)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, mean=self.mean, components=self.components, lo=self.lo, hi=self.hi)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, channels: int) -> PriorBasis | None:
        """The basis saved at ``path`` if it is one for ``channels`` features; else None."""
        try:
            with np.load(path) as z:
                basis = cls(z["mean"], z["components"], z["lo"], z["hi"])
        except (OSError, KeyError, ValueError):
            return None
        return basis if basis.mean.shape == (channels,) else None


class PriorPainter:
    """The prior panel of one map: fits its :class:`PriorBasis` on the first prior that has enough cells.

    With ``path`` the basis is kept there, so later drives of the same map and model reuse it.
    """

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self.basis: PriorBasis | None = None

    def picture(self, prior: np.ndarray) -> np.ndarray:
        """``C × H × W`` → ``H × W × 3`` uint8, ego y up (black until a basis exists, and where empty)."""
        if self.basis is None and self.path is not None and self.path.is_file():
            self.basis = PriorBasis.load(self.path, prior.shape[0])
        if self.basis is None:
            self.basis = PriorBasis.fit(prior)
            if self.basis is not None and self.path is not None:
                self.basis.save(self.path)
        if self.basis is None:
            return np.zeros((*prior.shape[1:], 3), dtype=np.uint8)
        return _bev_to_display(self.basis.rgb(prior))


def camera_mosaic(raw: dict[str, np.ndarray]) -> Image.Image:
    """Six cameras in two rows (front, back), each named in its top-left corner."""
    first = next(iter(raw.values()))
    h, w = first.shape[:2]
    names = list(raw)
    layout = CAMERA_LAYOUT if all(n in raw for row in CAMERA_LAYOUT for n in row) else (names[:3], names[3:6])
    canvas = Image.new("RGB", (3 * w, len(layout) * h))
    draw = ImageDraw.Draw(canvas)
    for r, row in enumerate(layout):
        for c, name in enumerate(row):
            canvas.paste(Image.fromarray(raw[name]).resize((w, h)), (c * w, r * h))
            label = name.removeprefix("CAM_")
            x, y = c * w + 3, r * h + 2
            draw.rectangle((x - 2, y - 1, x + draw.textlength(label) + 2, y + 11), fill=(0, 0, 0))
            draw.text((x, y), label, fill=(255, 255, 255))
    return canvas


def frame_picture(
    raw: dict[str, np.ndarray],
    probabilities: np.ndarray,
    prior: np.ndarray,
    gt: np.ndarray | None,
    *,
    title: str,
    prior_painter: PriorPainter | None = None,
) -> Image.Image:
    """Title, camera mosaic, the three BEV panels with captions, and the class legend at the bottom."""
    painter = prior_painter or PriorPainter()
    top = camera_mosaic(raw)
    panel_w = top.width // 3
    panels = [
        ("prediction: class probability as opacity", colour_classes(probabilities)),
        ("prior p(t-1): features, 3 principal comps as RGB", painter.picture(prior)),
        ("GT" if gt is not None else "GT: none", colour_classes(gt) if gt is not None else np.zeros((10, 20, 3))),
    ]
    panel_h = panel_w // 2
    out = Image.new("RGB", (top.width, 18 + top.height + panel_h + 16 + LEGEND_HEIGHT_PX), PANEL_BACKGROUND)
    draw = ImageDraw.Draw(out)
    draw.text((4, 3), title, fill=(255, 255, 255))
    out.paste(top, (0, 18))
    y = 18 + top.height
    for k, (label, img) in enumerate(panels):
        out.paste(Image.fromarray(img.astype(np.uint8)).resize((panel_w, panel_h), Image.NEAREST), (k * panel_w, y))
        draw.text((k * panel_w + 4, y + panel_h + 2), label, fill=(220, 220, 220))
    draw_legend(draw, (4, y + panel_h + 16))
    return out
