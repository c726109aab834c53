"""The one colour scheme of the three map classes, and the legend every picture carries.

Every picture the project writes (replay frames, prediction rasters, ``nmp-sim draw-gt`` /
``draw-frame`` / ``draw``, the exported map tiles, the web viewer) colours divider, crossing and
boundary with :data:`CLASS_RGB` and says so in a legend: a person reads a picture without the source.

The colours are Okabe–Ito's (distinguishable with the common colour-vision deficiencies):
divider orange, crossing sky blue, boundary bluish green.  Where classes overlap a cell, the
one drawn last in :data:`DRAW_ORDER` shows: the crossing (an area) under the boundary and divider (lines).

For viewers outside Python the same scheme is :func:`palette_json` / :func:`palette_css`
(``python -m nmp.contract.palette DIR`` writes ``palette.json`` and ``palette.css``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from nmp.contract.scene import CLASSES

__all__ = [
    "BACKGROUND_RGB",
    "CLASS_HEX",
    "CLASS_RGB",
    "DRAW_ORDER",
    "LEGEND_HEIGHT_PX",
    "class_colours",
    "colour_masks",
    "draw_legend",
    "legend_strip",
    "mask_palette",
    "palette_css",
    "palette_json",
    "with_legend",
    "write_palette",
]

CLASS_HEX: Mapping[str, str] = {"divider": "#E69F00", "crossing": "#56B4E9", "boundary": "#009E73"}
CLASS_RGB: Mapping[str, tuple[int, int, int]] = {
    name: (int(h[1:3], 16), int(h[3:5], 16), int(h[5:7], 16)) for name, h in CLASS_HEX.items()
}
#: The background of a BEV raster picture (no class): near-black, so the class colours stand out.
BACKGROUND_RGB = (25, 25, 25)
#: Paint order where classes overlap: later wins.
DRAW_ORDER = ("crossing", "boundary", "divider")
LEGEND_HEIGHT_PX = 16

assert tuple(CLASS_HEX) == CLASSES, "the palette follows contract.scene.CLASSES"


def class_colours() -> np.ndarray:
    """``3 × 3`` uint8 RGB, one row per class in :data:`contract.scene.CLASSES` order."""
    return np.array([CLASS_RGB[c] for c in CLASSES], dtype=np.uint8)


def colour_masks(masks: np.ndarray, background: tuple[int, int, int] = BACKGROUND_RGB) -> np.ndarray:
    """``3 × H × W`` probabilities in [0, 1] or booleans (CLASSES order) → ``H × W × 3`` uint8.

    Probabilities blend each class colour over what is below it by its probability, in :data:`DRAW_ORDER`.
    """
    m = np.clip(np.nan_to_num(np.asarray(masks, dtype=np.float32)), 0.0, 1.0)
    rgb = np.empty((*m.shape[1:], 3), dtype=np.float32)
    rgb[...] = background
    for name in DRAW_ORDER:
        a = m[CLASSES.index(name)][..., None]
        rgb = rgb * (1.0 - a) + np.asarray(CLASS_RGB[name], dtype=np.float32) * a
    return np.rint(rgb).astype(np.uint8)


def mask_palette() -> list[int]:
    """A PNG palette (768 ints) for rasters whose pixel index is a class bit mask (bit k = CLASSES[k] on).

    Index 0 is the background; an index with several bits shows the class drawn last in :data:`DRAW_ORDER`.
    """
    flat: list[int] = []
    for index in range(256):
        on = [name for name in DRAW_ORDER if index < 8 and index >> CLASSES.index(name) & 1]
        flat += CLASS_RGB[on[-1]] if on else BACKGROUND_RGB
    return flat


def draw_legend(
    draw: ImageDraw.ImageDraw,
    xy: tuple[int, int],
    *,
    extra: Mapping[str, tuple[int, int, int]] | None = None,
    text: tuple[int, int, int] = (230, 230, 230),
) -> int:
    """Swatches and names of the three classes (and ``extra`` entries) from ``xy`` to the right; returns the end x."""
    x, y = xy
    for name, colour in {**CLASS_RGB, **(extra or {})}.items():
        draw.rectangle((x, y + 3, x + 18, y + LEGEND_HEIGHT_PX - 4), fill=colour)
        draw.text((x + 22, y + 2), name, fill=text)
        x += 30 + int(draw.textlength(name))
    return x


def legend_strip(
    width: int, *, background: tuple[int, int, int] = (12, 12, 12), extra: Mapping | None = None
) -> Image.Image:
    """A ``width × 16`` px strip with the class legend, to paste under a picture."""
    strip = Image.new("RGB", (width, LEGEND_HEIGHT_PX), background)
    draw_legend(ImageDraw.Draw(strip), (4, 0), extra=extra)
    return strip


def with_legend(picture: np.ndarray | Image.Image, *, extra: Mapping | None = None) -> Image.Image:
    """``picture`` with the legend strip below it (wide enough for the legend even when the picture is narrow)."""
    im = picture if isinstance(picture, Image.Image) else Image.fromarray(np.ascontiguousarray(picture))
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    need = draw_legend(probe, (4, 0), extra=extra) + 4
    out = Image.new("RGB", (max(im.width, need), im.height + LEGEND_HEIGHT_PX), (12, 12, 12))
    out.paste(im.convert("RGB"), (0, 0))
    out.paste(legend_strip(out.width, extra=extra), (0, im.height))
    return out


def palette_json() -> dict:
    """The scheme for a viewer: class → hex colour, the draw order and the background."""
    return {
        "classes": list(CLASSES),
        "colours": dict(CLASS_HEX),
        "draw_order": list(DRAW_ORDER),
        "background": "#{:02X}{:02X}{:02X}".format(*BACKGROUND_RGB),
    }


def palette_css() -> str:
    """CSS custom properties ``--nmp-<class>`` and a ``.nmp-<class>`` swatch class per class."""
    lines = [":root {"]
    lines += [f"  --nmp-{name}: {hex_};" for name, hex_ in CLASS_HEX.items()]
    lines += ["  --nmp-background: {};".format(palette_json()["background"]), "}"]
    lines += [f".nmp-{name} {{ background-color: var(--nmp-{name}); }}" for name in CLASS_HEX]
    return "\n".join(lines) + "\n"


def write_palette(folder: Path) -> list[Path]:
    """``palette.json`` and ``palette.css`` into ``folder`` (created)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    js, css = folder / "palette.json", folder / "palette.css"
    js.write_text(json.dumps(palette_json(), indent=2) + "\n")
    css.write_text(palette_css())
    return [js, css]


if __name__ == "__main__":
    import sys

    print(*write_palette(Path(sys.argv[1] if len(sys.argv) > 1 else ".")), sep="\n")
