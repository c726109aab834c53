"""The scoring of the exported global map (``benchmarks/global_map.py``): the observed region, the GT cut to it, AP.

The benchmark matches the exported vectors against the world's elements cut to the cells the fleet observed.
A decoding that is the GT itself must score ~100 AP, one whose lines lie 2 m off 0, GT outside the observed
cells must not count as missed, and a WGS84 export must come back to the map frame it was written from.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from nmp.contract.geometry import BevSpec, Pose
from nmp.evaluation.vector_ap import VectorAPAccumulator
from nmp.evaluation.vectors import vectorize
from nmp.maps.gt import GtRasterizer
from nmp.maps.vector_gt import VectorGt
from nmp.maps.vectors import MapElement
from nmp.maps.world import GeoReference, Line, World

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def global_map():
    spec = importlib.util.spec_from_file_location("global_map", REPO / "benchmarks" / "global_map.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BEV = BevSpec((-20.0, 20.0), (-20.0, 20.0), 0.15)


def _world(shift_m: float = 0.0) -> World:
    """Two straight dividers and a crossing inside a 40 m tile centred on the origin, moved across by ``shift_m``."""
    return World(
        "test-world",
        dividers=[
            Line(np.array([[-18.0, -4.0 + shift_m], [18.0, -4.0 + shift_m]])),
            Line(np.array([[-18.0, 6.0 + shift_m], [18.0, 6.0 + shift_m]])),
        ],
        crossings=[np.array([[2.0, -10.0], [6.0, -10.0], [6.0, 10.0], [2.0, 10.0]]) + [1.5 * shift_m, 0.0]],
    )


def test_the_observed_region_is_the_seen_cells(global_map) -> None:
    seen = np.zeros(BEV.shape, dtype=bool)
    seen[10:50, 20:30] = True
    seen[100:101, 0:5] = True
    region = global_map.observed_region(seen, BEV)
    assert region.area == pytest.approx(seen.sum() * 0.15**2)
    # row r spans y from y0 + r·res, column c x from x0 + c·res (cell centres as vectorize has them)
    x0, y0, x1, y1 = global_map.observed_region(seen[:60], BevSpec((-20.0, 20.0), (-20.0, -11.0), 0.15)).bounds
    assert (x0, y0, x1, y1) == pytest.approx(
        (-20.0 + 20 * 0.15, -20.0 + 10 * 0.15, -20.0 + 30 * 0.15, -20.0 + 50 * 0.15)
    )


def test_clipping_keeps_the_inside_pieces_as_instances(global_map) -> None:
    region = Polygon([(0, 0), (10, 0), (10, 10), (0, 10)])
    elements = [
        MapElement("divider", LineString([(-5, 5), (15, 5)])),  # crosses: one 10 m piece
        MapElement("boundary", LineString([(20, 0), (30, 0)])),  # outside: gone
        MapElement("boundary", LineString([(9.5, -5), (9.5, 0.5)])),  # 0.5 m inside: noise, gone
        MapElement("crossing", Polygon([(5, 5), (20, 5), (20, 8), (5, 8)])),  # cut to 5 × 3 m
    ]
    clipped = global_map.clip_elements(elements, region)
    assert [e.label for e in clipped] == ["divider", "crossing"]
    assert clipped[0].geometry.length == pytest.approx(10.0)
    assert clipped[1].geometry.area == pytest.approx(15.0)


def _tile_ap(global_map, decoded_world: World, true_world: World, seen: np.ndarray) -> VectorAPAccumulator:
    """What score_export does for one tile: the decoding (here a world's GT raster) against the true world."""
    centre = Pose(0.0, 0.0, 0.0)
    probs = GtRasterizer(decoded_world)(centre, BEV).astype(np.float32)
    acc = VectorAPAccumulator()
    predicted = vectorize(np.where(seen, probs, 0.0), BEV, threshold=0.5)
    acc.add(
        predicted, global_map.clip_elements(VectorGt(true_world)(centre, BEV), global_map.observed_region(seen, BEV))
    )
    return acc


def test_a_perfect_tile_scores_100_and_a_shifted_one_0(global_map) -> None:
    seen = np.ones(BEV.shape, dtype=bool)
    assert _tile_ap(global_map, _world(), _world(), seen).mean_ap() > 95.0
    assert _tile_ap(global_map, _world(shift_m=2.0), _world(), seen).mean_ap() == pytest.approx(0.0)


def test_gt_the_fleet_never_observed_is_not_missed(global_map) -> None:
    """Only the south half observed: the north divider is no GT instance there, so recall stays whole."""
    seen = np.zeros(BEV.shape, dtype=bool)
    seen[: BEV.shape[0] // 2] = True  # rows are y ascending: y < 0
    acc = _tile_ap(global_map, _world(), _world(), seen)
    summary = acc.summary()
    assert summary["gt_divider"] == 1
    assert summary["ap_divider"] > 95.0
    # without the cut, the unobserved divider would be a GT instance nobody could have found
    assert VectorAPAccumulator().thresholds == (0.5, 1.0, 1.5)
    uncut = VectorAPAccumulator()
    probs = GtRasterizer(_world())(Pose(0.0, 0.0, 0.0), BEV).astype(np.float32)
    uncut.add(vectorize(np.where(seen, probs, 0.0), BEV), VectorGt(_world())(Pose(0.0, 0.0, 0.0), BEV))
    assert uncut.summary()["gt_divider"] == 2
    assert uncut.summary()["ap_divider"] < 60.0


def test_a_wgs84_export_comes_back_to_the_map_frame(global_map, tmp_path) -> None:
    georef = GeoReference("+proj=utm +zone=33 +ellps=WGS84 +units=m +no_defs", (385000.0, 5818000.0))
    line = np.array([[10.0, 20.0], [60.0, 25.0]])
    lonlat = georef.to_lonlat(line)
    doc = {
        "type": "FeatureCollection",
        "reference_frame": "WGS84",
        "georef": {"proj": georef.proj, "origin_m": list(georef.origin_m)},
        "features": [
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": lonlat.tolist()},
                "properties": {"class": "divider", "score": 0.9},
            }
        ],
    }
    (tmp_path / "map.geojson").write_text(json.dumps(doc))
    (back,) = global_map.exported_elements(tmp_path)
    assert back.label == "divider" and back.score == pytest.approx(0.9)
    np.testing.assert_allclose(back.points, line, atol=1e-3)


def test_windows_score_a_road_line_as_the_per_frame_tables_do(global_map) -> None:
    """A 100 m line exported in two pieces with a 6 m gap: a miss as one whole-map instance, found per window."""
    truth = [MapElement("divider", LineString([(0, 5), (100, 5)]))]
    predicted = [
        MapElement("divider", LineString([(0, 5), (57, 5)])),
        MapElement("divider", LineString([(63, 5), (100, 5)])),
    ]
    observed = Polygon([(0, 0), (100, 0), (100, 10), (0, 10)])
    whole, windowed = VectorAPAccumulator(), VectorAPAccumulator()
    whole.add(predicted, truth)
    global_map.add_windows(windowed, predicted, truth, observed, (60.0, 30.0))
    assert [w.bounds for w in global_map.windows(observed, (60.0, 30.0))] == [(0, 0, 60, 30), (60, 0, 120, 30)]
    assert whole.summary()["ap_divider"] == pytest.approx(0.0)
    assert windowed.summary()["gt_divider"] == 2
    assert windowed.summary()["ap_divider"] == pytest.approx(100.0)  # each window's piece is found, 3 m short
