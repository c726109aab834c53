import math

import numpy as np
import pytest

from nmp.maps.world import RoadEdge, World
from nmp.sim.drive import (
    drive,
    make_traffic,
    random_route,
    route_path,
    successors,
    traversal_schedule,
)
from nmp.sim.example import LANE_WIDTH_M, straight_road
from nmp.sim.localization import PoseError


def _corner_world() -> World:
    """An L of two one-way edges: east along y = -1.75, then north along x = 101.75 (right-hand traffic)."""
    return World(
        "corner",
        edges=[
            RoadEdge("a", "b", np.array([[0.0, -1.75], [101.75, -1.75]]), lanes=1, speed_mps=10.0),
            RoadEdge("b", "c", np.array([[101.75, -1.75], [101.75, 100.0]]), lanes=1, speed_mps=10.0),
        ],
    )


def test_lane_offsets_keep_right():
    world = straight_road()  # eastbound edge runs along the middle of its two lanes
    east = next(k for k, e in enumerate(world.edges) if e.start == "west")
    inner, outer = (
        route_path(world, [east], 0, lane_width_m=LANE_WIDTH_M),
        route_path(world, [east], 1, lane_width_m=LANE_WIDTH_M),
    )
    mid = world.edges[east].centerline.mean(axis=0)
    # The road is rotated 10°: its right-hand normal is (sin 10°, −cos 10°).
    right = np.array([math.sin(math.radians(10)), -math.cos(math.radians(10))])
    off_in = (inner.points[len(inner.points) // 2] - mid) @ right
    off_out = (outer.points[len(outer.points) // 2] - mid) @ right
    assert off_in == pytest.approx(-LANE_WIDTH_M / 2, abs=1e-6)
    assert off_out == pytest.approx(LANE_WIDTH_M / 2, abs=1e-6)


def test_route_turns_smoothly_and_slows_in_the_corner():
    world = _corner_world()
    assert successors(world, 0) == [1]
    path = route_path(world, random_route(world, np.random.default_rng(0), 150.0, start_edge=0))
    assert path.edges == (0, 1)
    _, heading = path.at(path.arc)
    assert np.abs(np.diff(heading)).max() < math.radians(8)  # no kinks at the junction
    log = drive(path, duration_s=20.0, hz=2.0, start_s=0.0, speed_factor=1.0)
    assert len(log.poses) == 40 and np.allclose(np.diff(log.times), 0.5)
    speeds = np.diff(log.s) * 2.0
    assert speeds.max() <= 10.0 + 1e-6 and speeds.min() < 8.0  # limit respected, slower through the curve
    assert log.poses[-1].yaw == pytest.approx(math.pi / 2, abs=0.05)


def test_pose_noise_only_in_recorded_poses():
    path = route_path(_corner_world(), [0])
    error = PoseError(jitter_m=0.2, jitter_deg=0.5)
    log = drive(path, duration_s=3.0, rng=np.random.default_rng(1), pose_error=error)
    assert all(abs(p.y + 1.75) < 1e-9 for p in log.poses)
    assert any(abs(p.y + 1.75) > 1e-3 for p in log.recorded)


def test_traffic_never_in_the_ego_lane_on_ego_edges():
    world = straight_road()
    rng = np.random.default_rng(2)
    east = next(k for k, e in enumerate(world.edges) if e.start == "west")
    ego = route_path(world, [east], 0)
    log = drive(ego, duration_s=5.0, start_s=10.0)
    traffic = make_traffic(world, rng, ego, 0, log, moving=10, parked=0)
    for t, pose in zip(log.times, log.poses, strict=True):
        for v in traffic(t):
            assert math.hypot(v.x - pose.x, v.y - pose.y) > 2.5


def test_schedule_is_chronological_and_weather_matches_time_of_day():
    sched = traversal_schedule(["a", "b", "c"], 4, np.random.default_rng(3), days=10)
    assert len(sched) == 12
    assert [t.start_time for t in sched] == sorted(t.start_time for t in sched)
    for tr in sched:
        hour = (tr.start_time % 86400) / 3600
        assert (hour >= 20 or hour < 5) if tr.weather.startswith("night") else 7 <= hour < 18
    for area in "abc":
        assert [t.index for t in sched if t.area == area] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="unknown weather"):
        traversal_schedule(["a"], 1, np.random.default_rng(0), weather_mix={"snow": 1.0})
