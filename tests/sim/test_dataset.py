import json
from pathlib import Path

import numpy as np
import pytest

from contract.scene import load_scene
from sim.cli import main
from sim.dataset import DatasetConfig, plan_areas, write_dataset
from sim.example import straight_road
from sim.world import World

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
    write_dataset(straight_road(), out, SMALL, progress=False)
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
    from sim.drive import route_path

    assert {a.split for a in areas} == {"train", "test"}
    for a in areas:
        path = route_path(world, a.edges)
        driven = (path.arc > a.start_s - 2) & (path.arc < a.start_s + 14 * SMALL.scene_seconds)
        assert line.side_of(path.points[driven]) == a.split


def test_world_too_small_is_a_clear_error():
    with pytest.raises(ValueError, match="could not place"):
        plan_areas(straight_road(), DatasetConfig(areas=2, traversals=2), np.random.default_rng(0))


def test_cli_bad_scene_exits_2_with_message(tmp_path, capsys, dataset: Path):
    scene = dataset / json.loads((dataset / "splits.json").read_text())["train"][0]
    broken = tmp_path / "scene.json"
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
    assert "frames[0].images.CAM_BACK" in capsys.readouterr().err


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
