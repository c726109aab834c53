"""A picture of a whole world, one colour per map class, for docs and for eyeballing an import."""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never a display

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from PIL import Image  # noqa: E402

from sim.world import World  # noqa: E402

__all__ = ["draw_world"]

BACKGROUND = "#eef0e8"
SURFACE = "#9a9a9a"
BOUNDARY = "#1e1e1e"
SOLID_DIVIDER = "#f2c200"  # yellow: solid lines between directions
DASHED_DIVIDER = "#ffffff"  # white: broken lines between lanes of one direction
CROSSING = "#e8511e"


def _nice_length(target_m: float) -> float:
    """The largest 1/2/5 × 10^k metres not above ``target_m``."""
    exp = 10 ** math.floor(math.log10(target_m))
    return max(m * exp for m in (1, 2, 5) if m * exp <= target_m)


def draw_world(
    world: World,
    path: str | Path,
    *,
    size_px: int = 2000,
    bbox: tuple[float, float, float, float] | None = None,
    title: str | None = None,
) -> Path:
    """Write a PNG of ``world``: road surface, boundaries, dividers, crossings, a scale bar and a legend.

    ``size_px`` is the longer side of the image; ``bbox`` ``(x0, y0, x1, y1)`` in metres zooms
    in (default: the whole map plus a margin).  The PNG is palette-quantised (a map has a few
    flat colours), which keeps a city at 2000 px well under a megabyte.
    """
    path = Path(path)
    if bbox is None:
        x0, y0, x1, y1 = world.bounds()
        pad = 0.03 * max(x1 - x0, y1 - y0, 1.0)
        x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    else:
        x0, y0, x1, y1 = bbox
        pad = 0.03 * max(x1 - x0, y1 - y0)
    w_m, h_m = x1 - x0, y1 - y0
    dpi = 100
    scale = size_px / max(w_m, h_m)
    fig = plt.figure(figsize=(w_m * scale / dpi, h_m * scale / dpi), dpi=dpi, facecolor=BACKGROUND)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_facecolor(BACKGROUND)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.axis("off")

    # Line widths in points follow the image scale, clamped so a big city stays readable.
    px_per_m = scale
    pt = 72.0 / dpi
    paint_lw = min(max(0.15 * px_per_m, 0.6), 3.0) * pt
    curb_lw = min(max(0.25 * px_per_m, 0.8), 4.0) * pt

    # Edge in the fill colour hides the seams between the hole-free pieces of one surface.
    ax.add_collection(PolyCollection(world.road_surface, facecolors=SURFACE, edgecolors=SURFACE, linewidths=0.4))
    ax.add_collection(PolyCollection(world.crossings, facecolors=CROSSING, edgecolors="none"))
    ax.add_collection(LineCollection([b.points for b in world.boundaries], colors=BOUNDARY, linewidths=curb_lw))
    solid = [d.points for d in world.dividers if not d.dashed]
    dashed = [d.points for d in world.dividers if d.dashed]
    ax.add_collection(LineCollection(solid, colors=SOLID_DIVIDER, linewidths=paint_lw))
    dash_pattern = (0, (max(3.0 * px_per_m, 3.0) / paint_lw / (dpi / 72), max(6.0 * px_per_m, 3.0) / paint_lw / (dpi / 72)))
    ax.add_collection(LineCollection(dashed, colors=DASHED_DIVIDER, linewidths=paint_lw, linestyles=[dash_pattern]))

    bar_m = _nice_length(w_m / 5)
    bx, by = x0 + pad * 0.5, y0 + pad * 0.4
    ax.plot([bx, bx + bar_m], [by, by], color="black", linewidth=3 * pt * 2, solid_capstyle="butt")
    label = f"{bar_m / 1000:g} km" if bar_m >= 1000 else f"{bar_m:g} m"
    fontsize = max(8.0, size_px / 120)
    ax.text(bx + bar_m / 2, by + pad * 0.15, label, ha="center", va="bottom", fontsize=fontsize)

    handles = [
        Patch(facecolor=SURFACE, label="road surface"),
        Line2D([], [], color=BOUNDARY, linewidth=2, label=f"boundary ({len(world.boundaries)})"),
        Line2D([], [], color=SOLID_DIVIDER, linewidth=2, label=f"divider, solid ({len(solid)})"),
        Line2D([], [], color=DASHED_DIVIDER, linewidth=2, linestyle="--", label=f"divider, dashed ({len(dashed)})"),
        Patch(facecolor=CROSSING, label=f"crossing ({len(world.crossings)})"),
    ]
    legend = ax.legend(handles=handles, loc="upper right", fontsize=fontsize, framealpha=0.9,
                       facecolor="#d0d0d0", title=title or world.map_id, title_fontsize=fontsize * 1.1)
    legend.get_frame().set_edgecolor("#606060")
    if world.attribution:
        ax.text(x1 - pad * 0.2, y0 + pad * 0.2, world.attribution, ha="right", va="bottom",
                fontsize=fontsize * 0.6, color="#303030")

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor=BACKGROUND)
    plt.close(fig)
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(colors=48, method=Image.Quantize.MEDIANCUT)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)
    return path
