"""A malformed dataroot ends with one line naming the file, the record and the field (exit 2), never a traceback."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest


def _edit(root: Path, rel: str, change: Callable[[object], object]) -> None:
    path = root / rel
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


def _set(index: int, field: str, value: object) -> Callable[[list], list]:
    def change(rows: list) -> list:
        rows[index][field] = value
        return rows

    return change


CASES = {
    "missing table": (lambda r: (r / "v1.0-mini/ego_pose.json").unlink(), ["v1.0-mini/ego_pose.json", "missing"]),
    "not JSON": (lambda r: (r / "v1.0-mini/sample.json").write_text("[{"), ["v1.0-mini/sample.json", "not valid JSON"]),
    "not a list": (lambda r: _edit(r, "v1.0-mini/log.json", lambda rows: {"a": 1}), ["log.json", "JSON list"]),
    "dangling token": (
        lambda r: _edit(r, "v1.0-mini/sample_data.json", _set(3, "ego_pose_token", "nope")),
        ["sample_data.json", "ego_pose_token", "no ego_pose record with token 'nope'"],
    ),
    "broken chain": (
        lambda r: _edit(r, "v1.0-mini/sample.json", _set(0, "next", "")),
        ["scene.json", "nbr_samples", "sample chain"],
    ),
    "string for a number": (
        lambda r: _edit(r, "v1.0-mini/sample.json", _set(1, "timestamp", "1767225600")),
        ["v1.0-mini/sample.json", "record 1", "field timestamp"],
    ),
    "short translation": (
        lambda r: _edit(r, "v1.0-mini/ego_pose.json", _set(2, "translation", [1.0, 2.0])),
        ["ego_pose.json", "record 2", "field translation"],
    ),
    "zero quaternion": (
        lambda r: _edit(r, "v1.0-mini/calibrated_sensor.json", _set(0, "rotation", [0, 0, 0, 0])),
        ["calibrated_sensor.json", "record 0", "field rotation", "unit length"],
    ),
    "no intrinsics": (
        lambda r: _edit(r, "v1.0-mini/calibrated_sensor.json", _set(0, "camera_intrinsic", [])),
        ["calibrated_sensor.json", "camera_intrinsic", "3x3"],
    ),
    "missing image": (
        lambda r: next((r / "samples/CAM_BACK").iterdir()).unlink(),
        ["sample_data.json", "field filename", "image file not found"],
    ),
    "missing map expansion": (
        lambda r: (r / "maps/expansion/boston-seaport.json").unlink(),
        ["maps/expansion/boston-seaport.json", "missing"],
    ),
    "map node missing": (
        lambda r: _edit(r, "maps/expansion/boston-seaport.json", lambda d: {**d, "node": d["node"][1:]}),
        ["maps/expansion/boston-seaport.json", "layer polygon", "field exterior_node_tokens", "no node with token"],
    ),
    "map layer missing": (
        lambda r: _edit(r, "maps/expansion/boston-seaport.json", lambda d: {k: v for k, v in d.items() if k != "lane"}),
        ["maps/expansion/boston-seaport.json", "field lane", "missing layer"],
    ),
    "unknown scene in a custom split": (
        lambda r: _edit(r, "v1.0-mini/splits.json", lambda d: {**d, "nmp_test": ["scene-9999"]}),
        ["v1.0-mini/splits.json", "nmp_test", "scene-9999"],
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_dataroot_is_one_clear_line(case: str, exported: Path, tmp_path: Path):
    damage, expected = CASES[case]
    root = tmp_path / "root"
    shutil.copytree(exported, root)
    damage(root)
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nmp.interop.nuscenes.cli",
            "import",
            str(root),
            str(out),
            "--split",
            "nmp",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    line = proc.stderr.strip()
    assert line.startswith("nmp-nuscenes import: ") and "\n" not in line, line
    for part in expected:
        assert part in line, (part, line)


def test_bad_options_are_clear(exported: Path, tmp_path: Path, capsys):
    from nmp.interop.nuscenes.cli import main

    assert main(["import", str(exported), str(tmp_path / "o"), "--split", "boston", "--no-progress"]) == 2
    assert "unknown split 'boston'" in capsys.readouterr().err
    assert main(["import", str(tmp_path), str(tmp_path / "o"), "--version", "v1.0-trainval"]) == 2
    assert "v1.0-trainval: no such folder" in capsys.readouterr().err
    assert main(["export", str(tmp_path), str(tmp_path / "x"), "--no-progress"]) == 2
    assert "not a dataset folder" in capsys.readouterr().err
