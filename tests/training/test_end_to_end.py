"""The tiny configuration end to end: render a dataset, both stages for both encoders, evaluation, shipping.

Checks that the outputs exist and are well-formed, not what the metrics are (a CI-sized run
learns little).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from model import load_checkpoint
from training.cli import main as nmp_train
from training.config import load_config
from training.eval_cli import main as nmp_eval
from training.features import encoder_digest
from training.stage1 import train_stage1
from training.state import Run

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    """``configs/tiny.toml`` rewritten to put everything under a temporary folder; returns (config, out)."""
    out = tmp_path_factory.mktemp("train-tiny")
    text = (REPO / "configs" / "tiny.toml").read_text()
    text = text.replace('out_dir = "out/train-tiny"', f'out_dir = "{out}"\nship_dir = "{out / "ship"}"')
    text = text.replace('path = "out/train-tiny/data"', f'path = "{out / "data"}"')
    text = text.replace('"examples/straight-road/world.json"', f'"{REPO / "examples/straight-road/world.json"}"')
    text = re.sub(
        r'(\[\[bases\]\]\nname = "geometric")', r'\1\nship_baseline_as = "geo-base.pt"\nship_nmp_as = "nmp.pt"', text
    )
    config = out / "tiny.toml"
    config.write_text(text)
    assert nmp_train(["all", "--config", str(config), "--no-progress"]) == 0  # its wall time: timings.json
    return config, out


def test_results_are_written_and_well_formed(tiny) -> None:
    _, out = tiny
    results = out / "results"
    metrics = json.loads((results / "metrics.json").read_text())
    assert set(metrics["datasets"]) == {"straight"}
    per_base = metrics["datasets"]["straight"]
    assert set(per_base) == {"geometric", "lss"}
    for r in per_base.values():
        assert set(r["methods"]) == {"baseline", "nmp", "nmp_empty_prior"}
        assert r["scored_frames"] > 0 and r["replayed_frames"] > r["scored_frames"]
        for s in r["methods"].values():
            assert set(s) == {"iou_divider", "iou_crossing", "iou_boundary", "miou", "frames"}
        assert [int(k) for k in r["by_traversals"]] == [0, 1, 2]  # 3 traversals per area
        assert set(r["gain"]) == {"iou_divider", "iou_crossing", "iou_boundary", "miou"}
        # The controlled C2 curve: the last traversal after 0, 1, 2 earlier ones; the baseline on the same frames.
        curve = r["by_prior_traversals"]
        assert {"0", "1", "2", "baseline", "nmp_empty_prior"} == set(curve)
        assert len({curve[k]["nmp"]["frames"] for k in "012"} | {curve["baseline"]["frames"]}) == 1
    assert {"stage 1 geometric", "stage 2 lss", "evaluation", "total"} <= set(metrics["timings"])
    table = (results / "results.md").read_text()
    assert "| geometric | +NMP |" in table and "| lss | gain of +NMP |" in table and "Controlled (C2)" in table
    for png in ("miou_vs_traversals_straight.png", "miou_vs_prior_traversals_straight.png", "per_class_straight.png"):
        assert (results / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "pipeline.log").is_file() and (out / "runs" / "lss-stage2" / "train.log").is_file()


def test_checkpoints_are_trained_share_the_frozen_encoder_and_ship(tiny) -> None:
    _, out = tiny
    for base in ("geometric", "lss"):
        stage1 = load_checkpoint(out / "runs" / f"{base}-stage1" / "model.pt")
        stage2 = load_checkpoint(out / "runs" / f"{base}-stage2" / "model.pt")
        assert stage1.meta.trained and stage2.meta.trained
        assert not stage1.config.uses_prior and stage2.config.uses_prior
        assert stage2.config.encoder == base
        assert encoder_digest(stage1.model) == encoder_digest(stage2.model)
    ship = out / "ship"
    assert sorted(p.name for p in ship.iterdir()) == ["MODEL_CARD.md", "geo-base.pt", "nmp.pt"]
    assert load_checkpoint(ship / "nmp.pt").meta.trained
    assert "| geometric | +NMP |" in (ship / "MODEL_CARD.md").read_text()


def test_rerun_resumes_instead_of_retraining(tiny) -> None:
    config_path, out = tiny
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")}
    assert nmp_train(["stage1", "--config", str(config_path), "--no-progress"]) == 0
    assert nmp_train(["stage2", "--config", str(config_path), "--no-progress", "--base", "lss"]) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.pt")} == before


def test_nmp_eval_reproduces_the_metrics(tiny) -> None:
    config_path, out = tiny
    first = json.loads((out / "results" / "metrics.json").read_text())
    assert nmp_eval(["--config", str(config_path), "--no-progress"]) == 0
    second = json.loads((out / "results" / "metrics.json").read_text())
    for base in ("geometric", "lss"):
        assert first["datasets"]["straight"][base]["methods"] == second["datasets"]["straight"][base]["methods"]


def test_a_run_killed_after_an_epoch_resumes_to_the_same_weights(tiny, tmp_path, monkeypatch) -> None:
    config_path, out = tiny
    config = load_config(config_path, out_dir=str(tmp_path / "again"))
    base = config.base("geometric")
    # Share the rendered dataset; train stage 1 again in a fresh folder, "killed" after its first epoch.
    real_end_epoch = Run.end_epoch

    def end_epoch_then_die(self, epoch, *args, **kwargs):
        real_end_epoch(self, epoch, *args, **kwargs)
        if epoch == 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(Run, "end_epoch", end_epoch_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_stage1(config, base, progress=False)
    monkeypatch.setattr(Run, "end_epoch", real_end_epoch)
    resumed = load_checkpoint(train_stage1(config, base, progress=False)).model.state_dict()
    uninterrupted = load_checkpoint(out / "runs" / "geometric-stage1" / "model.pt").model.state_dict()
    for name, t in uninterrupted.items():
        torch.testing.assert_close(resumed[name], t, msg=name)
