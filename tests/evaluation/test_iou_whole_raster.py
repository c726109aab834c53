"""IoU counts every cell of the 60 m × 30 m GT raster, the far front and back (|x| > 15 m) as much as the middle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmp.contract.geometry import Pose
from nmp.contract.scene import CLASSES
from nmp.evaluation import IoUAccumulator
from nmp.maps.gt import GT_BEV, rasterize_gt
from nmp.sim.example import straight_road


def _far_columns(width: int) -> np.ndarray:
    """Columns whose centre is more than 15 m ahead or behind, from the raster's 60 m extent along x."""
    x = -30.0 + (np.arange(width) + 0.5) * (60.0 / width)
    return np.abs(x) > 15.0


def test_the_raster_is_60_by_30_m() -> None:
    assert GT_BEV.shape == (200, 400) and GT_BEV.resolution_m == pytest.approx(0.15)


def test_errors_only_far_ahead_or_behind_lower_the_iou() -> None:
    """Real GT of the example road seen along it; the prediction drops every cell at |x| > 15 m."""
    gt = rasterize_gt(straight_road(), Pose(0.0, 0.0, math.radians(10.0)), GT_BEV)
    far = _far_columns(gt.shape[-1])
    pred = gt.copy()
    pred[..., far] = False
    acc = IoUAccumulator()
    acc.add(pred, gt)
    iou = acc.iou()
    for k, name in enumerate(CLASSES):
        total = int(gt[k].sum())
        if total == 0:
            assert math.isnan(iou[name])
            continue
        near = int(gt[k][:, ~far].sum())
        assert iou[name] == pytest.approx(100.0 * near / total), name
    # The road runs the length of the raster: dividers and boundaries do reach past 15 m ahead and behind.
    assert iou["divider"] < 75.0 and iou["boundary"] < 75.0


def test_correct_only_far_ahead_or_behind_scores_above_zero() -> None:
    """Everything predicted wrong in the middle 30 m, right in the far 15 m at each end: IoU = 50 %."""
    gt = np.ones((len(CLASSES), *GT_BEV.shape), dtype=bool)
    pred = np.zeros_like(gt)
    pred[..., _far_columns(gt.shape[-1])] = True
    acc = IoUAccumulator()
    acc.add(pred, gt)
    assert acc.iou() == dict.fromkeys(CLASSES, 50.0)
    assert acc.miou() == 50.0
