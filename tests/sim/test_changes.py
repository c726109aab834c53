"""sim.changes: a world that changes between traversals, and the datasets that record where it changed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nmp.contract.scene import load_gt, load_scene
from nmp.maps.gt import rasterize_gt
from nmp.maps.world import World
from nmp.sim.changes import CLEAR_M, ChangeSpec, place_change
from nmp.sim.dataset import DatasetConfig, write_dataset
from nmp.sim.drive import route_path
from nmp.sim.example import LANE_WIDTH_M, straight_road, write_change_pair
from nmp.sim.procedural import generate_city

START_S = 10.0  # where the drives start on the eastbound lane-0 path (120 m long)


def _place(kind: str, world: World | None = None, others: list[np.ndarray] | None = None):
    world = world or straight_road()
    path = route_path(world, [0], 0)
    return world, place_change(world, ChangeSpec(kind=kind), "a000", path, START_S, others or [])


def test_crossing_added_spans_the_road_curb_to_curb():
    world, change = _place("crossing-added")
    after = change.apply(world)
    assert len(world.crossings) == 1 and len(after.crossings) == 2  # the world it came from is unchanged
    new = after.crossings[-1]
    width = np.linalg.norm(new[0] - new[3])
    assert width == pytest.approx(4 * LANE_WIDTH_M, abs=0.05)  # two lanes each way, curb to curb


def test_crossing_removed_takes_the_crossing_the_drive_passes():
    world, change = _place("crossing-removed")
    assert change.apply(world).crossings == []


def test_relane_repaints_one_more_lane_over_the_stretch_and_keeps_the_rest():
    world, change = _place("relane")
    after = change.apply(world)
    assert len(change.dividers) == 4  # 4 lanes curb to curb become 5: four dividers
    assert np.diff([np.linalg.norm(d[0] - change.dividers[0][0]) for d in change.dividers]) == pytest.approx(
        [4 * LANE_WIDTH_M / 5] * 3
    )
    # The old paint outside the stretch survives: more divider pieces than before, and the road's ends still painted.
    assert len(after.dividers) > len(world.dividers)
    west_end = straight_road().dividers[0].points[0]
    assert any(np.allclose(d.points[0], west_end) for d in after.dividers)


def test_road_works_close_the_curb_side_lane_and_keep_the_drives_out_of_it():
    world, change = _place("road-works")
    after = change.apply(world)
    assert len(after.works) == 1 and world.works == [] and change.max_lane == 0
    gt_before = rasterize_gt(world, _pose_at(change.at))
    gt_after = rasterize_gt(after, _pose_at(change.at))
    assert (gt_after[2] & ~gt_before[2]).sum() > 1000  # the cone line is a boundary in the GT
    assert (gt_after[[0, 1]] == gt_before[[0, 1]]).all()


def test_world_json_keeps_road_works(tmp_path: Path):
    world, change = _place("road-works")
    change.apply(world).save(tmp_path / "world.json")
    loaded = World.load(tmp_path / "world.json")
    assert len(loaded.works) == 1 and np.allclose(loaded.works[0].points, change.works, atol=1e-3)


def test_no_change_where_another_area_drives():
    world = straight_road()
    other = route_path(world, [1], 0).points  # the westbound drive, a few metres away
    assert CLEAR_M > 10
    assert _place("crossing-added", world, others=[other])[1] is None


@pytest.fixture(scope="module")
def changing(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("changing")
    config = DatasetConfig(
        areas=2,
        traversals=3,
        scene_seconds=3.0,
        split_margin_m=3.0,
        test_fraction=0.5,
        moving_vehicles=0,
        parked_vehicles=0,
        height=32,
        width=88,
        changes=(ChangeSpec(kind="road-works", traversal=1, areas="all"),),
    )
    write_dataset(generate_city(0, blocks=(5, 5)), out, config, progress=False, workers=1)
    return out


def test_a_changing_world_keeps_the_geography_split_of_its_unchanged_twin(changing: Path, tmp_path: Path):
    """The changing validation sets of `make paper` are a trained network rendered again with changes and scored on
    its held-out areas: that holds only while the areas and the split do not depend on the changes."""
    manifest = json.loads((changing / "manifest.json").read_text())
    config = DatasetConfig(**{**manifest["config"], "changes": ()})
    write_dataset(generate_city(0, blocks=(5, 5)), tmp_path, config, progress=False, workers=1)
    twin = json.loads((tmp_path / "manifest.json").read_text())
    assert (
        json.loads((tmp_path / "splits.json").read_text())["geography"]
        == json.loads((changing / "splits.json").read_text())["geography"]
    )
    assert twin["areas"] == manifest["areas"]


def test_dataset_records_the_change_and_the_changed_cells(changing: Path):
    manifest = json.loads((changing / "manifest.json").read_text())
    placed = {c["area"]: c for c in manifest["changes"]}
    assert placed and set(placed) | set(manifest["changes_not_placed"]) == {"a000", "a001"}
    assert all(c["kind"] == "road-works" and c["traversal"] == 1 for c in placed.values())
    area = next(iter(placed))
    scenes = sorted(changing.glob(f"scenes/{area}-t*/scene.json"))
    assert len(scenes) == 3
    for k, path in enumerate(scenes):
        loaded = load_scene(path)  # the changed/*.png paths are part of the validated scene
        masks = [load_gt(loaded.changed_path(f)) for f in loaded.scene.frames]
        gts = [load_gt(loaded.gt_path(f)) for f in loaded.scene.frames]
        assert sum(int(m.sum()) for m in masks) > 0  # the drive sees the cone line, before and after
        assert all(not m[[0, 1]].any() for m in masks)  # road works change only the boundary class
        # Before the change the changed cells are road (no boundary); from traversal 1 on they are the cone line.
        on = [bool(gt[2][m[2]].all()) for gt, m in zip(gts, masks, strict=True) if m[2].any()]
        off = [not gt[2][m[2]].any() for gt, m in zip(gts, masks, strict=True) if m[2].any()]
        assert all(on) if k >= 1 else all(off)


def _pose_at(xy):
    from nmp.contract.geometry import Pose
    from nmp.sim.example import ROAD_YAW

    return Pose(float(xy[0]), float(xy[1]), ROAD_YAW)


def test_example_pair_shows_the_road_works_only_after(tmp_path: Path):
    write_change_pair(tmp_path, "road-works", frames=3)
    gts = {}
    for name in ("before", "after"):
        loaded = load_scene(tmp_path / name / "scene.json")
        frame = loaded.scene.frames[2]
        gts[name] = load_gt(loaded.gt_path(frame))
        changed = load_gt(loaded.changed_path(frame))
        assert changed[2].sum() > 500 and not changed[[0, 1]].any()
    assert (gts["after"][2] & ~gts["before"][2]).sum() > 500


def test_cli_refuses_a_change_that_never_shows(tmp_path: Path, capsys):
    from nmp.sim.cli import main

    argv = ["dataset", "--out", str(tmp_path / "ds"), "--traversals", "3", "--change", "relane"]
    assert main([*argv, "--change-traversal", "3"]) == 2
    assert "never shows" in capsys.readouterr().err and not (tmp_path / "ds").exists()
    with pytest.raises(SystemExit):
        main([*argv, "--change", "potholes"])
