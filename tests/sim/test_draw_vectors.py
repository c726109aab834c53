"""Map elements drawn into the cameras: where the pinhole model puts them, cut behind the camera, and the CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

from nmp.contract.geometry import Pose
from nmp.contract.palette import class_colours
from nmp.contract.scene import load_image, load_scene
from nmp.maps.vector_gt import VectorGt
from nmp.maps.vectors import to_geojson
from nmp.maps.world import World
from nmp.sim.cameras import nuscenes_rig, project
from nmp.sim.cli import main
from nmp.sim.viz import draw_on_cameras

EXAMPLE = Path(__file__).parents[2] / "examples" / "straight-road"
RIG = {cam.name: cam for cam in nuscenes_rig()}
_CLASS_COLOURS = class_colours()
DIVIDER = tuple(_CLASS_COLOURS[0])


def _black() -> dict[str, np.ndarray]:
    return {name: np.zeros((cam.height, cam.width, 3), dtype=np.uint8) for name, cam in RIG.items()}


def _pixel(cam_name: str, ego_xy: tuple[float, float], scale: float = 1.0) -> tuple[int, int]:
    uv, depth = project(RIG[cam_name], np.array([[*ego_xy, 0.0]]))
    assert depth[0] > 0
    return int(uv[0, 1] * scale), int(uv[0, 0] * scale)  # (row, column)


def _painted(img: np.ndarray, colour=DIVIDER) -> np.ndarray:
    return (img == np.array(colour, dtype=np.uint8)).all(axis=-1)


def test_a_ground_line_lands_where_the_camera_model_projects_it() -> None:
    # The car at (100, 50) facing north; a divider 10–20 m ahead, 1 m to its left, in the map frame.
    pose = Pose(100.0, 50.0, np.pi / 2)
    line = pose.ego_to_global(np.array([[10.0, 1.0], [20.0, 1.0]]))
    out = draw_on_cameras(_black(), RIG.values(), pose, [("divider", line)])
    front = _painted(out["CAM_FRONT"])
    for x in (10.0, 12.5, 15.0, 19.0):
        r, c = _pixel("CAM_FRONT", (x, 1.0))
        assert front[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].any(), x
    assert front.sum() < 0.05 * front.size  # a line, not a smear
    assert not _painted(out["CAM_BACK"]).any()  # ahead of the car: the back camera sees nothing of it


def test_lines_are_cut_where_they_pass_behind_the_camera() -> None:
    # A curb from 30 m behind to 30 m ahead: each camera shows only the part in front of it, on the ground,
    # so nothing above the horizon (an uncut line wraps around through the sky).
    pose = Pose(0.0, 0.0, 0.0)
    curb = np.array([[-30.0, -3.0], [30.0, -3.0]])
    out = draw_on_cameras(_black(), RIG.values(), pose, [("boundary", curb)])
    colour = tuple(_CLASS_COLOURS[2])
    for name in ("CAM_FRONT", "CAM_BACK", "CAM_FRONT_RIGHT"):
        painted = _painted(out[name], colour)
        assert painted.any(), name
        horizon = RIG[name].intrinsics[1][2]  # level cameras: the horizon is the principal row
        assert not painted[: int(horizon) - 1].any(), name


def test_images_larger_than_the_calibration_are_scaled() -> None:
    images = {name: np.zeros((cam.height * 2, cam.width * 2, 3), dtype=np.uint8) for name, cam in RIG.items()}
    out = draw_on_cameras(images, RIG.values(), Pose(0, 0, 0), [("divider", np.array([[8.0, 0.0], [12.0, 0.0]]))])
    r, c = _pixel("CAM_FRONT", (10.0, 0.0), scale=2.0)
    assert _painted(out["CAM_FRONT"])[r - 2 : r + 3, c - 2 : c + 3].any()


def test_unknown_classes_and_degenerate_lines_are_skipped() -> None:
    out = draw_on_cameras(_black(), RIG.values(), Pose(0, 0, 0), [("lane", np.array([[5.0, 0], [9, 0]]))])
    assert not any(img.any() for img in out.values())
    out = draw_on_cameras(_black(), RIG.values(), Pose(0, 0, 0), [("divider", np.array([[5.0, 0]]))])
    assert not any(img.any() for img in out.values())


def _gt_geojson(tmp_path: Path, k: int) -> Path:
    frame = load_scene(EXAMPLE / "scene.json").scene.frames[k]
    elements = VectorGt(World.load(EXAMPLE / "world.json"))(frame.pose())
    path = tmp_path / f"{k:06d}.geojson"
    path.write_text(json.dumps(to_geojson(elements, frame.pose(), frame=k)))
    return path


def test_cli_draw_frame_with_vectors(tmp_path, capsys) -> None:
    plain, drawn = tmp_path / "plain.png", tmp_path / "drawn.png"
    scene = str(EXAMPLE / "scene.json")
    assert main(["draw-frame", scene, str(plain), "--frame", "5"]) == 0
    assert main(["draw-frame", scene, str(drawn), "--frame", "5", "--vectors", str(_gt_geojson(tmp_path, 5))]) == 0
    a, b = load_image(plain), load_image(drawn)
    assert a.shape == b.shape
    for colour in _CLASS_COLOURS:  # the frame at k = 5 sees all three classes
        assert _painted(b, tuple(colour)).sum() > _painted(a, tuple(colour)).sum() + 50


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "cannot read"),
        ("{not json", "not JSON"),
        (json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}}]}), "class"),
    ],
)
def test_cli_draw_frame_refuses_a_bad_vectors_file(tmp_path, capsys, content, message) -> None:
    path = tmp_path / "v.geojson"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "out.png"
    assert main(["draw-frame", str(EXAMPLE / "scene.json"), str(out), "--vectors", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
