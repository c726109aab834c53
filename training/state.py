"""What makes a run reproducible and resumable: seeds, the per-epoch training state, the log file.

A run folder holds ``state.pt`` (model + optimiser + scheduler + the next epoch, written
atomically after every epoch), ``train.log`` and, when the run is complete, ``model.pt`` (an
ordinary :func:`model.save_checkpoint` file).  Every epoch re-seeds from ``(seed, epoch)``, so a
run resumed after epoch ``k`` continues exactly as the uninterrupted run would have.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "Run",
    "StaleRunError",
    "epoch_rng",
    "load_state",
    "run_logger",
    "save_state",
    "seed_everything",
    "warmup_cosine",
]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def epoch_rng(seed: int, epoch: int, stream: int = 0) -> np.random.Generator:
    """A generator that depends only on ``(seed, epoch, stream)``; also re-seeds torch for the epoch."""
    rng = np.random.default_rng([seed, epoch, stream])
    torch.manual_seed(int(rng.integers(2**31)))
    return rng


def warmup_cosine(optimizer: torch.optim.Optimizer, warmup: int, total: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 5 % of the peak at ``total`` steps."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def save_state(path: Path, **state: Any) -> None:
    """``torch.save`` to a temp file, then rename: a kill mid-write leaves the previous state."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_state(path: Path) -> dict[str, Any] | None:
    return torch.load(path, map_location="cpu", weights_only=False) if path.is_file() else None


def run_logger(name: str, log_file: Path) -> logging.Logger:
    """A logger that appends to ``log_file`` (and, through the root handlers, to the console)."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    logger = logging.getLogger(f"nmp.{name}")
    logger.setLevel(logging.INFO)
    for h in list(logger.handlers):
        if isinstance(h, logging.FileHandler) and Path(h.baseFilename) == log_file.resolve():
            return logger
    handler = logging.FileHandler(log_file)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger.addHandler(handler)
    return logger


# Settings that say which code trained a run (training/stage1.py `stage1_settings`): a change retrains.
CODE_KEYS = {"code", "data_code"}


class StaleRunError(RuntimeError):
    """A run folder holds a run of different settings than the config asks for."""


class Run:
    """One resumable training run in ``folder``: per-epoch state, the log, the final checkpoint.

    ``resume`` loads ``state.pt`` into the model/optimiser/scheduler and returns the next epoch
    (0 for a fresh run); ``end_epoch`` saves it; ``done`` says whether ``model.pt`` exists.
    """

    def __init__(self, folder: Path, name: str, settings: dict[str, Any] | None = None) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.log = run_logger(name, self.folder / "train.log")
        self.state_path = self.folder / "state.pt"
        self.model_path = self.folder / "model.pt"
        if settings is not None:
            self._check_settings(settings)

    def _check_settings(self, settings: dict[str, Any]) -> None:
        """Refuse to resume (or reuse) a run made with other settings: that would mix two experiments.

        A run whose settings differ only in the code digests (:data:`CODE_KEYS`) was trained by older code: its
        weights move to ``superseded/`` (the previous ones there are replaced) and the run starts again.
        """
        path = self.folder / "settings.json"
        text = json.dumps(settings, indent=1, sort_keys=True, default=str)
        if path.is_file() and path.read_text() != text:
            old = json.loads(path.read_text())
            changed = sorted(k for k in set(old) | set(settings) if old.get(k) != json.loads(text).get(k))
            if not set(changed) <= CODE_KEYS:
                raise StaleRunError(
                    f"{self.folder} was made with other settings (changed: {', '.join(changed)}); "
                    "delete that folder or choose another out_dir"
                )
            self._supersede(changed)
        path.write_text(text)

    def _supersede(self, changed: list[str]) -> None:
        aside = self.folder / "superseded"
        shutil.rmtree(aside, ignore_errors=True)
        aside.mkdir()
        for name in ("state.pt", "model.pt", "settings.json"):  # the log goes on: it tells the story
            if (self.folder / name).exists():
                os.replace(self.folder / name, aside / name)
        self.log.warning("the code changed (%s): retraining; the old run is in %s", ", ".join(changed), aside)

    @property
    def done(self) -> bool:
        return self.model_path.is_file()

    def resume(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any) -> tuple[int, dict]:
        state = load_state(self.state_path)
        if state is None:
            return 0, {}
        model.load_state_dict(state["model"], strict=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        self.log.info("resumed from %s at epoch %d", self.state_path, state["epoch"])
        return int(state["epoch"]), dict(state.get("history", {}))

    def end_epoch(
        self, epoch: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, history: dict
    ) -> None:
        save_state(
            self.state_path,
            epoch=epoch + 1,
            model=model.state_dict(),
            optimizer=optimizer.state_dict(),
            scheduler=scheduler.state_dict(),
            history=history,
        )
