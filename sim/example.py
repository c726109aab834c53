"""A small self-contained example: a straight two-by-two-lane road with one zebra crossing, 12 keyframes at 2 Hz.

``python -m nmp.sim.example --out examples/straight-road`` writes a complete scene folder: six camera
images per keyframe, the BEV ground truth, ``scene.json`` and the world map (``world.json``).
The road runs from −60 m to +60 m rotated 10° from the map's x axis, so the drive crosses tile
borders and negative coordinates and its BEV footprint is rotated against the prior grid.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nmp.contract.geometry import Pose
from nmp.contract.scene import WEATHERS
from nmp.maps.gt import GtRasterizer
from nmp.maps.world import Line, RoadEdge, World
from nmp.sim.changes import CHANGE_KINDS, ChangeSpec, WorldChange, place_change
from nmp.sim.dataset import write_scene
from nmp.sim.drive import route_path
from nmp.sim.render import Vehicle

__all__ = [
    "EXAMPLE_MAP_ID",
    "LANE_WIDTH_M",
    "example_change",
    "example_drive",
    "example_traffic",
    "straight_road",
    "write_change_pair",
]

EXAMPLE_MAP_ID = "example-straight"
LANE_WIDTH_M = 3.5
ROAD_YAW = math.radians(10.0)
HALF_LENGTH_M = 60.0
CROSSING_S_M, CROSSING_WIDTH_M = 18.0, 4.0


def _to_map(s: np.ndarray | float, t: np.ndarray | float) -> np.ndarray:
    """Road coordinates (``s`` along the road, ``t`` to its left, metres) → map frame ``(..., 2)``."""
    c, n = math.cos(ROAD_YAW), math.sin(ROAD_YAW)
    s, t = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64))
    return np.stack([c * s - n * t, n * s + c * t], axis=-1)


def straight_road(lanes_per_direction: int = 2) -> World:
    """The example world: solid centre line, dashed lane dividers, curbs, one crossing, a two-edge graph."""
    s = np.linspace(-HALF_LENGTH_M, HALF_LENGTH_M, 25)
    half = lanes_per_direction * LANE_WIDTH_M
    dividers = [Line(_to_map(s, 0.0), dashed=False)]
    for k in range(1, lanes_per_direction):
        dividers += [Line(_to_map(s, k * LANE_WIDTH_M), dashed=True), Line(_to_map(s, -k * LANE_WIDTH_M), dashed=True)]
    boundaries = [Line(_to_map(s, half)), Line(_to_map(s, -half))]
    surface = _to_map(
        np.array([-HALF_LENGTH_M, HALF_LENGTH_M, HALF_LENGTH_M, -HALF_LENGTH_M]), np.array([-half, -half, half, half])
    )
    c0, c1 = CROSSING_S_M - CROSSING_WIDTH_M / 2, CROSSING_S_M + CROSSING_WIDTH_M / 2
    crossing = _to_map(np.array([c0, c1, c1, c0]), np.array([-half, -half, half, half]))
    # Each directed edge runs along the middle of its own carriageway (right-hand traffic).
    mid = half / 2
    edges = [
        RoadEdge("west", "east", _to_map(s, -mid), lanes=lanes_per_direction, speed_mps=13.9),
        RoadEdge("east", "west", _to_map(s[::-1], mid), lanes=lanes_per_direction, speed_mps=13.9),
    ]
    return World(
        EXAMPLE_MAP_ID,
        dividers=dividers,
        crossings=[crossing],
        boundaries=boundaries,
        road_surface=[surface],
        edges=edges,
        attribution="synthetic example (NMP project)",
    )


def example_drive(frames: int = 12, hz: float = 2.0, speed_mps: float = 8.0, start_s: float = -20.0) -> list[Pose]:
    """Keyframe poses driving east in the inner eastbound lane."""
    t_lane = -LANE_WIDTH_M / 2 - 0.12  # a little off the lane centre, as drivers are
    out = []
    for k in range(frames):
        s = start_s + speed_mps * k / hz
        x, y = _to_map(s, t_lane)
        out.append(Pose(float(x), float(y), ROAD_YAW))
    return out


def example_traffic(time_s: float) -> list[Vehicle]:
    """Two other cars: one ahead in the outer eastbound lane, one oncoming."""
    ahead_s = -12.0 + 7.0 * time_s
    oncoming_s = 45.0 - 11.0 * time_s
    a = _to_map(ahead_s, -1.5 * LANE_WIDTH_M)
    b = _to_map(oncoming_s, 0.5 * LANE_WIDTH_M)
    return [
        Vehicle(float(a[0]), float(a[1]), ROAD_YAW, color=(30, 60, 140)),
        Vehicle(float(b[0]), float(b[1]), ROAD_YAW + math.pi, color=(200, 200, 195), length=4.9, height=1.6),
    ]


def example_change(kind: str, world: World | None = None) -> WorldChange:
    """A change of ``kind`` on the example road, ahead of the example drive (eastbound, inner lane)."""
    world = world or straight_road()
    path = route_path(world, [0], 0)
    start_s = HALF_LENGTH_M + example_drive(1)[0].x / math.cos(ROAD_YAW)  # the drive's start along the path
    change = place_change(world, ChangeSpec(kind=kind, traversal=1), "example", path, start_s, [])
    if change is None:
        raise ValueError(f"no {kind} change fits on the example road")
    return change


def write_change_pair(out: Path, kind: str, *, frames: int = 12, weather: str = "clear", seed: int = 0) -> None:
    """``out/before`` and ``out/after``: the example drive on the road before and after a change of ``kind``.

    Both scenes mark, per frame, the GT cells where the two roads differ (``changed/*.png``).  Only the
    oncoming car of :func:`example_traffic` drives: the other one's lane may be closed.
    """
    before = straight_road()
    after = example_change(kind, before).apply(before)
    for name, world, other in (("before", before, after), ("after", after, before)):
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        world.save(folder / "world.json")
        write_scene(
            folder,
            world,
            example_drive(frames),
            scene_id=f"straight-road-{kind}-{name}",
            weather=weather,
            traffic=lambda t: example_traffic(t)[1:],
            seed=seed,
            other_gt=GtRasterizer(other),
        )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nmp.sim.example", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("examples/straight-road"), help="scene folder to write")
    ap.add_argument("--frames", type=int, default=12, help="keyframes at 2 Hz")
    ap.add_argument("--weather", choices=WEATHERS, default="clear")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--change",
        choices=CHANGE_KINDS,
        help="write a pair of scenes instead, OUT/before and OUT/after: the road before and after this change",
    )
    args = ap.parse_args(argv)
    if args.change is not None:
        write_change_pair(args.out, args.change, frames=args.frames, weather=args.weather, seed=args.seed)
        print(f"wrote {args.out / 'before'} and {args.out / 'after'}")
        return 0
    world = straight_road()
    args.out.mkdir(parents=True, exist_ok=True)
    world.save(args.out / "world.json")
    write_scene(
        args.out,
        world,
        example_drive(args.frames),
        scene_id=f"straight-road-{args.weather}",
        weather=args.weather,
        traffic=example_traffic,
        seed=args.seed,
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
