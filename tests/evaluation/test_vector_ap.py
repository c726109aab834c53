"""Chamfer-distance AP on hand-made instances whose AP is known."""

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from nmp.evaluation.vector_ap import VectorAPAccumulator, average_precision, chamfer_distance, sample_points
from nmp.maps.vectors import MapElement


def _line(y: float, score: float = 1.0, label: str = "divider", x0: float = -10.0, x1: float = 10.0) -> MapElement:
    return MapElement(label, LineString([(x0, y), (x1, y)]), score)


def _square(x: float, y: float, side: float = 4.0, score: float = 1.0) -> MapElement:
    return MapElement("crossing", Polygon([(x, y), (x + side, y), (x + side, y + side), (x, y + side)]), score)


def test_sampling_keeps_both_ends_at_the_spacing() -> None:
    pts = sample_points(LineString([(0, 0), (1.0, 0)]), 0.3)
    assert pts[:, 0] == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.0])
    ring = sample_points(_square(0, 0).geometry, 1.0)
    assert len(ring) == 17 and np.allclose(ring[0], ring[-1])  # 16 m of outline, closed


def test_chamfer_distance_of_parallel_segments_is_their_offset() -> None:
    a = sample_points(LineString([(0, 0), (10, 0)]), 0.1)
    assert chamfer_distance(a, a + (0.0, 0.8)) == pytest.approx(0.8)
    # Directed means differ for a short line beside a long one; the distance is their mean.
    short = sample_points(LineString([(0, 0), (1, 0)]), 0.5)
    long = sample_points(LineString([(0, 0), (3, 0)]), 0.5)
    there = 0.0  # every point of the short line lies on the long one
    back = np.mean([0, 0, 0, 0.5, 1.0, 1.5, 2.0])  # long-line points 0, .5, ..., 3 to the nearest of 0, .5, 1
    assert chamfer_distance(short, long) == pytest.approx(0.5 * (there + back))


def test_average_precision_by_hand() -> None:
    # Ranked TP, FP, TP over 2 GT: PR points (½, 1), (½, ½), (1, ⅔) → AP = ½·1 + ½·⅔.
    assert average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2) == pytest.approx(
        100 * (0.5 + 0.5 * 2 / 3)
    )
    assert average_precision(np.array([]), np.array([], dtype=bool), 3) == 0.0
    assert math.isnan(average_precision(np.array([0.5]), np.array([False]), 0))


def test_identical_instances_score_ap_100_at_every_threshold() -> None:
    gt = [_line(-3.5), _line(0.0), _line(3.5, label="boundary"), _square(5, 5)]
    acc = VectorAPAccumulator()
    acc.add(gt, gt)
    for per in acc.ap().values():
        assert per == pytest.approx({0.5: 100.0, 1.0: 100.0, 1.5: 100.0})
    assert acc.mean_ap() == pytest.approx(100.0)


def test_a_shift_of_0_8_m_matches_at_1_0_and_1_5_but_not_at_0_5() -> None:
    acc = VectorAPAccumulator()
    acc.add([_line(0.8), _line(-3.5 + 0.8)], [_line(0.0), _line(-3.5)])
    assert acc.ap()["divider"] == pytest.approx({0.5: 0.0, 1.0: 100.0, 1.5: 100.0})
    s = acc.summary()
    assert s["ap_divider@0.5"] == 0.0 and s["ap_divider"] == pytest.approx(200 / 3)
    assert math.isnan(s["ap_crossing"]) and s["map"] == pytest.approx(200 / 3)  # classes without GT left out


def test_a_spurious_instance_costs_nothing_ranked_last_and_half_ranked_first() -> None:
    gt = [_line(0.0)]
    low = VectorAPAccumulator()
    low.add([_line(0.0, score=0.9), _line(8.0, score=0.1)], gt)
    assert low.ap()["divider"][0.5] == pytest.approx(100.0)
    high = VectorAPAccumulator()
    high.add([_line(0.0, score=0.9), _line(8.0, score=0.95)], gt)
    assert high.ap()["divider"][0.5] == pytest.approx(50.0)  # FP, then TP: precision ½ at recall 1


def test_one_gt_instance_is_matched_once() -> None:
    # A duplicate of GT a (second by score) is a false positive even though it lies on a.
    gt = [_line(0.0), _line(3.5)]
    acc = VectorAPAccumulator()
    acc.add([_line(0.0, score=0.9), _line(0.05, score=0.8), _line(3.5, score=0.7)], gt)
    assert acc.ap()["divider"][0.5] == pytest.approx(100 * (0.5 + 0.5 * 2 / 3))


def test_classes_are_matched_separately() -> None:
    acc = VectorAPAccumulator()
    acc.add([_line(0.0, label="boundary"), _square(0, 0)], [_line(0.0), _square(0, 0)])
    ap = acc.ap()
    assert ap["divider"][1.5] == 0.0 and ap["crossing"][0.5] == 100.0
    assert math.isnan(ap["boundary"][0.5])  # no boundary GT: the boundary prediction has nothing to miss
    assert acc.summary()["pred_boundary"] == 1


def test_crossings_compare_their_outlines() -> None:
    acc = VectorAPAccumulator()
    acc.add([_square(0, 0, score=0.9), _square(20, 0, score=0.8)], [_square(0.2, 0.0), _square(10, 0)])
    assert acc.ap()["crossing"][0.5] == pytest.approx(50.0)  # the near one matches; the far one is 10 m off


def test_empty_frames() -> None:
    acc = VectorAPAccumulator()
    acc.add([], [])
    assert acc.frames == 1 and all(math.isnan(v) for per in acc.ap().values() for v in per.values())
    assert math.isnan(acc.mean_ap())
    acc.add([_line(0.0, score=0.5)], [_line(0.0)])
    acc.add([], [])  # a frame with nothing in it changes nothing
    assert acc.ap()["divider"][0.5] == 100.0
    acc.add([], [_line(0.0)])  # a missed instance: recall ½
    assert acc.ap()["divider"][0.5] == pytest.approx(50.0)
    acc.add([_line(0.0, score=0.9)], [])  # a frame with only a (confident) false positive
    assert acc.ap()["divider"][0.5] == pytest.approx(100 * 0.5 * 0.5)
    assert acc.frames == 5


def test_ranking_is_pooled_over_frames() -> None:
    # Frame 1: a TP at 0.6; frame 2: an FP at 0.9 and a TP at 0.3. Pooled ranking FP, TP, TP over 2 GT:
    # PR (0, 0), (½, ½), (1, ⅔) → AP = ½·⅔ + ½·⅔ (the envelope lifts the first half to ⅔).
    acc = VectorAPAccumulator()
    acc.add([_line(0.0, score=0.6)], [_line(0.0)])
    acc.add([_line(9.0, score=0.9), _line(0.0, score=0.3)], [_line(0.0)])
    assert acc.ap()["divider"][0.5] == pytest.approx(100 * 2 / 3)


def test_thresholds_are_configurable_and_validated() -> None:
    acc = VectorAPAccumulator(thresholds=(0.2, 2.0))
    acc.add([_line(0.8)], [_line(0.0)])
    assert acc.ap()["divider"] == pytest.approx({0.2: 0.0, 2.0: 100.0})
    assert "ap_divider@0.2" in acc.summary()
    with pytest.raises(ValueError):
        VectorAPAccumulator(thresholds=())
    with pytest.raises(ValueError):
        VectorAPAccumulator(spacing_m=0.0)


def test_matching_follows_score_not_list_order() -> None:
    """Two predictions on one GT line, the less confident listed first: the confident one (on the line) takes
    it and the other is the false positive, ranked last: AP 100.  Matching in list order would make the
    confident one the false positive, ranked first: AP 50."""
    acc = VectorAPAccumulator()
    acc.add([_line(0.05, score=0.5), _line(0.0, score=0.9)], [_line(0.0)])
    assert acc.ap()["divider"] == pytest.approx({0.5: 100.0, 1.0: 100.0, 1.5: 100.0})


def test_a_prediction_whose_nearest_gt_is_taken_is_a_false_positive() -> None:
    """The protocol (module docstring, docs/vectors.md step 3): a prediction goes to its nearest GT instance
    and is a false positive when that one is taken, even if another GT instance lies within the threshold.

    GT lines at y = 0 and y = 1 m; predictions at y = 0 (score 0.9) and y = 0.05 m (0.8): the second's
    nearest GT is taken by the first, so TP then FP over 2 GT: AP 50 at every threshold (falling back to
    the 0.95 m-away GT at y = 1 would make it 100 at 1.0 and 1.5 m)."""
    acc = VectorAPAccumulator()
    acc.add([_line(0.0, score=0.9), _line(0.05, score=0.8)], [_line(0.0), _line(1.0)])
    assert acc.ap()["divider"] == pytest.approx({0.5: 50.0, 1.0: 50.0, 1.5: 50.0})
