"""Procedural cities: deterministic, lanes in range, crossings at junctions, curbs around the surface."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from nmp.maps.world import World
from nmp.sim.procedural import generate_city

LAYOUTS = ["grid", "irregular"]


@pytest.fixture(scope="module", params=LAYOUTS)
def city(request: pytest.FixtureRequest) -> World:
    return generate_city(11, layout=request.param)


def _surface(world: World):
    return unary_union([Polygon(p) for p in world.road_surface])


def _node_degrees(world: World) -> dict[str, int]:
    degree: dict[str, int] = defaultdict(int)
    for e in world.edges:
        degree[e.start] += 1  # one directed edge out per street
    return degree


def _node_positions(world: World) -> dict[str, np.ndarray]:
    """A junction sits where its streets' direction-centrelines start (half a carriageway aside)."""
    starts: dict[str, list[np.ndarray]] = defaultdict(list)
    for e in world.edges:
        starts[e.start].append(e.centerline[0])
        starts[e.end].append(e.centerline[-1])
    return {n: np.mean(p, axis=0) for n, p in starts.items()}


@pytest.mark.parametrize("layout", LAYOUTS)
def test_same_seed_same_world(tmp_path: Path, layout: str) -> None:
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    generate_city(5, layout=layout).save(a)
    generate_city(5, layout=layout).save(b)
    generate_city(6, layout=layout).save(c)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    assert World.load(a).map_id == f"city-{layout}-5"


@pytest.mark.parametrize(("lanes_range", "layout"), [((1, 4), "grid"), ((2, 2), "irregular"), ((3, 4), "grid")])
def test_lane_counts_and_paint(lanes_range: tuple[int, int], layout: str) -> None:
    world = generate_city(3, layout=layout, lanes_range=lanes_range, block_size_m=120.0)
    lo, hi = lanes_range
    assert all(lo <= e.lanes <= hi for e in world.edges)
    streets = world.edges[::2]  # each street appears twice, forward then back
    assert len({e.lanes for e in streets}) >= (2 if hi > lo else 1)
    # One solid centre line per street; 2·(lanes - 1) dashed lane lines.
    assert sum(not d.dashed for d in world.dividers) == len(streets)
    assert sum(d.dashed for d in world.dividers) == sum(2 * (e.lanes - 1) for e in streets)


def test_both_directions_with_right_hand_centrelines(city: World) -> None:
    pairs = {(e.start, e.end) for e in city.edges}
    assert all((b, a) in pairs for a, b in pairs)
    surface = _surface(city)
    for e in city.edges:
        assert e.speed_mps > 0
        mid = LineString(e.centerline).interpolate(0.5, normalized=True)
        assert surface.buffer(0.01).contains(mid)
        mid_xy = np.asarray(mid.coords[0])
        # Right-hand traffic: the opposite direction lies to the left of this one.
        back = next(b for b in city.edges if (b.start, b.end) == (e.end, e.start))
        t = e.centerline[-1] - e.centerline[0]
        d = np.asarray(LineString(back.centerline).interpolate(0.5, normalized=True).coords[0]) - mid_xy
        assert t[0] * d[1] - t[1] * d[0] > 0


def test_crossings_at_every_arm_of_grid_junctions() -> None:
    world = generate_city(2, layout="grid", blocks=(3, 2))
    degree = _node_degrees(world)
    pos = _node_positions(world)
    junctions = [n for n, d in degree.items() if d >= 3]
    assert len(world.crossings) == sum(degree[n] for n in junctions)
    for poly in world.crossings:
        zebra = Polygon(poly)
        assert zebra.area >= 3.0 * 2 * 3.2  # >= 3 m deep, across >= one 3.2 m lane each way
        nearest = min(float(np.linalg.norm(pos[n] - np.asarray(zebra.centroid.coords[0]))) for n in junctions)
        assert nearest < 40.0


def test_crossings_near_junctions_and_clear_of_paint(city: World) -> None:
    degree = _node_degrees(city)
    pos = _node_positions(city)
    junctions = [n for n, d in degree.items() if d >= 3]
    assert city.crossings
    surface = _surface(city)
    zebras = [Polygon(p) for p in city.crossings]
    for zebra in zebras:
        assert surface.buffer(0.05).contains(zebra)
        depth = min(np.linalg.norm(np.diff(np.asarray(zebra.exterior.coords)[:3], axis=0), axis=1))
        assert 3.0 <= depth <= 4.0
        assert min(np.linalg.norm(pos[n] - np.asarray(zebra.centroid.coords[0])) for n in junctions) < 60.0
    # Lane paint stops before the zebras and the junctions.
    paint = shapely.union_all([LineString(d.points) for d in city.dividers])
    assert not paint.intersects(unary_union(zebras))
    for d in city.dividers:
        assert surface.buffer(0.01).contains(LineString(d.points))


def test_boundaries_enclose_the_surface(city: World) -> None:
    rings = [Polygon(b.points) for b in city.boundaries]
    for b in city.boundaries:
        np.testing.assert_allclose(b.points[0], b.points[-1])
    outer = max(rings, key=lambda r: r.area)
    holes = [r for r in rings if r is not outer]
    assert holes, "city blocks are holes in the road surface"
    enclosed = outer.difference(unary_union(holes))
    surface = _surface(city)
    assert surface.area == pytest.approx(enclosed.area, rel=1e-4)
    assert surface.symmetric_difference(enclosed).area < 1e-3 * surface.area
    assert all(not Polygon(p).interiors for p in city.road_surface)  # World stores hole-free polygons
    assert not surface.contains(Point(*holes[0].representative_point().coords[0]))  # a block is not road


def test_irregular_differs_from_grid() -> None:
    grid = generate_city(4, layout="grid", blocks=(5, 5))
    irregular = generate_city(4, layout="irregular", blocks=(5, 5))
    assert len(irregular.edges) < len(grid.edges)  # some streets dropped
    assert any(len(e.centerline) > 2 for e in irregular.edges)  # some bent
    assert all(len(e.centerline) == 2 for e in grid.edges)
    # Still one connected network.
    adj = defaultdict(set)
    for e in irregular.edges:
        adj[e.start].add(e.end)
    seen, stack = set(), [next(iter(adj))]
    while stack:
        n = stack.pop()
        if n not in seen:
            seen.add(n)
            stack.extend(adj[n])
    assert seen == set(adj)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"layout": "radial"}, "layout"),
        ({"blocks": (0, 3)}, "blocks"),
        ({"lanes_range": (0, 2)}, "lanes_range"),
        ({"lanes_range": (3, 2)}, "lanes_range"),
        ({"block_size_m": 40.0, "lanes_range": (4, 4)}, "too small"),
    ],
)
def test_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        generate_city(0, **kwargs)
