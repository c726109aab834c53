"""``replay --vectors``: one GeoJSON file per frame, in the map frame, at the pose of that frame."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon, shape

from nmp.client import cli
from nmp.client.replay import ReplayOptions, replay_scene
from nmp.contract.scene import CLASSES, load_scene
from tests.client.conftest import BOUNDARY_Y, CROSSING, DIVIDER_Y
from tests.support.auth import token

EXAMPLE = Path(__file__).parents[2] / "examples" / "straight-road" / "scene.json"


async def test_replay_writes_one_map_frame_geojson_per_frame(tmp_path, service, fixed_map_model) -> None:
    loaded = load_scene(EXAMPLE)
    _, http = await service()
    out = tmp_path / "out"
    writer = token("vehicle-0", "write")
    options = ReplayOptions(out_dir=out, token=writer, pictures=False, progress=False, vectors=True)
    summary = await replay_scene(loaded, fixed_map_model, http, options)

    files = sorted((out / "vectors").glob("*.geojson"))
    frames = loaded.scene.frames
    assert [f.name for f in files] == [f"{k:06d}.geojson" for k in range(len(frames))]
    assert summary["vectors"] == {"files": len(frames), "elements": {c: len(frames) for c in CLASSES}}
    for k, (path, frame) in enumerate(zip(files, frames, strict=True)):
        doc = json.loads(path.read_text())
        assert doc["type"] == "FeatureCollection" and doc["reference_frame"] == "map"
        assert doc["frame"] == k and doc["map_id"] == loaded.scene.map_id
        pose = frame.pose()
        by = {}
        for feat in doc["features"]:
            props = feat["properties"]
            assert props["class"] in CLASSES and props["frame"] == k and props["timestamp"] == frame.timestamp
            by[props["class"]] = (shape(feat["geometry"]), props["score"])
        assert set(by) == set(CLASSES)
        divider, score = by["divider"]
        assert isinstance(divider, LineString) and score == pytest.approx(0.9)
        # In the map frame at this frame's pose: the divider runs 2 m to the car's left, 40 m long.
        want = LineString(pose.ego_to_global(np.array([[-20.0, DIVIDER_Y], [20.0, DIVIDER_Y]])))
        assert divider.hausdorff_distance(want) < 0.5
        boundary, score = by["boundary"]
        assert score == pytest.approx(0.7)
        assert boundary.distance(Point(pose.ego_to_global(np.array([0.0, BOUNDARY_Y])))) < 0.2
        assert boundary.distance(Point(pose.x, pose.y)) == pytest.approx(abs(BOUNDARY_Y), abs=0.2)
        crossing, score = by["crossing"]
        assert isinstance(crossing, Polygon) and score == pytest.approx(0.8)
        x0, y0, x1, y1 = CROSSING
        corners = pose.ego_to_global(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
        truth = Polygon(corners)
        assert crossing.intersection(truth).area / crossing.union(truth).area > 0.95
        assert not math.isclose(pose.yaw, 0.0)  # the example's road is rotated, so a missing rotation would show


async def test_no_vectors_folder_without_the_option(tmp_path, service, fixed_map_model) -> None:
    loaded = load_scene(EXAMPLE)
    _, http = await service()
    options = ReplayOptions(out_dir=tmp_path, token=token("vehicle-0", "write"), pictures=False, progress=False)
    summary = await replay_scene(loaded, fixed_map_model, http, options)
    assert not (tmp_path / "vectors").exists() and "vectors" not in summary


def test_the_cli_flag_reaches_the_replay(tmp_path, monkeypatch, fixed_map_model) -> None:
    seen: list[ReplayOptions] = []

    async def fake_replay(loaded, model, http, options, **kw):
        seen.append(options)
        return {"scene_id": loaded.scene.scene_id, "all_uploads_committed": True}  # what the exit code reads

    monkeypatch.setattr(cli, "replay_scene", fake_replay)
    monkeypatch.setattr(cli, "load_frozen_model", lambda checkpoint=None: fixed_map_model)
    args = ["replay", str(EXAMPLE), "--server", "http://127.0.0.1:9", "--out", str(tmp_path), "--no-cache-dir"]
    assert cli.main([*args, "--vectors"]) == 0 and seen[-1].vectors
    assert cli.main(args) == 0 and not seen[-1].vectors
