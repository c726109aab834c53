"""Raster → vectors, vector GT from a world, GeoJSON in the map frame, and the round trip through the raster GT."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from nmp.contract.geometry import BevSpec, Pose
from nmp.contract.scene import load_scene
from nmp.evaluation.vector_ap import VectorAPAccumulator
from nmp.evaluation.vectors import vectorize
from nmp.maps.gt import GT_BEV, GtRasterizer, rasterize_gt
from nmp.maps.vector_gt import VectorGt, vector_gt
from nmp.maps.vectors import MapElement, VectorFormatError, from_geojson, to_geojson
from nmp.maps.world import Line, World

EXAMPLE = Path(__file__).parents[2] / "examples" / "straight-road"
BEV = BevSpec((-10.0, 10.0), (-5.0, 5.0), 0.1)  # 100 rows (ego y) × 200 columns (ego x)


def _empty() -> np.ndarray:
    return np.zeros((3, *BEV.shape), dtype=bool)


def _row(y: float) -> int:
    """The row of the cell that holds ego ``y`` (its centre is ``y`` + ½ cell for ``y`` on a cell edge)."""
    return math.floor((y - BEV.y_range[0]) / BEV.resolution_m + 1e-6)


def _col(x: float) -> int:
    return math.floor((x - BEV.x_range[0]) / BEV.resolution_m + 1e-6)


def test_a_stroke_becomes_one_polyline_at_its_centre_in_ego_metres() -> None:
    masks = _empty()
    masks[0, _row(2.0) - 2 : _row(2.0) + 3, _col(-8.0) : _col(6.0) + 1] = True  # 5 cells thick, along x at y = 2
    (el,) = vectorize(masks, BEV)
    assert el.label == "divider" and el.score == 1.0
    xy = np.asarray(el.geometry.coords)
    assert len(xy) == 2  # a straight stroke simplifies to its two ends
    assert np.allclose(xy[:, 1], 2.0, atol=0.06)  # rows are ego y: the line is at y = 2, not x = 2
    assert min(xy[:, 0]) == pytest.approx(-8.0, abs=0.3) and max(xy[:, 0]) == pytest.approx(6.0, abs=0.3)


def test_an_l_shaped_boundary_is_one_line_without_thinning_spurs() -> None:
    masks = _empty()
    masks[2, _row(-3.0) - 2 : _row(-3.0) + 3, _col(-8.0) : _col(0.0) + 3] = True
    masks[2, _row(-3.0) - 2 : _row(4.0), _col(0.0) - 2 : _col(0.0) + 3] = True
    (el,) = vectorize(masks, BEV)
    assert el.label == "boundary" and el.geometry.length == pytest.approx(8.0 + 7.0, abs=0.8)
    assert 3 <= len(el.geometry.coords) <= 4  # the corner survives simplification


def test_a_t_junction_splits_into_three_lines_and_short_blobs_are_dropped() -> None:
    masks = _empty()
    masks[0, _row(0.0) - 2 : _row(0.0) + 3, _col(-8.0) : _col(8.0)] = True
    masks[0, _row(0.0) : _row(4.0), _col(0.0) - 2 : _col(0.0) + 3] = True
    masks[0, _row(-4.0) - 1 : _row(-4.0) + 2, _col(5.0) : _col(5.0) + 5] = True  # 0.5 m speck: noise
    lengths = sorted(el.geometry.length for el in vectorize(masks, BEV))
    assert len(lengths) == 3 and lengths == pytest.approx([4.0, 8.0, 8.0], abs=0.6)


def test_a_filled_crossing_becomes_its_polygon() -> None:
    masks = _empty()
    masks[1, _row(-2.0) : _row(3.0), _col(1.0) : _col(5.0)] = True  # the cells of x ∈ [1, 5), y ∈ [−2, 3)
    (el,) = vectorize(masks, BEV)
    assert el.label == "crossing" and isinstance(el.geometry, Polygon)
    assert el.geometry.bounds == pytest.approx((1.0, -2.0, 5.0, 3.0), abs=1e-6)  # along the cells' edges
    truth = Polygon([(1, -2), (5, -2), (5, 3), (1, 3)])
    assert el.geometry.hausdorff_distance(truth) <= BEV.resolution_m  # the simplification's tolerance
    # Marching squares cuts each corner by half a cell (4 × 0.00125 m²); the simplification must not move edges.
    assert el.geometry.area == pytest.approx(4.0 * 5.0 - 4 * 0.5 * 0.05**2, abs=1e-6)


def test_probabilities_give_the_mask_by_threshold_and_the_score_by_their_mean() -> None:
    prob = np.zeros((3, *BEV.shape), dtype=np.float32)
    prob[0, _row(0.0) - 2 : _row(0.0) + 3, _col(-8.0) : _col(8.0)] = 0.8
    prob[0, _row(0.0), _col(-8.0) : _col(8.0)] = 0.7  # the skeleton runs along the middle row
    prob[1, _row(3.0) : _row(4.5), _col(0.0) : _col(3.0)] = 0.4  # below the threshold: nothing
    (el,) = vectorize(prob, BEV)
    assert el.label == "divider" and el.score == pytest.approx(0.7, abs=0.01)
    assert [e.label for e in vectorize(prob, BEV, threshold=0.3)] == ["divider", "crossing"]


def test_bad_rasters_are_refused() -> None:
    with pytest.raises(ValueError, match="masks must be"):
        vectorize(np.zeros((3, 10, 10), dtype=bool), BEV)
    bad = np.zeros((3, *BEV.shape), dtype=np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        vectorize(bad, BEV)
    assert vectorize(_empty(), BEV) == []


def test_elements_check_their_class_and_geometry() -> None:
    with pytest.raises(ValueError, match="label"):
        MapElement("lane", LineString([(0, 0), (1, 0)]))
    with pytest.raises(ValueError, match="Polygon"):
        MapElement("crossing", LineString([(0, 0), (1, 0)]))
    with pytest.raises(ValueError, match="score"):
        MapElement("divider", LineString([(0, 0), (1, 0)]), math.nan)


def test_geojson_is_in_the_map_frame_and_reads_back() -> None:
    pose = Pose(100.0, -50.0, math.radians(90))  # facing north: ego x is map y
    els = [
        MapElement("divider", LineString([(0.0, 0.0), (10.0, 0.0)]), 0.75),
        MapElement("crossing", Polygon([(5, -2), (9, -2), (9, 2), (5, 2)]), 0.5),
    ]
    doc = json.loads(json.dumps(to_geojson(els, pose, scene_id="s", frame=3, timestamp=1.5)))
    assert doc["type"] == "FeatureCollection" and doc["reference_frame"] == "map" and doc["scene_id"] == "s"
    assert doc["frame"] == 3 and doc["pose"]["x"] == 100.0
    line, crossing = doc["features"]
    assert line["geometry"]["type"] == "LineString"
    assert np.allclose(line["geometry"]["coordinates"], [[100.0, -50.0], [100.0, -40.0]])
    assert line["properties"] == {"class": "divider", "score": 0.75, "scene_id": "s", "frame": 3, "timestamp": 1.5}
    assert crossing["geometry"]["type"] == "Polygon" and crossing["properties"]["class"] == "crossing"
    back = from_geojson(doc, pose)  # into the ego frame again
    assert [e.label for e in back] == ["divider", "crossing"] and back[0].score == 0.75
    assert back[0].geometry.equals_exact(els[0].geometry, 1e-6)
    assert back[1].geometry.symmetric_difference(els[1].geometry).area < 1e-4
    assert from_geojson(doc)[0].geometry.equals_exact(LineString([(100, -50), (100, -40)]), 1e-6)  # map frame


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ([], "FeatureCollection"),
        ({"type": "FeatureCollection"}, "features"),
        ({"type": "FeatureCollection", "features": [{"type": "Point"}]}, "not a Feature"),
        ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"class": "x"}}]}, "class"),
        (
            {
                "type": "FeatureCollection",
                "features": [{"type": "Feature", "properties": {"class": "divider"}, "geometry": {"type": "Blob"}}],
            },
            "geometry",
        ),
        (
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"class": "crossing"},
                        "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]},
                    }
                ],
            },
            "Polygon",
        ),
        (
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"class": "divider", "score": "high"},
                        "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]},
                    }
                ],
            },
            "score",
        ),
    ],
)
def test_hostile_geojson_is_refused_with_the_feature_named(doc, message) -> None:
    with pytest.raises(VectorFormatError, match=message):
        from_geojson(doc)


def test_vector_gt_clips_to_the_footprint_in_the_ego_frame() -> None:
    world = World(
        "w",
        dividers=[Line(np.array([[-100.0, 2.0], [100.0, 2.0]]))],  # through the whole footprint
        boundaries=[
            Line(np.array([[5.0, -20.0], [5.0, 20.0]])),  # crosses it
            Line(np.array([[0.0, 40.0], [10.0, 40.0]])),  # far outside
        ],
        crossings=[np.array([[17.0, -3.0], [23.0, -3.0], [23.0, 3.0], [17.0, 3.0]])],  # half inside
    )
    els = vector_gt(world, Pose(10.0, 0.0, 0.0), BEV)
    by = {e.label: e for e in els}
    assert sorted(e.label for e in els) == ["boundary", "crossing", "divider"]
    margin = 5 * BEV.resolution_m / 2  # half the raster GT's stroke
    assert np.allclose(by["divider"].geometry.coords, [(-10 - margin, 2.0), (10 + margin, 2.0)])
    assert np.allclose(by["boundary"].geometry.coords, [(-5.0, -5 - margin), (-5.0, 5 + margin)])
    assert by["crossing"].geometry.bounds == pytest.approx((7.0, -3.0, 10.0, 3.0))  # cut at the exact edge


def test_road_works_are_boundaries_as_in_the_raster_gt() -> None:
    cones = Line(np.array([[-5.0, -1.0], [5.0, -1.0]]))
    world = World("w", works=[cones])
    (el,) = vector_gt(world, Pose(0.0, 0.0, 0.0), BEV)
    assert el.label == "boundary" and el.geometry.length == pytest.approx(10.0)
    assert rasterize_gt(world, Pose(0.0, 0.0, 0.0), BEV)[2].any()  # the raster GT agrees


def test_vector_gt_gives_one_instance_per_piece_inside() -> None:
    # A U-turning curb that leaves the footprint and comes back: two instances.
    u = np.array([[-5.0, 1.0], [20.0, 1.0], [20.0, -1.0], [-5.0, -1.0]])
    els = vector_gt(World("w", boundaries=[Line(u)]), Pose(0.0, 0.0, 0.0), BEV)
    assert len(els) == 2 and all(e.label == "boundary" for e in els)
    assert sorted(e.geometry.length for e in els) == pytest.approx([15.0 + 0.25, 15.0 + 0.25])


def _ap_of_the_raster_gt(world: World, poses: list[Pose]) -> VectorAPAccumulator:
    raster, vectors = GtRasterizer(world), VectorGt(world)
    acc = VectorAPAccumulator()
    for pose in poses:
        acc.add(vectorize(raster(pose, GT_BEV), GT_BEV), vectors(pose, GT_BEV))
    return acc


def test_the_raster_gt_vectorises_back_to_the_worlds_vectors() -> None:
    """Round trip on the example: rasterise the world (sim.gt), vectorise it, and match the world's own vectors."""
    world = World.load(EXAMPLE / "world.json")
    acc = _ap_of_the_raster_gt(world, [f.pose() for f in load_scene(EXAMPLE / "scene.json").scene.frames])
    s = acc.summary()
    assert s["gt_crossing"] > 0 and s["gt_divider"] > 0 and s["gt_boundary"] > 0
    for name in ("divider", "crossing", "boundary"):
        assert s[f"ap_{name}@0.5"] > 99.0, s
        assert s[f"pred_{name}"] == s[f"gt_{name}"]  # no split or spurious instances


def test_the_round_trip_through_a_city_with_junctions() -> None:
    """Junctions and curb corners: the skeleton branches there, and the merge and spur pruning must not split lines.

    Measured: boundary and crossing AP 100; divider AP 97.5, the misses being 1–1.6 m stubs at the
    footprint's edge whose raster skeleton is under the 1 m noise filter.  Without the spur pruning
    or either diagonal rule of the skeleton graph, boundary AP drops to 93–94.
    """
    from nmp.sim.procedural import generate_city

    world = generate_city(1, layout="irregular", blocks=(3, 3))
    poses = []
    for edge in world.edges[:40]:
        c = edge.centerline
        k = len(c) // 2
        d = c[k] - c[k - 1]
        poses.append(Pose(float(c[k, 0]), float(c[k, 1]), math.atan2(d[1], d[0])))
    s = _ap_of_the_raster_gt(world, poses).summary()
    assert s["gt_crossing"] > 0 and s["gt_boundary"] > 0, s
    assert s["ap_boundary@0.5"] > 99.0 and s["ap_crossing@0.5"] > 99.0 and s["ap_divider@0.5"] > 95.0, s
