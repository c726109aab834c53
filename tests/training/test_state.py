"""A run is reused only by the settings and the code that made it."""

from __future__ import annotations

from pathlib import Path

import pytest

from nmp.training.state import Run, StaleRunError


def _finish(run: Run, weights: bytes) -> None:
    run.model_path.write_bytes(weights)
    run.state_path.write_bytes(weights)


def test_a_run_of_other_code_is_set_aside_and_trained_again(tmp_path: Path) -> None:
    settings = {"seed": 0, "code": "aaaa", "data_code": "dddd"}
    _finish(Run(tmp_path, "t", settings), b"old weights")
    assert Run(tmp_path, "t", settings).done  # the same settings and code: reused
    run = Run(tmp_path, "t", {**settings, "code": "bbbb"})
    assert not run.done and not run.state_path.exists()  # trains from epoch 0
    assert (tmp_path / "superseded" / "model.pt").read_bytes() == b"old weights"
    assert "bbbb" in (tmp_path / "settings.json").read_text()
    _finish(run, b"new weights")
    Run(tmp_path, "t", {**settings, "code": "bbbb", "data_code": "eeee"})  # a renderer change: again
    assert (tmp_path / "superseded" / "model.pt").read_bytes() == b"new weights"  # only the last is kept
    assert "the code changed (data_code)" in (tmp_path / "train.log").read_text()


def test_a_run_of_other_settings_is_refused_and_left_alone(tmp_path: Path) -> None:
    _finish(Run(tmp_path, "u", {"seed": 0, "code": "aaaa"}), b"weights")
    with pytest.raises(StaleRunError, match="changed: code, seed"):
        Run(tmp_path, "u", {"seed": 1, "code": "bbbb"})
    assert (tmp_path / "model.pt").read_bytes() == b"weights" and not (tmp_path / "superseded").exists()


def test_a_run_from_before_the_code_was_recorded_is_trained_again(tmp_path: Path) -> None:
    _finish(Run(tmp_path, "v", {"seed": 0}), b"weights")
    assert not Run(tmp_path, "v", {"seed": 0, "code": "aaaa", "data_code": None}).done
