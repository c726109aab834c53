"""``nmp-eval --data`` and ``nmp-client replay`` score an exported-then-imported dataset exactly as the original."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nmp.contract.geometry import BevSpec
from nmp.interop.nuscenes import import_nuscenes
from nmp.model import NMPModel
from nmp.model.checkpoints import save_checkpoint
from nmp.model.testing import tiny_config


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Untrained tiny models on the full 60 × 30 m grid sharing one encoder (as stage 2 freezes it)."""
    folder = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    models = {
        name: NMPModel(tiny_config(preset, bev=BevSpec()))
        for name, preset in (("stage1", "baseline"), ("baseline", "baseline"), ("nmp", "nmp"))
    }
    for m in models.values():
        m.encoder.load_state_dict(models["nmp"].encoder.state_dict())
        with torch.no_grad():  # logits spread around 0, so every class has cells on and off: IoU sees the GT
            m.decoder.head.weight.mul_(20.0)
            m.decoder.head.bias.zero_()
    return {name: save_checkpoint(folder / f"{name}.pt", m.eval()) for name, m in models.items()}


@pytest.fixture(scope="module")
def imported(exported: Path, version: str, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("imported")
    import_nuscenes(exported, version, out, splits=["nmp"], progress=False)
    return out / "nmp" / "boston-seaport"


def _eval(data: Path, checkpoints: dict[str, Path], out: Path) -> dict:
    from nmp.training.eval_cli import main

    args = ["--data", str(data), "--out", str(out), "--cache", str(out / "cache"), "--no-progress", "--threads", "1"]
    for name, path in checkpoints.items():
        args += [f"--{name}", str(path)]
    assert main(args) == 0
    levels = json.loads((out / "metrics.json").read_text())["levels"]
    for level in levels.values():
        level.pop("seconds")
    return levels


def test_nmp_eval_gives_the_same_miou(sim_dataset: Path, imported: Path, checkpoints, tmp_path: Path):
    original = _eval(sim_dataset, checkpoints, tmp_path / "a")
    back = _eval(imported, checkpoints, tmp_path / "b")
    assert back == original
    methods = original["exact"]["methods"]
    assert all(methods[m]["miou"] > 0 for m in ("base", "baseline", "nmp"))  # something was scored


def _replay(scene: Path, checkpoint: Path, out: Path) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "nmp.client.cli",
        "replay",
        str(scene),
        "--out",
        str(out / "run"),
        "--store",
        str(out / "store"),
        "--no-pictures",
        "--checkpoint",
        str(checkpoint),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "run" / "summary.json").read_text())["metrics"]


def test_nmp_client_replay_gives_the_same_miou(sim_dataset: Path, imported: Path, checkpoints, tmp_path: Path):
    rel = json.loads((sim_dataset / "splits.json").read_text())["test"][0]
    name = Path(rel).parent.name
    original = _replay(sim_dataset / rel, checkpoints["nmp"], tmp_path / "a")
    back = _replay(imported / f"../../scenes/{name}/scene.json", checkpoints["nmp"], tmp_path / "b")
    assert back == original and "miou" in original
