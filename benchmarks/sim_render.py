"""Rendering throughput of the simulator: frames per second of six cameras + the GT raster.

    .venv/bin/python benchmarks/sim_render.py [--frames 20] [--height 128 --width 352] [--supersample 1]
    .venv/bin/python benchmarks/sim_render.py --dataset [--workers N] [--areas 4 --traversals 2 --scene-seconds 10]

Without ``--dataset``: drives the example straight road and a procedural city, one process, and
prints cold (texture tiles drawn on the way) and warm (tiles cached) rates per weather.
With ``--dataset``: writes a small dataset on the procedural city with ``nmp-sim dataset``'s
writer (render, JPEG, GT PNG, scene.json; ``--workers`` processes) into a temporary folder and
prints its frames per second end to end.  Both run on the CPU.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from nmp.maps.gt import GtRasterizer
from nmp.sim.cameras import nuscenes_rig
from nmp.sim.dataset import DatasetConfig, default_workers, write_dataset
from nmp.sim.drive import drive, make_traffic, random_route, route_path
from nmp.sim.example import example_drive, example_traffic, straight_road
from nmp.sim.procedural import generate_city
from nmp.sim.render import Renderer


def _rate(renderer: Renderer, gt: GtRasterizer, poses, traffic, weather: str) -> float:
    t = time.perf_counter()
    for k, pose in enumerate(poses):
        renderer.render(pose, weather=weather, vehicles=traffic(k / 2), seed=k)
        gt(pose)
    return len(poses) / (time.perf_counter() - t)


def render_rates(args: argparse.Namespace) -> None:
    cams = nuscenes_rig(args.height, args.width)
    city = generate_city(0, blocks=(4, 4))
    rng = np.random.default_rng(0)
    path = route_path(city, random_route(city, rng, 400.0), 0)
    log = drive(path, duration_s=args.frames / 2)
    worlds = [
        ("example straight road", straight_road(), example_drive(args.frames, speed_mps=5.0), example_traffic),
        ("procedural city 4x4", city, log.poses, make_traffic(city, rng, path, 0, log)),
    ]
    print(f"6 cameras {args.height}x{args.width}, supersample {args.supersample}, + GT 200x400; frames/s:")
    for name, world, poses, traffic in worlds:
        renderer = Renderer(world, cams, supersample=args.supersample)
        gt = GtRasterizer(world)
        cold = _rate(renderer, gt, poses, traffic, "clear")
        for weather in ("clear", "rain", "night", "night-rain"):
            warm = _rate(renderer, gt, poses, traffic, weather)
            print(f"  {name:24s} {weather:10s} cold {cold:5.2f}  warm {warm:5.2f}")


def dataset_rate(args: argparse.Namespace) -> None:
    world = generate_city(0, blocks=(5, 5))
    config = DatasetConfig(
        areas=args.areas,
        traversals=args.traversals,
        scene_seconds=args.scene_seconds,
        height=args.height,
        width=args.width,
        supersample=args.supersample,
    )
    workers = args.workers or default_workers()
    with tempfile.TemporaryDirectory(prefix="nmp-bench-") as tmp:
        t = time.perf_counter()
        manifest = write_dataset(world, Path(tmp), config, progress=False, workers=workers)
        seconds = time.perf_counter() - t
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    print(
        f"dataset {args.areas} areas x {args.traversals} traversals x {args.scene_seconds:g} s, "
        f"{workers} workers, load {os.getloadavg()[0]:.2f}: {manifest['frames']} frames in {seconds:.1f} s "
        f"= {manifest['frames'] / seconds:.2f} frames/s, {size / manifest['frames'] / 1e3:.0f} kB/frame, "
        f"weather {manifest['weather_frames']}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=352)
    ap.add_argument("--supersample", type=int, default=1)
    ap.add_argument("--dataset", action="store_true", help="time the dataset writer end to end instead")
    ap.add_argument("--workers", type=int, help="dataset writer processes (default: as nmp-sim dataset)")
    ap.add_argument("--areas", type=int, default=4)
    ap.add_argument("--traversals", type=int, default=2)
    ap.add_argument("--scene-seconds", type=float, default=10.0)
    args = ap.parse_args()
    dataset_rate(args) if args.dataset else render_rates(args)


if __name__ == "__main__":
    main()
