"""sim.polyline: the one set of polyline helpers the road builders and the driver share."""

from __future__ import annotations

import numpy as np
import pytest

from nmp.maps.polyline import arc_lengths, cut, offset, point_at, points_at, resample

L_BEND = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # east, then a left turn to the north


def test_arc_lengths_and_points_at():
    assert arc_lengths(L_BEND).tolist() == [0.0, 10.0, 20.0]
    assert points_at(L_BEND, np.array([-1.0, 5.0, 15.0, 99.0])).tolist() == [[0, 0], [5, 0], [10, 5], [10, 10]]
    p, t = point_at(L_BEND, 15.0)
    assert p.tolist() == [10.0, 5.0] and t.tolist() == [0.0, 1.0]


def test_cut_keeps_the_inner_vertices_and_interpolates_the_ends():
    assert cut(L_BEND, 5.0, 12.0).tolist() == [[5, 0], [10, 0], [10, 2]]


@pytest.mark.parametrize("d", [1.5, -2.0])
def test_offset_is_to_the_left_for_positive_distances(d):
    straight = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])  # heading east: left is +y
    np.testing.assert_allclose(offset(straight, d), straight + [0.0, d])


def test_mitre_keeps_the_offset_line_parallel_at_a_bend():
    left = offset(L_BEND, 1.0, mitre=True)
    # At the corner the mitred vertex is 1 m from both legs (x = 9 and y = 1), not 1 m from the corner.
    np.testing.assert_allclose(left[1], [9.0, 1.0])
    plain = offset(L_BEND, 1.0)
    assert np.linalg.norm(plain[1] - L_BEND[1]) == pytest.approx(1.0)


def test_resample_spacing_and_values():
    pts, v = resample(np.array([[0.0, 0.0], [0.0, 0.0], [10.0, 0.0]]), np.array([0.0, 0.0, 10.0]), 2.5)
    assert np.diff(pts[:, 0]).tolist() == [2.5] * 4 and v.tolist() == pts[:, 0].tolist()
