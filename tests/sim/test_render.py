"""Rendered pixels agree with the camera model: crossings show stripes where they project; boxes occlude."""

import numpy as np
import pytest
from PIL import Image, ImageDraw

from nmp.contract.geometry import Pose
from nmp.maps.world import Line, RoadEdge, World
from nmp.sim.cameras import nuscenes_rig, project
from nmp.sim.render import Renderer, Vehicle


@pytest.fixture(scope="module")
def scene():
    # An east-west road 14 m wide at y ∈ [-7, 7]; a crossing 8–12 m ahead of a car at the origin.
    road = np.array([[-80.0, -7.0], [80.0, -7.0], [80.0, 7.0], [-80.0, 7.0]])
    crossing = np.array([[10.0, -7.0], [14.0, -7.0], [14.0, 7.0], [10.0, 7.0]])
    xs = np.array([-80.0, 80.0])
    world = World(
        "t",
        dividers=[Line(np.stack([xs, [0, 0]], 1))],
        crossings=[crossing],
        boundaries=[Line(np.stack([xs, [7, 7]], 1)), Line(np.stack([xs, [-7, -7]], 1))],
        road_surface=[road],
        edges=[RoadEdge("a", "b", np.stack([xs, [-3.5, -3.5]], 1))],
    )
    front = nuscenes_rig()[0]
    return world, front, Renderer(world, [front])


def _mask(cam, ground_poly: np.ndarray) -> np.ndarray:
    uv, depth = project(cam, np.c_[ground_poly, np.zeros(len(ground_poly))])
    assert (depth > 0).all()
    im = Image.new("L", (cam.width, cam.height), 0)
    ImageDraw.Draw(im).polygon([tuple(p) for p in uv], fill=1)
    return np.asarray(im, dtype=bool)


def test_crossing_stripes_where_polygon_projects(scene):
    world, cam, renderer = scene
    pose = Pose(0.0, 0.0, 0.0)
    img = renderer.render(pose, seed=1)[cam.name].astype(np.float32).mean(axis=-1)
    # The crossing polygon (ego = map frame at this pose), shrunk by 0.5 m so edge pixels stay out.
    inside = _mask(cam, np.array([[10.5, -6.5], [13.5, -6.5], [13.5, 6.5], [10.5, 6.5]]))
    before = _mask(cam, np.array([[5.0, -1.0], [8.5, -1.0], [8.5, -6.0], [5.0, -6.0]]))  # road, no paint
    assert inside.sum() > 200 and before.sum() > 200
    assert img[inside].mean() > img[before].mean() + 40
    # Stripes, not a white slab: along a row through the crossing, brightness alternates.
    row = int(np.median(np.nonzero(inside)[0]))
    profile = img[row, inside[row]]
    bright = profile > (profile.max() + profile.min()) / 2
    assert np.count_nonzero(np.diff(bright.astype(int))) >= 6


def test_vehicle_occludes_ground_nearest_wins(scene):
    world, cam, renderer = scene
    pose = Pose(0.0, 0.0, 0.0)
    far_red = Vehicle(20.0, 0.0, 0.0, color=(220, 0, 0))
    near_blue = Vehicle(9.0, 0.0, 0.0, color=(0, 0, 220))
    uv, _ = project(cam, np.array([[9.0 - 2.3, 0.0, 0.5]]))  # the blue car's rear face, body height
    u, v = np.round(uv[0]).astype(int)
    img = renderer.render(pose, vehicles=[far_red, near_blue], seed=2)[cam.name].astype(int)
    r, g, b = img[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).mean(axis=0)
    assert b > r + 40 and b > g + 40
    uv, _ = project(cam, np.array([[20.0 - 2.3, 0.0, 0.5]]))
    u2, v2 = np.round(uv[0]).astype(int)
    hidden_red = img[v2, u2]
    assert hidden_red[0] < hidden_red[2]  # the red car is behind the blue one


def test_seeded_and_weather(scene):
    _, cam, renderer = scene
    pose = Pose(-5.0, -3.5, 0.0)
    a = renderer.render(pose, seed=3)[cam.name]
    assert np.array_equal(a, renderer.render(pose, seed=3)[cam.name])
    assert not np.array_equal(a, renderer.render(pose, seed=4)[cam.name])
    night = renderer.render(pose, weather="night", seed=3)[cam.name]
    assert night.mean() < 0.5 * a.mean()
    with pytest.raises(ValueError, match="weather"):
        renderer.render(pose, weather="fog")
