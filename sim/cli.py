"""``nmp-sim``: build driving datasets and look at them.

Subcommands::

    nmp-sim dataset --world procedural[:SEED] | sumo:NET.xml | NAME | WORLD.json --out DIR [--workers N] ...

(``NAME``: a real network of the SUMO wheel, ``sim.sumo.REAL_NETS``: berlin, braunschweig, a10-motorway.)
    nmp-sim example --out examples/straight-road
    nmp-sim draw-map WORLD.json out.png
    nmp-sim draw-frame SCENE.json out.png --frame K [--vectors FILE.geojson]   (the six cameras as one grid)
    nmp-sim draw-gt SCENE.json --frame K out.png [--world WORLD.json --range 100x100]

Parsing only: the work is in :mod:`sim.dataset`, :mod:`sim.example`, :mod:`sim.draw`, :mod:`sim.viz`.
Bad input (a missing image, a NaN pose, an unreadable world) ends with one line naming the file
and field, and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from nmp.contract.scene import WEATHERS, LoadedScene, SceneError, load_gt, load_image, load_scene
from nmp.maps.world import World
from nmp.sim.changes import CHANGE_KINDS

__all__ = ["load_world", "main"]


class CliError(Exception):
    """A user-facing problem: printed as one line, exit status 2."""


def load_world(spec: str) -> World:
    """``procedural[:SEED]``, ``procedural-irregular[:SEED]``, ``sumo:PATH``, a real network's name or a ``world.json``.

    The names are those of :data:`sim.sumo.REAL_NETS` (``berlin``, ``braunschweig``, ``a10-motorway``),
    fetched from the eclipse-sumo wheel on first use.
    """
    kind, _, arg = spec.partition(":")
    if kind in ("procedural", "procedural-irregular"):
        from nmp.sim.procedural import generate_city

        try:
            seed = int(arg) if arg else 0
        except ValueError:
            raise CliError(f"--world {spec}: the seed after 'procedural:' must be an integer") from None
        return generate_city(seed, layout="irregular" if kind.endswith("irregular") else "grid", blocks=(5, 5))
    if kind == "sumo":
        from nmp.sim.sumo import load_sumo_net

        return load_sumo_net(arg)
    from nmp.sim.sumo import REAL_NETS, load_real_net

    if spec in REAL_NETS:
        return load_real_net(spec)
    path = Path(spec)
    if not path.is_file():
        raise CliError(
            f"--world {spec}: no such world file (or use procedural[:SEED], sumo:PATH, {', '.join(REAL_NETS)})"
        )
    try:
        return World.load(path)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CliError(f"{path}: not a world.json ({type(exc).__name__}: {exc})") from None


def _frame(loaded: LoadedScene, k: int, path: Path):
    n = len(loaded.scene.frames)
    if not -n <= k < n:
        raise CliError(f"{path}: --frame {k} out of range; the scene has frames 0..{n - 1}")
    return loaded.scene.frames[k]


def _cmd_dataset(args: argparse.Namespace) -> int:
    from nmp.sim.dataset import DatasetConfig, write_dataset
    from nmp.sim.localization import PoseError

    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers {args.workers}: need at least 1")
    world = load_world(args.world)
    mix = dict(zip(WEATHERS, args.weather_mix, strict=True)) if args.weather_mix else None
    fields = ("areas", "traversals", "scene_seconds", "days", "test_fraction", "split_margin_m")
    fields += ("moving_vehicles", "parked_vehicles", "height", "width", "supersample", "seed", "gt_range", "split")
    config = DatasetConfig(
        **{name: getattr(args, name) for name in fields},
        pose_error=PoseError(
            offset_m=args.pose_offset_m,
            offset_deg=args.pose_offset_deg,
            drift_m=args.pose_drift_m,
            drift_deg=args.pose_drift_deg,
            jitter_m=args.pose_noise_m,
            jitter_deg=args.pose_noise_deg,
        ),
        **({"weather_mix": mix} if mix else {}),
        changes=[{"kind": k, "traversal": args.change_traversal, "areas": args.change_areas} for k in args.change],
    )
    start = time.perf_counter()
    manifest = write_dataset(world, args.out, config, progress=not args.quiet, workers=args.workers)
    seconds = time.perf_counter() - start
    print(
        f"{args.out}: {manifest['scenes']} scenes, {manifest['frames']} frames, "
        f"{manifest['km_driven']} km, weather {manifest['weather_frames']}; "
        f"{seconds:.0f} s, {manifest['frames'] / seconds:.2f} frames/s"
    )
    return 0


def _cmd_example(args: argparse.Namespace) -> int:
    from nmp.sim.example import main as example_main

    return example_main(
        ["--out", str(args.out), "--weather", args.weather] + (["--change", args.change] if args.change else [])
    )


def _cmd_draw_map(args: argparse.Namespace) -> int:
    from nmp.sim.draw import draw_world

    world = load_world(str(args.world))
    draw_world(world, args.out, size_px=args.size)
    print(f"wrote {args.out}")
    return 0


def _cmd_draw_frame(args: argparse.Namespace) -> int:
    from nmp.contract.palette import with_legend
    from nmp.sim.viz import camera_grid, draw_on_cameras

    loaded = load_scene(args.scene)
    frame = _frame(loaded, args.frame, args.scene)
    images = {name: load_image(loaded.image_path(frame, name)) for name in frame.images}
    if args.vectors is not None:
        from nmp.maps.vectors import VectorFormatError, read_geojson

        try:
            elements = read_geojson(args.vectors)
        except VectorFormatError as exc:
            raise CliError(str(exc)) from None
        lines = [(el.label, el.points) for el in elements]
        images = draw_on_cameras(images, loaded.scene.cameras, frame.pose(), lines)
    with_legend(camera_grid(images)).save(args.out)  # the cameras are named in the grid, the classes in the legend
    print(f"wrote {args.out}")
    return 0


def _cmd_draw_gt(args: argparse.Namespace) -> int:
    from nmp.contract.palette import with_legend
    from nmp.maps.gt import GT_RANGES, GtRasterizer
    from nmp.sim.viz import gt_image

    loaded = load_scene(args.scene, check_files=False)
    frame = _frame(loaded, args.frame, args.scene)
    if args.world is not None:
        gt = GtRasterizer(load_world(str(args.world)))(frame.pose(), GT_RANGES[args.range])
    elif frame.gt is not None:
        path = loaded.gt_path(frame)
        if not path.is_file():
            raise SceneError(f"{args.scene}: field frames[{args.frame}].gt: GT file not found: {path}")
        gt = load_gt(path)
    else:
        raise CliError(f"{args.scene}: frames[{args.frame}] has no GT; pass --world WORLD.json to rasterise it")
    with_legend(gt_image(gt)).save(args.out)
    print(f"wrote {args.out}")
    return 0


def _parser() -> argparse.ArgumentParser:
    from nmp.maps.gt import GT_RANGES
    from nmp.sim.dataset import DatasetConfig

    ap = argparse.ArgumentParser(prog="nmp-sim", description="Simulated driving data for the neural map prior.")
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser(
        "dataset",
        help="render a multi-traversal dataset (scenes, GT, splits, manifest)",
        description="Plan areas on the world's road graph, drive each several times over simulated "
        "weeks in mixed weather and traffic, and write scenes, splits and a manifest.",
    )
    d.add_argument(
        "--world",
        default="procedural",
        help="procedural[:SEED], procedural-irregular[:SEED], sumo:NET.xml, a real network "
        "(berlin, braunschweig, a10-motorway: sim.sumo.REAL_NETS), or a world.json",
    )
    d.add_argument("--out", type=Path, required=True, help="dataset folder")
    for flag, name in (
        ("--areas", "areas"),
        ("--traversals", "traversals"),
        ("--scene-seconds", "scene_seconds"),
        ("--days", "days"),
        ("--test-fraction", "test_fraction"),
        ("--split-margin-m", "split_margin_m"),
        ("--vehicles", "moving_vehicles"),
        ("--parked", "parked_vehicles"),
        ("--height", "height"),
        ("--width", "width"),
        ("--supersample", "supersample"),
        ("--gt-range", "gt_range"),
    ):
        f = DatasetConfig.model_fields[name]  # one definition of each parameter: sim.dataset.DatasetConfig
        d.add_argument(flag, dest=name, type=f.annotation, default=f.default, help=f.description)
    # Localisation error of the poses in scene.json (sim.localization); images and GT use the true pose.
    pe = d.add_argument_group("localisation error (what the car believes; default exact)")
    pe.add_argument("--pose-offset-m", type=float, default=0.0, help="σ of a per-traversal x/y offset (m)")
    pe.add_argument("--pose-offset-deg", type=float, default=0.0, help="σ of a per-traversal yaw offset (°)")
    pe.add_argument("--pose-drift-m", type=float, default=0.0, help="random-walk σ in x/y after 1 s (m/√s)")
    pe.add_argument("--pose-drift-deg", type=float, default=0.0, help="random-walk σ in yaw after 1 s (°/√s)")
    pe.add_argument("--pose-noise-m", type=float, default=0.0, help="σ of independent per-frame x/y jitter (m)")
    pe.add_argument("--pose-noise-deg", type=float, default=0.0, help="σ of independent per-frame yaw jitter (°)")
    d.add_argument(
        "--split",
        choices=("geography", "naive"),
        default="geography",
        help=DatasetConfig.model_fields["split"].description,
    )
    ch = d.add_argument_group("a changing world (sim.changes; default none)")
    ch.add_argument(
        "--change",
        action="append",
        default=[],
        choices=CHANGE_KINDS,
        help="change the road of each chosen area between traversals (repeat for several kinds: areas take them "
        "in turn); the dataset marks the GT cells that changed (scenes/*/changed/*.png) and lists the changes "
        "in manifest.json",
    )
    ch.add_argument(
        "--change-traversal", type=int, default=2, help="the areas' traversals from this index on see the change"
    )
    ch.add_argument("--change-areas", choices=("test", "all"), default="test", help="which areas get a change")
    d.add_argument(
        "--weather-mix",
        type=float,
        nargs=4,
        metavar=("CLEAR", "RAIN", "NIGHT", "NIGHT_RAIN"),
        help="relative frequencies of the four weathers (default 0.5 0.2 0.2 0.1)",
    )
    d.add_argument("--seed", type=int, default=0)
    d.add_argument(
        "--workers",
        type=int,
        help="render processes, one area at a time each (default: the CPUs available, at most 4); "
        "the output is the same for any number",
    )
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(run=_cmd_dataset)

    e = sub.add_parser("example", help="write the small straight-road example scene")
    e.add_argument("--out", type=Path, default=Path("examples/straight-road"))
    e.add_argument("--weather", choices=WEATHERS, default="clear")
    e.add_argument(
        "--change",
        choices=CHANGE_KINDS,
        help="write OUT/before and OUT/after instead: the drive on the road before and after this change "
        "(crossing-removed or road-works fit the example road)",
    )
    e.set_defaults(run=_cmd_example)

    m = sub.add_parser("draw-map", help="picture of a whole world")
    m.add_argument("world", help="world.json (or procedural[:SEED], sumo:NET.xml, a real network's name)")
    m.add_argument("out", type=Path)
    m.add_argument("--size", type=int, default=2000, help="longer side in pixels")
    m.set_defaults(run=_cmd_draw_map)

    f = sub.add_parser("draw-frame", help="the six camera images of one frame as a grid")
    f.add_argument("scene", type=Path)
    f.add_argument("out", type=Path)
    f.add_argument("--frame", type=int, default=0)
    f.add_argument(
        "--vectors",
        type=Path,
        metavar="FILE.geojson",
        help="draw these map elements (map frame, e.g. nmp-client replay --vectors output) into the cameras",
    )
    f.set_defaults(run=_cmd_draw_frame)

    g = sub.add_parser("draw-gt", help="the GT raster of one frame (car drives up the page)")
    g.add_argument("scene", type=Path)
    g.add_argument("out", type=Path)
    g.add_argument("--frame", type=int, default=0)
    g.add_argument("--world", type=Path, help="rasterise from this world instead of reading the GT PNG")
    g.add_argument(
        "--range",
        default="60x30",
        choices=tuple(GT_RANGES),
        help="BEV range when rasterising from --world",
    )
    g.set_defaults(run=_cmd_draw_gt)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    from nmp.sim.errors import WorldError

    try:
        return args.run(args)
    except (SceneError, CliError, WorldError) as exc:
        print(f"nmp-sim {args.command}: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # bad combinations of arguments (e.g. a world too small for the areas)
        print(f"nmp-sim {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
