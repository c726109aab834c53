"""The whole experiment in order: data → stage 1 per base → stage 2 per base → evaluation → results, checkpoints.

Each step skips work that is already done (a complete dataset, a finished run, a valid feature
cache), so rerunning the command after an interruption resumes where it stopped.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch

from training.config import DataSpec, ExperimentConfig
from training.evaluate import evaluate_experiment
from training.report import write_model_card, write_results
from training.stage1 import train_stage1
from training.stage2 import train_stage2
from training.state import run_logger

__all__ = ["ensure_data", "run_all", "ship_checkpoints"]


def ensure_data(data: DataSpec, *, log=None) -> Path:
    """The dataset folder, rendered with ``nmp-sim dataset`` first if it is missing or incomplete."""
    if (data.path / "manifest.json").is_file():
        return data.path
    if data.generate is None:
        raise FileNotFoundError(f"dataset {data.path} is missing and the config has no [generate] section for it")
    from sim.cli import main as nmp_sim

    argv = data.generate.argv(data.path)
    if log is not None:
        log.info("generating dataset: nmp-sim %s", " ".join(argv))
    if data.path.exists():
        shutil.rmtree(data.path)  # an interrupted render: start it again
    if nmp_sim(argv) != 0:
        raise RuntimeError(f"nmp-sim {' '.join(argv)} failed")
    return data.path


def ship_checkpoints(config: ExperimentConfig, results: dict[str, Any], command: str) -> dict[str, str]:
    """Copy the trained checkpoints named in the config into ``ship_dir`` and write ``MODEL_CARD.md`` there."""
    if config.ship_dir is None:
        return {}
    config.ship_dir.mkdir(parents=True, exist_ok=True)
    shipped: dict[str, str] = {}
    for base in config.bases:
        for stage, name, what in (
            ("stage1", base.ship_baseline_as, f"{base.name} base model, no prior (the baseline)"),
            ("stage2", base.ship_nmp_as, f"{base.name} base model + NMP ({config.model.nmp_preset})"),
        ):
            if name:
                shutil.copyfile(config.run_dir(base.name, stage) / "model.pt", config.ship_dir / name)
                shipped[name] = what
    write_model_card(
        config.ship_dir / "MODEL_CARD.md", config=config, results=results, shipped=shipped, command=command
    )
    return shipped


def run_all(config: ExperimentConfig, *, progress: bool = True, command: str = "") -> dict[str, Any]:
    """Run every step; returns the results (also in ``<out_dir>/results``)."""
    if config.threads:
        torch.set_num_threads(config.threads)
    log = run_logger(f"{config.name}-pipeline", config.out_dir / "pipeline.log")
    command = command or " ".join(["nmp-train", *sys.argv[1:]])
    log.info("experiment %s: %s", config.name, command)
    timings: dict[str, float] = {}

    def timed(step: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        value = fn(*args, **kwargs)
        timings[step] = round(time.perf_counter() - t0, 1)
        log.info("%s: %.1f s", step, timings[step])
        return value

    for data in [config.data, *config.eval.heldout]:
        timed(f"data {data.name}", ensure_data, data, log=log)
    for base in config.bases:
        timed(f"stage 1 {base.name}", train_stage1, config, base, progress=progress)
    for base in config.bases:
        timed(f"stage 2 {base.name}", train_stage2, config, base, progress=progress)
    results = timed("evaluation", evaluate_experiment, config, progress=progress)
    timings["total"] = round(sum(timings.values()), 1)
    results["timings"] = timings
    results["threads"] = torch.get_num_threads()
    files = write_results(results, config.results_dir)
    shipped = ship_checkpoints(config, results, command)
    log.info("results: %s; shipped: %s", [str(f) for f in files], sorted(shipped))
    (config.results_dir / "timings.json").write_text(json.dumps(timings, indent=1))
    return results
