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

from nmp.contract.palette import CLASS_HEX  # noqa: E402
from nmp.maps.world import World  # noqa: E402

__all__ = ["draw_world"]

BACKGROUND = "#eef0e8"
SURFACE = "#9a9a9a"
# The map classes in the project's one scheme (contract.palette); solid and broken dividers differ by line style.
BOUNDARY = CLASS_HEX["boundary"]
SOLID_DIVIDER = CLASS_HEX["divider"]  # solid lines between directions
DASHED_DIVIDER = CLASS_HEX["divider"]  # broken lines between lanes of one direction
CROSSING = CLASS_HEX["crossing"]


def _palette() -> Image.Image:
    """Class colours, black and white, and blends of each with the background and the road grey."""

    def rgb(h: str) -> tuple[int, int, int]:
        return int(h[1:3], 16), int(h[3:5], 16), int(h[5:7], 16)

    inks = [
        rgb(c)
        for c in (
            BOUNDARY,
            SOLID_DIVIDER,
            CROSSING,
            SURFACE,
            "#000000",
            "#d0d0d0",
            "#606060",
            "#303030",
        )
    ]
    bases = [rgb(BACKGROUND), rgb(SURFACE), rgb("#d0d0d0")]
    colours = set(inks) | set(bases)
    for ink in inks:
        for base in bases:
            for a in (0.2, 0.4, 0.6, 0.8):
                colours.add(tuple(round(a * i + (1 - a) * b) for i, b in zip(ink, base, strict=True)))
    flat = [v for c in sorted(colours)[:256] for v in c]
    pal = Image.new("P", (1, 1))
    pal.putpalette(flat + flat[:3] * (256 - len(flat) // 3))
    return pal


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
    in (default: the whole map plus a margin).  The image is mapped onto a fixed palette of the
    class colours and their anti-aliasing blends, which keeps a city at 2000 px near 200 kB.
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
    # Paint of 3 m dashes with 6 m gaps; matplotlib counts dash lengths in line widths.
    lw_px = paint_lw * dpi / 72
    dash_pattern = (0, (max(3.0 * px_per_m, 3.0) / lw_px, max(6.0 * px_per_m, 3.0) / lw_px))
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
    legend = ax.legend(
        handles=handles,
        loc="upper right",
        fontsize=fontsize,
        framealpha=0.9,
        facecolor="#d0d0d0",
        title=title or world.map_id,
        title_fontsize=fontsize * 1.1,
    )
    legend.get_frame().set_edgecolor("#606060")
    if world.attribution:
        ax.text(
            x1 - pad * 0.2,
            y0 + pad * 0.2,
            world.attribution,
            ha="right",
            va="bottom",
            fontsize=fontsize * 0.6,
            color="#303030",
        )

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor=BACKGROUND)
    plt.close(fig)
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(palette=_palette(), dither=Image.Dither.NONE)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)
    return path


def main(argv: list[str] | None = None) -> None:
    """``python -m nmp.sim.draw {procedural,sumo,berlin,braunschweig,...} OUT.png``: draw a world to a PNG."""
    import argparse

    from nmp.sim.sumo import REAL_NETS

    parser = argparse.ArgumentParser(prog="python -m nmp.sim.draw", description=main.__doc__)
    parser.add_argument(
        "source",
        choices=["procedural", "sumo", *REAL_NETS],
        help="procedural: generate_city; sumo: any .net.xml given with --net; "
        f"{', '.join(REAL_NETS)}: a real network of the SUMO wheel (sim.sumo.REAL_NETS), cached or fetched",
    )
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("--net", type=Path, help="the .net.xml for source=sumo")
    parser.add_argument("--seed", type=int, default=0, help="procedural: seed")
    parser.add_argument("--layout", choices=["grid", "irregular"], default="grid", help="procedural: layout")
    parser.add_argument("--blocks", type=int, nargs=2, default=(4, 4), help="procedural: blocks in x and y")
    parser.add_argument("--size-px", type=int, default=2000, help="longer side of the image")
    args = parser.parse_args(argv)
    if args.source in REAL_NETS:
        from nmp.sim.sumo import load_real_net

        world = load_real_net(args.source)
    elif args.source == "sumo":
        from nmp.sim.sumo import load_sumo_net

        if args.net is None:
            parser.error("source=sumo needs --net FILE")
        world = load_sumo_net(args.net)
    else:
        from nmp.sim.procedural import generate_city

        world = generate_city(args.seed, layout=args.layout, blocks=tuple(args.blocks))
    print(draw_world(world, args.out, size_px=args.size_px))


if __name__ == "__main__":
    main()
