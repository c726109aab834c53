"""Simulated dataset → nuScenes dataroot → the official devkit → imported back: nothing lost.

The devkit runs in its own venv (``interop.nuscenes.devkit``); ``devkit_check.py`` reads the export
through ``NuScenes`` / ``NuScenesMap`` only and prints JSON that is compared here with the original.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from nmp.contract.scene import load_gt, load_scene
from nmp.interop.nuscenes import devkit, import_nuscenes
from nmp.interop.nuscenes.mapexp import _surface_polygons
from nmp.interop.nuscenes.tables import transform
from nmp.maps.world import World


def _scenes(dataset: Path) -> dict[str, Path]:
    """scene id → scene.json of a dataset folder, in time order."""
    rels = json.loads((dataset / "splits.json").read_text())["chronological"]
    return {Path(rel).parent.name: dataset / rel for rel in rels}


def _dilate(mask: np.ndarray) -> np.ndarray:
    """One-pixel (3 × 3) dilation of a ``H × W`` bool mask."""
    p = np.pad(mask, 1)
    h, w = mask.shape
    return np.logical_or.reduce([p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])


@pytest.fixture(scope="module")
def seen(exported: Path, devkit_python: Path, version: str) -> dict:
    """What the official devkit reads from the export."""
    return devkit.run_json(devkit_python, [str(devkit.CHECKER), str(exported), version])  # type: ignore[return-value]


@pytest.fixture(scope="module")
def imported(exported: Path, version: str, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("imported")
    index = import_nuscenes(exported, version, out, splits=["nmp"], progress=False)
    assert [d["path"] for d in index["datasets"]] == ["nmp/boston-seaport"]
    return out / "nmp" / "boston-seaport"


def test_devkit_sees_every_sample_pose_and_calibration(sim_dataset: Path, seen: dict):
    scenes = _scenes(sim_dataset)
    assert set(seen["scenes"]) == set(scenes)
    assert seen["samples"] == json.loads((sim_dataset / "manifest.json").read_text())["frames"]
    for name, path in scenes.items():
        scene = load_scene(path).scene
        got = seen["scenes"][name]
        assert got["nbr_samples"] == len(got["frames"]) == len(scene.frames)
        assert got["location"] == "boston-seaport"
        for frame, dk in zip(scene.frames, got["frames"], strict=True):
            assert dk["timestamp"] == round(frame.timestamp * 1e6)
            assert set(dk["cameras"]) == {c.name for c in scene.cameras}
            for cam in scene.cameras:
                c = dk["cameras"][cam.name]
                assert c["file_exists"] and (c["width"], c["height"]) == (cam.width, cam.height)
                np.testing.assert_allclose(
                    transform(c["ego_translation"], c["ego_rotation"]), frame.ego2global, atol=1e-9
                )
                np.testing.assert_allclose(
                    transform(c["sensor_translation"], c["sensor_rotation"]), cam.sensor2ego, atol=1e-9
                )
                np.testing.assert_allclose(c["intrinsic"], cam.intrinsics, atol=1e-12)


def test_devkit_sees_the_map_layers_and_the_split(sim_dataset: Path, seen: dict):
    world = World.load(sim_dataset / "world.json")
    got = seen["maps"]["boston-seaport"]
    dashed = [ln for ln in world.dividers if ln.dashed]
    assert got["layers"]["lane_divider"] == len(dashed) > 0
    assert got["layers"]["road_divider"] == len(world.dividers) - len(dashed) > 0
    assert got["layers"]["ped_crossing"] == len(world.crossings) > 0
    assert got["divider_length_m"] == pytest.approx(sum(LineString(ln.points).length for ln in world.dividers))
    assert got["crossing_area_m2"] == pytest.approx(sum(Polygon(c).area for c in world.crossings))
    surface = sum(Polygon(p).area for p in world.road_surface)
    assert got["road_segment_area_m2"] == pytest.approx(surface, rel=1e-6)
    assert got["road_segment_area_m2"] == pytest.approx(sum(p.area for p in _surface_polygons(world)))
    assert got["patch_geoms"]["road_segment"] >= 1  # get_map_geom finds the road around the first pose
    x0, y0, x1, y1 = world.bounds()
    assert got["mask_shape"][0] >= y1 / 0.1 and got["mask_shape"][1] >= x1 / 0.1
    splits = json.loads((sim_dataset / "splits.json").read_text())
    for key in ("train", "test_prior", "test"):
        assert seen["splits"][f"nmp_{key}"] == [Path(rel).parent.name for rel in splits[key]]


def test_import_of_the_export_gives_back_frames_poses_and_gt(sim_dataset: Path, imported: Path):
    original, back = _scenes(sim_dataset), _scenes(imported)
    assert list(back) == list(original)  # same scenes, same time order
    for key in ("train", "test_prior", "test"):
        a = json.loads((sim_dataset / "splits.json").read_text())[key]
        b = json.loads((imported / "splits.json").read_text())[key]
        assert [Path(r).parent.name for r in b] == [Path(r).parent.name for r in a]
    rec_a = {
        Path(r["scene"]).parent.name: r for r in json.loads((sim_dataset / "manifest.json").read_text())["traversals"]
    }
    rec_b = {
        Path(r["scene"]).parent.name: r for r in json.loads((imported / "manifest.json").read_text())["traversals"]
    }
    exact_gt = 0
    for name in original:
        for field in ("area", "traversal", "split", "start_time", "weather", "frames"):
            assert rec_b[name][field] == rec_a[name][field], (name, field)
        a, b = load_scene(original[name]), load_scene(back[name])
        assert b.scene.synthetic and b.scene.map_id == "boston-seaport"
        assert [c.name for c in b.scene.cameras] == [c.name for c in a.scene.cameras]
        for ca, cb in zip(a.scene.cameras, b.scene.cameras):
            assert (ca.width, ca.height) == (cb.width, cb.height)
            np.testing.assert_allclose(cb.intrinsics, ca.intrinsics, atol=1e-12)
            np.testing.assert_allclose(cb.sensor2ego, ca.sensor2ego, atol=1e-9)
        for fa, fb in zip(a.scene.frames, b.scene.frames, strict=True):
            assert fb.timestamp == fa.timestamp and fb.weather == fa.weather
            np.testing.assert_allclose(fb.ego2global, fa.ego2global, atol=1e-9)
            for cam in fa.images:
                assert a.image_path(fa, cam).read_bytes() == b.image_path(fb, cam).read_bytes()
            ga, gb = load_gt(a.gt_path(fa)), load_gt(b.gt_path(fb))
            assert ga.shape == gb.shape == (3, 200, 400)
            np.testing.assert_array_equal(gb[:2], ga[:2])  # dividers and crossings: the same vectors
            assert not (gb[2] & ~_dilate(ga[2])).any() and not (ga[2] & ~_dilate(gb[2])).any()  # boundary ±1 px
            exact_gt += bool((ga == gb).all())
    assert exact_gt > 0  # at least some frames have GT on them and come back bit for bit


def test_original_split_comes_from_the_devkit(exported: Path, version: str, devkit_python: Path, tmp_path: Path):
    lists = devkit.official_splits(devkit_python)
    assert (len(lists["train"]), len(lists["val"]), len(lists["mini_train"]), len(lists["mini_val"])) == (
        700,
        150,
        8,
        2,
    )
    # The export, its scenes renamed to three mini_train scenes and one mini_val scene.
    root = tmp_path / "root"
    shutil.copytree(exported, root)
    (root / version / "splits.json").unlink()
    scenes = json.loads((root / version / "scene.json").read_text())
    names = [*lists["mini_train"][:3], lists["mini_val"][0]]
    for record, name in zip(sorted(scenes, key=lambda s: s["name"]), names):
        record["name"] = name
    (root / version / "scene.json").write_text(json.dumps(scenes))
    index = import_nuscenes(
        root, version, tmp_path / "out", splits=["nuscenes"], devkit_python=devkit_python, progress=False
    )
    assert [d["path"] for d in index["datasets"]] == ["nuscenes/boston-seaport"]
    splits = json.loads((tmp_path / "out/nuscenes/boston-seaport/splits.json").read_text())
    assert sorted(Path(r).parent.name for r in splits["train"]) == sorted(names[:3])
    assert [Path(r).parent.name for r in splits["test"]] == names[3:] and splits["test_prior"] == []
