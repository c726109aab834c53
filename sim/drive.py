"""Drives over a world's road graph: routes, lane paths, speed profiles, keyframe poses, traffic, schedules.

Conventions (shared with ``sim.procedural`` and ``sim.sumo``): a :class:`~sim.world.RoadEdge`
centreline runs down the middle of *its own direction's* lanes; traffic keeps right.  Lane
``k`` counts from the inside (``0`` = next to the centre line), so its centre is
``(k + ½ − n/2) · lane_width`` to the right of the edge centreline.

Speeds are the edge limit times a driver factor, capped in curves by a lateral acceleration of
2 m/s², with acceleration and braking limits; keyframes are sampled at 2 Hz from that motion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from nmp.contract.geometry import Pose
from nmp.contract.scene import WEATHERS
from nmp.maps.polyline import arc_lengths, cut, offset, resample
from nmp.maps.world import World
from nmp.sim.localization import PoseError, perturb_poses
from nmp.sim.render import Vehicle

__all__ = [
    "DriveLog",
    "Mover",
    "RoutePath",
    "Traversal",
    "drive",
    "make_traffic",
    "random_route",
    "route_path",
    "speed_profile",
    "successors",
    "traversal_schedule",
]

LANE_WIDTH_M = 3.3
LATERAL_ACCEL_MPS2 = 2.0
ACCEL_MPS2, BRAKE_MPS2 = 1.5, 2.5
STEP_M = 0.5  # resampling step of lane paths

# Body shapes and paints of other road users: (length, width, height), RGB.
_SHAPES = ((4.4, 1.8, 1.45), (4.7, 1.85, 1.5), (4.9, 1.95, 1.7), (3.8, 1.7, 1.5), (6.5, 2.2, 2.6), (9.0, 2.5, 3.0))
_PAINTS = (
    (20, 20, 22),
    (200, 200, 198),
    (120, 122, 128),
    (150, 20, 25),
    (25, 50, 120),
    (235, 235, 230),
    (60, 70, 60),
    (170, 120, 40),
)


@dataclass(frozen=True, eq=False)
class RoutePath:
    """A drivable path: ``points`` ``(N, 2)`` every ~0.5 m, arc length ``arc`` ``(N,)``, speed limits ``(N,)``."""

    points: np.ndarray
    arc: np.ndarray
    limit: np.ndarray
    edges: tuple[int, ...] = ()

    @property
    def length_m(self) -> float:
        return float(self.arc[-1])

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(..., 2)`` and heading (rad) at arc length ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length_m)
        x = np.interp(s, self.arc, self.points[:, 0])
        y = np.interp(s, self.arc, self.points[:, 1])
        d = np.gradient(self.points, self.arc, axis=0) if len(self.arc) > 2 else np.diff(self.points, axis=0)[[0, 0]]
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        return np.stack([x, y], axis=-1), np.interp(s, self.arc, heading)


def _adjacency(world: World) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for k, e in enumerate(world.edges):
        out.setdefault(e.start, []).append(k)
    return out


def successors(world: World, edge: int, adjacency: dict[str, list[int]] | None = None) -> list[int]:
    """Edges leaving the end node of ``edge``, without the U-turn back unless it is the only way on."""
    e = world.edges[edge]
    nxt = (adjacency if adjacency is not None else _adjacency(world)).get(e.end, [])
    no_u = [k for k in nxt if world.edges[k].end != e.start]
    return no_u or nxt


def random_route(
    world: World, rng: np.random.Generator, min_length_m: float, start_edge: int | None = None
) -> list[int]:
    """A random walk over the road graph (no U-turns where avoidable) at least ``min_length_m`` long, if possible."""
    if not world.edges:
        raise ValueError(f"world {world.map_id!r} has no road graph (edges) to drive on")
    if start_edge is None:
        lengths = np.array([e.length_m for e in world.edges])
        start_edge = int(rng.choice(len(lengths), p=lengths / lengths.sum()))
    adjacency = _adjacency(world)
    route, total = [start_edge], world.edges[start_edge].length_m
    while total < min_length_m:
        nxt = successors(world, route[-1], adjacency)
        if not nxt:
            break
        route.append(int(rng.choice(nxt)))
        total += world.edges[route[-1]].length_m
    return route


def _bend(a: np.ndarray, ta: np.ndarray, b: np.ndarray, tb: np.ndarray, step: float = 0.2) -> np.ndarray:
    """A quadratic Bézier from ``a`` (leaving along ``ta``) to ``b`` (arriving along ``tb``), end points excluded."""
    m = np.array([ta, tb]).T  # a + u0·ta = b − u1·tb: the corner where the two tangents meet
    if abs(np.linalg.det(m)) > 1e-3:
        u = np.linalg.solve(m, b - a)
        ctrl = a + ta * u[0] if u[0] > 0 and u[1] > 0 else (a + b) / 2
    else:
        ctrl = (a + b) / 2
    n = max(2, int(np.linalg.norm(b - a) / step) + 1)
    t = np.linspace(0, 1, n + 1)[1:-1, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * ctrl + t**2 * b


def route_path(
    world: World,
    edges: Sequence[int],
    lane: int = 0,
    *,
    lane_width_m: float = LANE_WIDTH_M,
    junction_m: float = 9.0,
    extra_right_m: float = 0.0,
) -> RoutePath:
    """The path of a car in lane ``lane`` (from the inside, clamped per edge) along ``edges``.

    Edge centrelines end at the junction node, offset to their own side of the street, so between
    two edges the last and first ``junction_m`` are replaced by a smooth curve (a quadratic Bézier
    tangent to both).  ``extra_right_m`` shifts the path further right (a car parked at the curb).
    """
    lines = []
    for k in edges:
        e = world.edges[k]
        ln = min(max(lane, 0), e.lanes - 1)
        lines.append((offset(e.centerline, -((ln + 0.5 - e.lanes / 2) * lane_width_m + extra_right_m)), e.speed_mps))
    pts: list[np.ndarray] = []
    lim: list[np.ndarray] = []
    for i, (p, speed) in enumerate(lines):
        length = arc_lengths(p)[-1]
        c0 = min(junction_m, 0.4 * length) if i > 0 else 0.0
        c1 = min(junction_m, 0.4 * length) if i < len(lines) - 1 else 0.0
        piece = cut(p, c0, length - c1)
        if pts:
            a, b = pts[-1][-1], piece[0]
            ta = pts[-1][-1] - pts[-1][-2]
            tb = piece[1] - piece[0]
            bend = _bend(a, ta / max(np.linalg.norm(ta), 1e-9), b, tb / max(np.linalg.norm(tb), 1e-9))
            pts.append(bend)
            lim.append(np.full(len(bend), min(speed, lines[i - 1][1])))
        pts.append(piece)
        lim.append(np.full(len(piece), speed))
    points, limit = resample(np.concatenate(pts), np.concatenate(lim), STEP_M)
    return RoutePath(points, arc_lengths(points), limit, tuple(edges))


def speed_profile(path: RoutePath, factor: float = 0.9, v_start: float | None = None) -> np.ndarray:
    """Target speed (m/s) at every path point: limit × ``factor``, curve cap, then accel/brake limits."""
    _, heading = path.at(path.arc)
    ds = np.maximum(np.gradient(path.arc), 1e-6)
    kappa = np.abs(np.gradient(heading)) / ds
    kappa = np.convolve(kappa, np.ones(9) / 9, mode="same")
    v = np.minimum(path.limit * factor, np.sqrt(LATERAL_ACCEL_MPS2 / np.maximum(kappa, 1e-6)))
    v = np.maximum(v, 1.0)
    if v_start is not None:
        v[0] = min(v[0], v_start)
    step = np.diff(path.arc)
    for i in range(1, len(v)):  # accelerate no faster than ACCEL
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * ACCEL_MPS2 * step[i - 1]))
    for i in range(len(v) - 2, -1, -1):  # brake no harder than BRAKE
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * BRAKE_MPS2 * step[i]))
    return v


@dataclass(frozen=True, eq=False)
class DriveLog:
    """Keyframes of one drive: times (s from the drive start), true and recorded poses, arc positions."""

    times: np.ndarray
    poses: list[Pose]
    recorded: list[Pose]
    s: np.ndarray

    @property
    def distance_m(self) -> float:
        return float(self.s[-1] - self.s[0])


def drive(
    path: RoutePath,
    *,
    duration_s: float = 20.0,
    hz: float = 2.0,
    start_s: float = 0.0,
    speed_factor: float = 0.9,
    rng: np.random.Generator | None = None,
    pose_error: PoseError | None = None,
) -> DriveLog:
    """Drive along ``path`` from ``start_s`` and record keyframes at ``hz`` for ``duration_s`` (or to the end).

    ``recorded`` poses carry the localisation error ``pose_error`` (:mod:`sim.localization`: a per-drive
    offset, a slow random walk and per-frame jitter, drawn from ``rng``); ``poses`` are the truth that
    images and GT are made from.
    """
    v = speed_profile(path, speed_factor)
    n = int(math.floor(duration_s * hz + 1e-9))
    times = np.arange(n) / hz
    dt = 0.05
    s, t, out = float(start_s), 0.0, []
    for tk in times:
        while t < tk - 1e-9:
            s += float(np.interp(s, path.arc, v)) * dt
            t += dt
        out.append(min(s, path.length_m))
    s_arr = np.array(out)
    xy, heading = path.at(s_arr)
    poses = [Pose(float(p[0]), float(p[1]), float(h)) for p, h in zip(xy, heading, strict=True)]
    recorded = poses
    if rng is not None and pose_error is not None and not pose_error.exact:
        recorded = perturb_poses(poses, times, pose_error, rng)
    return DriveLog(times, poses, recorded, s_arr)


@dataclass(frozen=True, eq=False)
class Mover:
    """Another vehicle: drives ``path`` from ``s0`` at constant ``speed_mps`` (0 = parked)."""

    path: RoutePath
    s0: float
    speed_mps: float
    shape: tuple[float, float, float]
    color: tuple[int, int, int]

    def vehicle_at(self, t: float) -> Vehicle | None:
        s = self.s0 + self.speed_mps * t
        if s > self.path.length_m:
            return None
        (x, y), yaw = self.path.at(s)
        length, width, height = self.shape
        return Vehicle(float(x), float(y), float(yaw), length, width, height, self.color)


@dataclass
class Traffic:
    """All other vehicles of one drive; ``vehicles_at(t)`` with ``t`` seconds from the drive start."""

    movers: list[Mover] = field(default_factory=list)

    def vehicles_at(self, t: float) -> list[Vehicle]:
        return [v for m in self.movers if (v := m.vehicle_at(t)) is not None]

    __call__ = vehicles_at


def make_traffic(
    world: World,
    rng: np.random.Generator,
    ego: RoutePath,
    ego_lane: int,
    ego_log: DriveLog,
    *,
    moving: int = 6,
    parked: int = 3,
    radius_m: float = 80.0,
) -> Traffic:
    """Vehicles on the graph around the ego's drive: ``moving`` in other lanes/roads, ``parked`` at curbs.

    Moving cars never share the ego's lane on the ego's own edges, so nobody drives through the ego;
    on a single-lane edge the car goes ahead of the ego at the ego's pace.
    """
    if not world.edges:
        return Traffic()
    centre = ego.points[len(ego.points) // 2]
    near = [
        k
        for k, e in enumerate(world.edges)
        if np.min(np.linalg.norm(e.centerline - centre, axis=1)) < radius_m + ego.length_m / 2
    ]
    near = near or list(range(len(world.edges)))
    ego_edges = set(ego.edges)
    ego_speed = ego_log.distance_m / max(float(ego_log.times[-1]), 1e-6) if len(ego_log.times) > 1 else 8.0
    movers = []
    for k in range(moving + parked):
        is_parked = k >= moving
        start = int(rng.choice(near))
        edges = random_route(world, rng, 250.0, start)
        lanes = world.edges[start].lanes
        lane = int(rng.integers(0, lanes))
        follow = False
        if not is_parked and start in ego_edges and lane == min(ego_lane, lanes - 1):
            if lanes > 1:
                lane = (lane + 1) % lanes
            else:
                follow = True
        if is_parked:
            lane = lanes - 1
        path = route_path(world, edges, lane, extra_right_m=(LANE_WIDTH_M / 2 + 0.4) if is_parked else 0.0)
        shape = _SHAPES[int(rng.integers(0, 4 if is_parked else len(_SHAPES)))]
        color = _PAINTS[int(rng.integers(0, len(_PAINTS)))]
        if follow:
            # Ahead of the ego in its lane: project the ego start onto this path and lead by 15–40 m.
            d = np.linalg.norm(path.points - np.array([ego_log.poses[0].x, ego_log.poses[0].y]), axis=1)
            s0, speed = float(path.arc[int(np.argmin(d))] + rng.uniform(15, 40)), ego_speed
        else:
            s0 = float(rng.uniform(0, max(path.length_m - 30, 1)))
            speed = 0.0 if is_parked else float(world.edges[start].speed_mps * rng.uniform(0.55, 0.95))
        movers.append(Mover(path, s0, speed, shape, color))
    return Traffic(movers)


@dataclass(frozen=True)
class Traversal:
    """One drive through an area: when (epoch seconds), in what weather, in which lane, with which seed."""

    area: str
    index: int
    start_time: float
    weather: str
    lane: int
    seed: int


DEFAULT_WEATHER_MIX = {"clear": 0.5, "rain": 0.2, "night": 0.2, "night-rain": 0.1}
EPOCH_S = 1_767_225_600.0  # 2026-01-01T00:00Z: simulated time starts here


def traversal_schedule(
    areas: Sequence[str],
    traversals: int,
    rng: np.random.Generator,
    *,
    days: float = 28.0,
    weather_mix: dict[str, float] | None = None,
    max_lanes: int = 4,
) -> list[Traversal]:
    """``traversals`` drives through each area spread over ``days`` simulated days, sorted by time.

    The hour of day follows the weather: night drives between 20:00 and 05:00, day drives 07:00–18:00.
    """
    mix = weather_mix or DEFAULT_WEATHER_MIX
    unknown = set(mix) - set(WEATHERS)
    if unknown:
        raise ValueError(f"unknown weather {sorted(unknown)}; choose from {WEATHERS}")
    names = list(mix)
    p = np.array([mix[n] for n in names], dtype=np.float64)
    out = []
    for area in areas:
        for j in range(traversals):
            weather = names[int(rng.choice(len(names), p=p / p.sum()))]
            day = float(rng.uniform(0, days))
            hour = rng.uniform(20, 29) % 24 if weather.startswith("night") else rng.uniform(7, 18)
            t = EPOCH_S + math.floor(day) * 86400 + hour * 3600
            out.append(
                Traversal(
                    area, j, round(t, 3), weather, int(rng.integers(0, max_lanes)), int(rng.integers(0, 2**31 - 1))
                )
            )
    out.sort(key=lambda tr: tr.start_time)
    # Number traversals of an area in time order.
    count: dict[str, int] = {}
    ordered = []
    for tr in out:
        k = count.get(tr.area, 0)
        count[tr.area] = k + 1
        ordered.append(Traversal(tr.area, k, tr.start_time, tr.weather, tr.lane, tr.seed))
    return ordered
