import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nmp.contract.scene import load_scene
from nmp.maps.world import World
from nmp.sim.cli import main
from nmp.sim.dataset import DatasetConfig, plan_areas, write_dataset
from nmp.sim.example import straight_road

# The example road is 120 m long: short scenes and a small split margin make it big enough.
SMALL = DatasetConfig(
    areas=2,
    traversals=2,
    scene_seconds=1.0,
    split_margin_m=3.0,
    test_fraction=0.5,
    moving_vehicles=1,
    parked_vehicles=1,
    height=32,
    width=88,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds")
    write_dataset(straight_road(), out, SMALL, progress=False, workers=1)
    return out


def test_layout_manifest_and_splits(dataset: Path):
    manifest = json.loads((dataset / "manifest.json").read_text())
    splits = json.loads((dataset / "splits.json").read_text())
    assert manifest["scenes"] == 4 and manifest["frames"] == 8
    assert sum(manifest["weather_frames"].values()) == 8
    assert all(a["traversals"] == 2 for a in manifest["areas"].values())
    assert World.load(dataset / "world.json").map_id == "example-straight"
    geo = splits["geography"]
    assert set(geo["train_areas"]).isdisjoint(geo["test_areas"]) and geo["test_areas"]
    # Every test scene has an earlier traversal of its area (in test_prior or earlier in test).
    starts = {r["scene"]: (r["area"], r["start_time"]) for r in manifest["traversals"]}
    for scene in splits["test"]:
        area, t = starts[scene]
        assert any(a == area and s < t for a, s in starts.values())
    for name in ("train", "test", "test_prior", "chronological"):
        times = [starts[s][1] for s in splits[name]]
        assert times == sorted(times)
    for rel in splits["chronological"]:
        scene = load_scene(dataset / rel).scene
        assert scene.synthetic and len(scene.frames) == 2


def test_geography_split_is_disjoint():
    world = straight_road()
    areas, line = plan_areas(world, SMALL, np.random.default_rng(0))
    from nmp.sim.drive import route_path

    assert {a.split for a in areas} == {"train", "test"}
    for a in areas:
        path = route_path(world, a.edges)
        driven = (path.arc > a.start_s - 2) & (path.arc < a.start_s + 14 * SMALL.scene_seconds)
        assert line.side_of(path.points[driven]) == a.split


def test_world_too_small_is_a_clear_error():
    with pytest.raises(ValueError, match="could not place"):
        plan_areas(straight_road(), DatasetConfig(areas=2, traversals=2), np.random.default_rng(0))


def _scene_copy(dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the first training scene, to break without touching the shared dataset."""
    scene = dataset / json.loads((dataset / "splits.json").read_text())["train"][0]
    return shutil.copytree(scene.parent, tmp_path / "scene") / "scene.json"


def test_cli_bad_scene_exits_2_with_message(tmp_path, capsys, dataset: Path):
    scene = _scene_copy(dataset, tmp_path)
    broken = tmp_path / "scene" / "nan.json"
    doc = json.loads(scene.read_text())
    doc["frames"][0]["ego2global"][0][3] = "NaN"
    broken.write_text(json.dumps(doc).replace('"NaN"', "NaN"))
    assert main(["draw-frame", str(broken), str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "frames[0].ego2global" in err and str(broken) in err and "Traceback" not in err
    # A missing image names the file and field.
    assert main(["draw-frame", str(scene), str(tmp_path / "y.png")]) == 0
    (scene.parent / load_scene(scene).scene.frames[0].images["CAM_BACK"]).unlink()
    assert main(["draw-frame", str(scene), str(tmp_path / "z.png")]) == 2
    err = capsys.readouterr().err
    assert "frames[0].images.CAM_BACK" in err and str(scene) in err and "Traceback" not in err


def test_cli_bad_inputs_in_a_real_process(tmp_path, dataset: Path):
    """B5 through ``python -m nmp.sim.cli``: a corrupt net.xml, a missing image, a NaN pose: one line, exit 2."""
    net = tmp_path / "cut.net.xml"
    net.write_text('<net version="1.20">\n  <edge id="e1" from="A" to="B">\n    <lane id="e1_0" index="0" ')
    scene = _scene_copy(dataset, tmp_path)
    doc = json.loads(scene.read_text())
    (scene.parent / doc["frames"][1]["images"]["CAM_FRONT"]).unlink()
    nan_pose = scene.parent / "nan.json"
    doc["frames"][0]["ego2global"][1][3] = "NaN"
    nan_pose.write_text(json.dumps(doc).replace('"NaN"', "NaN"))
    cases = [
        (["dataset", "--world", f"sumo:{net}", "--out", str(tmp_path / "ds"), "--quiet"], [str(net), "line 3"]),
        (["draw-map", f"sumo:{net}", str(tmp_path / "map.png")], [str(net), "not well-formed XML"]),
        (["draw-frame", str(scene), str(tmp_path / "f.png")], [str(scene), "frames[1].images.CAM_FRONT"]),
        (["draw-gt", str(nan_pose), str(tmp_path / "g.png")], [str(nan_pose), "frames[0].ego2global"]),
    ]
    for args, expected in cases:
        proc = subprocess.run([sys.executable, "-m", "nmp.sim.cli", *args], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (args, proc.stderr)
        assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert all(e in proc.stderr for e in expected), (expected, proc.stderr)


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_workers_give_byte_identical_output(tmp_path, dataset: Path):
    """Two worker processes write exactly what one process writes (the fixture: ``workers=1``)."""
    out = tmp_path / "two"
    write_dataset(straight_road(), out, SMALL, progress=False, workers=2)
    one, two = _tree_digest(dataset), _tree_digest(out)
    assert sum(name.endswith(".jpg") for name in one) == 4 * 2 * 6  # scenes × frames × cameras
    assert two == one


def test_generated_scene_replays_with_nmp_client(tmp_path, dataset: Path):
    """B4: one scene schema for both: ``nmp-client replay`` runs a generated scene and scores it against its GT."""
    splits = json.loads((dataset / "splits.json").read_text())
    scene = dataset / splits["test_prior"][0]
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "nmp.client.cli",
        "replay",
        str(scene),
        "--out",
        str(out),
        "--store",
        str(tmp_path / "store"),
        "--no-pictures",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == len(load_scene(scene).scene.frames)
    assert {"iou_divider", "iou_crossing", "iou_boundary", "miou"} <= set(summary["metrics"])


def test_cli_draw_gt_and_map(tmp_path, dataset: Path):
    scene = dataset / json.loads((dataset / "splits.json").read_text())["test"][0]
    assert main(["draw-gt", str(scene), str(tmp_path / "gt.png"), "--frame", "1"]) == 0
    assert (
        main(
            [
                "draw-gt",
                str(scene),
                str(tmp_path / "gt2.png"),
                "--world",
                str(dataset / "world.json"),
                "--range",
                "100x100",
            ]
        )
        == 0
    )
    assert main(["draw-gt", str(scene), str(tmp_path / "gt3.png"), "--frame", "9"]) == 2
    assert main(["draw-map", str(dataset / "world.json"), str(tmp_path / "map.png"), "--size", "300"]) == 0
    assert (tmp_path / "map.png").stat().st_size > 0


def test_cli_dataset_from_world_json(tmp_path, capsys):
    world = tmp_path / "world.json"
    straight_road().save(world)
    args = [
        "dataset",
        "--world",
        str(world),
        "--out",
        str(tmp_path / "ds"),
        "--areas",
        "2",
        "--traversals",
        "2",
        "--scene-seconds",
        "0.5",
        "--split-margin-m",
        "3",
        "--test-fraction",
        "0.5",
        "--height",
        "32",
        "--width",
        "88",
        "--vehicles",
        "0",
        "--parked",
        "0",
        "--quiet",
    ]
    assert main(args) == 0
    assert "4 scenes, 4 frames" in capsys.readouterr().out
    assert main([*args[:2], str(tmp_path / "nope.json"), *args[3:]]) == 2
    assert "no such world file" in capsys.readouterr().err
    too_long = [
        "dataset",
        "--world",
        str(world),
        "--out",
        str(tmp_path / "ds2"),
        "--scene-seconds",
        "10",
        "--areas",
        "2",
        "--quiet",
    ]
    assert main(too_long) == 2  # 10 s drives do not fit on either half of a 120 m road
    assert "could not place" in capsys.readouterr().err
