"""GT rasters at known poses land where hand-computed geometry says (±1 px)."""

import math

import numpy as np
import pytest

from nmp.contract.geometry import Pose
from nmp.maps.gt import GT_BEV, GT_RANGES, GtRasterizer, rasterize_gt
from nmp.maps.world import Line, World

R = 0.15  # GT resolution; row u centre is at ego y = -15 + (u + 0.5)·R, column v at ego x = -30 + (v + 0.5)·R


def _row(y_ego: float) -> float:
    return (y_ego + 15.0) / R - 0.5


def _col(x_ego: float) -> float:
    return (x_ego + 30.0) / R - 0.5


def test_shape_and_dtype():
    gt = rasterize_gt(World("w"), Pose(0, 0, 0))
    assert gt.shape == (3, 200, 400) and gt.dtype == bool and not gt.any()
    for bev in GT_RANGES.values():
        assert rasterize_gt(World("w"), Pose(0, 0, 0), bev).shape == (3, *bev.shape)


def test_divider_row_at_axis_aligned_pose():
    # Divider along map x at y = 2; the car at (10, 0) facing east sees it 2 m to its left.
    world = World("w", dividers=[Line(np.array([[-100.0, 2.0], [100.0, 2.0]]))])
    gt = rasterize_gt(world, Pose(10.0, 0.0, 0.0))
    rows = np.flatnonzero(gt[0][:, 200])
    assert len(rows) == 5  # 5 px thick
    assert abs(rows.mean() - _row(2.0)) <= 1.0
    assert gt[0].any(axis=0).all()  # spans the whole 60 m
    assert not gt[1].any() and not gt[2].any()


def test_divider_under_rotated_pose():
    # The car at (3, -4) facing north (yaw 90°); a divider along map y at x = 5 is 2 m to its right.
    world = World("w", boundaries=[Line(np.array([[5.0, -200.0], [5.0, 200.0]]))])
    gt = rasterize_gt(world, Pose(3.0, -4.0, math.pi / 2))
    rows = np.flatnonzero(gt[2][:, 123])
    assert abs(rows.mean() - _row(-2.0)) <= 1.0 and len(rows) == 5


def test_crossing_polygon_at_yawed_pose():
    yaw = math.radians(30)
    pose = Pose(-50.0, 20.0, yaw)
    # A 4 m × 10 m crossing whose corners are, in the ego frame, x ∈ [8, 12], y ∈ [-5, 5].
    ego = np.array([[8.0, -5.0], [12.0, -5.0], [12.0, 5.0], [8.0, 5.0]])
    world = World("w", crossings=[pose.ego_to_global(ego)])
    gt = GtRasterizer(world)(pose, GT_BEV)
    ii, jj = np.nonzero(gt[1])
    assert abs(ii.min() - _row(-5.0)) <= 1 and abs(ii.max() - _row(5.0)) <= 1
    assert abs(jj.min() - _col(8.0)) <= 1 and abs(jj.max() - _col(12.0)) <= 1
    # Filled: the inside is set, at ~(row, col) of ego (10, 0).
    assert gt[1, round(_row(0.0)), round(_col(10.0))]
    outline = GtRasterizer(world, crossing_style="outline")(pose, GT_BEV)
    assert not outline[1, round(_row(0.0)), round(_col(10.0))] and outline[1, round(_row(-5.0)), round(_col(10.0))]


def test_bad_crossing_style():
    with pytest.raises(ValueError, match="crossing_style"):
        GtRasterizer(World("w"), crossing_style="dots")
