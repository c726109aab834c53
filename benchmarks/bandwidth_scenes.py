"""City drives for ``benchmarks/bandwidth.py``: one long route per world, rendered once and cached.

    python benchmarks/bandwidth_scenes.py [--cache .nmp/bench/bandwidth] [--km 2.0]

A drive is a random walk over the world's road graph (``sim.drive``) of at least ``--km``,
keyframes at 2 Hz, clear weather, no traffic (rendering cost), recorded poses = true poses.
Scenes land in ``<cache>/<world>/scene.json``; an existing scene is reused.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from nmp.maps.world import World
from nmp.sim.dataset import write_scene
from nmp.sim.drive import drive, random_route, route_path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CACHE = REPO / ".nmp" / "bench" / "bandwidth"
WORLDS = ("procedural", "berlin")


def load_world(name: str) -> World:
    if name == "procedural":
        from nmp.sim.procedural import generate_city

        return generate_city(0, layout="grid", blocks=(5, 5))
    from nmp.sim.sumo import load_berlin

    return load_berlin()


def city_drive(world: World, km: float, seed: int) -> tuple[list, list[float]]:
    """Poses and times (s) of a drive of at least ``km`` over ``world`` (2 Hz keyframes)."""
    rng = np.random.default_rng(seed)
    for _ in range(50):  # a walk that dead-ends early is retried from another edge
        route = random_route(world, rng, min_length_m=km * 1000 + 200)
        path = route_path(world, route)
        if path.length_m >= km * 1000 + 100:
            break
    else:
        raise RuntimeError(f"no route of {km} km found in {world.map_id}")
    log = drive(path, duration_s=4 * km * 1000, hz=2.0, start_s=20.0, speed_factor=0.9)
    keep = int(np.searchsorted(log.s, log.s[0] + km * 1000)) + 1
    return log.poses[:keep], [float(t) for t in log.times[:keep]]


def ensure_scene(cache: Path, name: str, km: float = 2.0, seed: int = 11) -> Path:
    """``<cache>/<name>/scene.json``, rendered if missing."""
    out = cache / name
    path = out / "scene.json"
    if path.is_file():
        return path
    world = load_world(name)
    poses, times = city_drive(world, km, seed)
    start = time.perf_counter()
    write_scene(out, world, poses, scene_id=f"bandwidth-{name}", times=times, t0=0.0, seed=seed)
    print(f"rendered {name}: {len(poses)} frames in {time.perf_counter() - start:.0f} s -> {path}")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--km", type=float, default=2.0)
    parser.add_argument("--world", choices=WORLDS, action="append")
    args = parser.parse_args()
    for name in args.world or WORLDS:
        print(ensure_scene(args.cache, name, args.km))


if __name__ == "__main__":
    main()
