import math

import numpy as np
import pytest
from pydantic import ValidationError

from nmp.contract.geometry import Pose
from nmp.sim.localization import PoseError, perturb_poses, traversal_rng


def _straight(n: int = 200, hz: float = 2.0) -> tuple[list[Pose], np.ndarray]:
    times = np.arange(n) / hz
    return [Pose(float(t) * 10, 0.0, 0.0) for t in times], times


def test_exact_error_returns_the_true_poses():
    poses, times = _straight()
    assert perturb_poses(poses, times, PoseError(), np.random.default_rng(0)) == poses
    assert PoseError().exact and PoseError().label == "exact"


def test_offset_is_shared_by_a_traversal_and_differs_between_traversals():
    poses, times = _straight(50)
    error = PoseError(offset_m=1.0, offset_deg=1.0)
    believed = perturb_poses(poses, times, error, traversal_rng(0, "a-t00"))
    dx = np.array([b.x - p.x for b, p in zip(believed, poses)])
    assert np.ptp(dx) < 1e-12 and abs(dx[0]) > 0  # one offset for the whole drive, no jitter
    other = perturb_poses(poses, times, error, traversal_rng(0, "a-t01"))
    assert other[0].x - poses[0].x != pytest.approx(dx[0])
    again = perturb_poses(poses, times, error, traversal_rng(0, "a-t00"))
    assert [(p.x, p.y, p.yaw) for p in again] == [
        (p.x, p.y, p.yaw) for p in believed
    ]  # reproducible from (seed, traversal)


def test_drift_grows_like_a_random_walk():
    error = PoseError(drift_m=0.1)
    poses, times = _straight(401, hz=4.0)  # 100 s
    ends, mids = [], []
    for k in range(300):
        b = perturb_poses(poses, times, error, np.random.default_rng(k))
        ends.append(b[-1].y - poses[-1].y)
        mids.append(b[100].y - poses[100].y)
    # σ after t seconds is drift·√t: 1.0 m after 100 s, 0.5 m after 25 s
    assert np.std(ends) == pytest.approx(1.0, rel=0.15)
    assert np.std(mids) == pytest.approx(0.5, rel=0.15)


def test_level_family_and_validation():
    e = PoseError.level(0.5, 0.5)
    assert (e.offset_m, e.offset_deg, e.drift_m, e.jitter_deg) == (0.5, 0.5, 0.025, 0.025)
    assert e.label == "0.5 m / 0.5°"
    yaw = [b.yaw for b in perturb_poses(*_straight(20), e, np.random.default_rng(3))]
    assert max(abs(y) for y in yaw) < math.radians(5)
    with pytest.raises(ValidationError):
        PoseError(offset_m=-1)
