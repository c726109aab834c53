"""Rendering throughput of the simulator: frames per second of six cameras + the GT raster.

    .venv/bin/python benchmarks/sim_render.py [--frames 20] [--height 128 --width 352] [--supersample 1]

Drives the example straight road (and a procedural city when ``sim.procedural`` is present) and
reports cold (texture tiles drawn on the way) and warm (tiles cached) rates, one process, CPU.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim.cameras import nuscenes_rig
from sim.drive import drive, make_traffic, random_route, route_path
from sim.example import example_drive, example_traffic, straight_road
from sim.gt import GtRasterizer
from sim.render import Renderer


def _rate(renderer: Renderer, gt: GtRasterizer, poses, traffic, weather: str) -> float:
    t = time.perf_counter()
    for k, pose in enumerate(poses):
        renderer.render(pose, weather=weather, vehicles=traffic(k / 2), seed=k)
        gt(pose)
    return len(poses) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=352)
    ap.add_argument("--supersample", type=int, default=1)
    args = ap.parse_args()
    cams = nuscenes_rig(args.height, args.width)
    worlds = [("example straight road", straight_road(), example_drive(args.frames, speed_mps=5.0), example_traffic)]
    try:
        from sim.procedural import generate_city

        city = generate_city(0, blocks=(4, 4))
        rng = np.random.default_rng(0)
        path = route_path(city, random_route(city, rng, 400.0), 0)
        log = drive(path, duration_s=args.frames / 2)
        worlds.append(("procedural city 4x4", city, log.poses, make_traffic(city, rng, path, 0, log)))
    except ImportError:
        pass
    print(f"6 cameras {args.height}x{args.width}, supersample {args.supersample}, + GT 200x400; frames/s:")
    for name, world, poses, traffic in worlds:
        renderer = Renderer(world, cams, supersample=args.supersample)
        gt = GtRasterizer(world)
        cold = _rate(renderer, gt, poses, traffic, "clear")
        for weather in ("clear", "night-rain"):
            warm = _rate(renderer, gt, poses, traffic, weather)
            print(f"  {name:24s} {weather:10s} cold {cold:5.2f}  warm {warm:5.2f}")


if __name__ == "__main__":
    main()
