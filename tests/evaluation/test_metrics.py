"""The IoU that makes every headline number, against examples computed by hand."""

import math

import numpy as np
import pytest

from nmp.evaluation import ChangedCellsAccumulator, IoUAccumulator


def _masks(divider, crossing, boundary) -> np.ndarray:
    return np.array([divider, crossing, boundary], dtype=bool)


def test_iou_per_class_by_hand() -> None:
    acc = IoUAccumulator()
    pred = _masks([[1, 1, 0, 0]], [[1, 0, 0, 0]], [[0, 0, 0, 0]])
    gt = _masks([[1, 0, 1, 0]], [[1, 0, 0, 0]], [[0, 0, 1, 1]])
    acc.add(pred, gt)
    iou = acc.iou()
    # divider: ∩ = 1 (cell 0), ∪ = 3 (cells 0, 1, 2); crossing: 1 / 1; boundary: 0 / 2
    assert iou == pytest.approx({"divider": 100 / 3, "crossing": 100.0, "boundary": 0.0})
    assert acc.miou() == pytest.approx((100 / 3 + 100 + 0) / 3)
    assert acc.summary()["frames"] == 1


def test_intersections_and_unions_are_summed_over_frames_not_averaged() -> None:
    acc = IoUAccumulator()
    empty = [[0, 0, 0, 0]]
    # frame 1: divider 1/1; frame 2: divider 0/3 → summed 1/4 = 25 % (a per-frame mean would say 50 %)
    acc.add(_masks([[1, 0, 0, 0]], empty, empty), _masks([[1, 0, 0, 0]], empty, empty))
    acc.add(_masks([[0, 1, 1, 0]], empty, empty), _masks([[0, 0, 0, 1]], empty, empty))
    assert acc.iou()["divider"] == pytest.approx(25.0)


def test_a_class_absent_from_gt() -> None:
    """A class with no GT cell in the set has no IoU and is left out of mIoU, predicted or not."""
    acc = IoUAccumulator()
    gt = _masks([[1, 1, 0, 0]], [[0, 0, 0, 0]], [[0, 0, 1, 0]])
    acc.add(_masks([[1, 1, 0, 0]], [[0, 0, 0, 0]], [[0, 0, 1, 0]]), gt)
    assert math.isnan(acc.iou()["crossing"])
    assert acc.miou() == pytest.approx(100.0)  # the mean of divider and boundary only
    assert acc.summary()["false_positives_crossing"] == 0
    acc.add(_masks([[0, 0, 0, 0]], [[1, 0, 0, 0]], [[0, 0, 0, 0]]), _masks([[0] * 4], [[0] * 4], [[0] * 4]))
    assert math.isnan(acc.iou()["crossing"])  # still absent from GT: one false-positive cell does not add a class
    assert acc.miou() == pytest.approx(100.0)
    assert acc.false_positives() == {"crossing": 1}  # reported beside, where IoU cannot count it
    assert "false_positives_divider" not in acc.summary()


def test_methods_on_one_set_are_averaged_over_the_same_classes() -> None:
    """The class set follows the GT only: a method that predicts an absent class is not scored on more classes."""
    gt = _masks([[1, 1, 0, 0]], [[0, 0, 0, 0]], [[0, 0, 1, 1]])
    quiet, noisy = IoUAccumulator(), IoUAccumulator()
    quiet.add(_masks([[1, 0, 0, 0]], [[0, 0, 0, 0]], [[0, 0, 1, 1]]), gt)
    noisy.add(_masks([[1, 0, 0, 0]], [[0, 0, 0, 1]], [[0, 0, 1, 1]]), gt)
    assert quiet.miou() == pytest.approx((50 + 100) / 2) == noisy.miou()
    assert (quiet.false_positives(), noisy.false_positives()) == ({"crossing": 0}, {"crossing": 1})


def test_shape_mismatch_is_refused() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        IoUAccumulator().add(np.zeros((3, 2, 2), bool), np.zeros((3, 2, 3), bool))


def test_changed_cells_count_only_inside_the_mask():
    gt = np.zeros((3, 4, 4), dtype=bool)
    gt[2, 0, :] = True  # the new boundary: row 0
    changed = np.zeros_like(gt)
    changed[2, 0, :] = True
    pred = np.zeros_like(gt)
    pred[2, 0, :2] = True  # half the new boundary seen
    pred[0] = True  # dividers everywhere: outside the changed cells, so they do not count
    acc = ChangedCellsAccumulator()
    assert acc.add(pred, gt, changed) and not acc.add(pred, gt, np.zeros_like(gt))
    s = acc.summary()
    assert s["iou_boundary"] == 50.0 and np.isnan(s["iou_divider"]) and s["miou"] == 50.0
    assert s["agreement"] == 50.0 and s["cells"] == 4 and s["frames"] == 1


def test_agreement_counts_removed_cells_predicted_empty() -> None:
    """A crossing removed: its changed cells hold no GT.  Predicting nothing there agrees with the new road;
    still predicting the old crossing does not.  Half the changed cells still predicted: agreement 50 %."""
    gt = np.zeros((3, 4, 4), dtype=bool)  # the crossing is gone
    changed = np.zeros_like(gt)
    changed[1, 1:3, :] = True  # where it was: 8 cells
    pred = np.zeros_like(gt)
    pred[1, 1, :] = True  # the old crossing still seen on 4 of them, the other 4 predicted empty
    acc = ChangedCellsAccumulator()
    assert acc.add(pred, gt, changed)
    s = acc.summary()
    assert s["cells"] == 8 and s["agreement"] == 50.0
    assert np.isnan(s["iou_crossing"]) and s["false_positives_crossing"] == 4  # IoU cannot score it
