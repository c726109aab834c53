"""``nmp-train release`` (``make release``): the chosen checkpoints of a finished ``make paper`` into the product.

The one step of the lab that writes outside an experiment's folders.  It copies the first stage-2 seed's runs
that each base names (``ship_base_as``, ``ship_baseline_as``, ``ship_nmp_as``) into the config's ``ship_dir``
(``model/checkpoints/`` for configs/paper.toml) and writes their ``MODEL_CARD.md`` from Table 1's record.  It
trains nothing: each run must be finished by the current settings and training code, on this machine
(``out_dir/runs``) or carried with the results (``results_dir/runs``), and Table 1 must be current and complete,
so that the card's numbers are those of the files beside it.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

from nmp.training.config import BaseModelSpec, ExperimentConfig
from nmp.training.pipeline import _carried, _progress, _settings_text, _table_done, table_digest
from nmp.training.report import write_model_card
from nmp.training.stage1 import stage1_settings
from nmp.training.stage2 import stage2_name, stage2_settings

__all__ = ["ReleaseError", "release"]


class ReleaseError(RuntimeError):
    """What a release still needs (a config without ``ship_dir``, a table or run still to make); nothing copied."""


def release(config: ExperimentConfig) -> dict[str, str]:
    """Copy the chosen checkpoints into ``ship_dir`` and write their model card; returns ``{file: what}``."""
    if config.ship_dir is None:
        raise ReleaseError(f"config {config.name!r} has no ship_dir: nothing to release into")
    table1 = config.results_dir / "table1"
    if not _table_done(table1, table_digest(config, "table1")):
        raise ReleaseError(f"{table1} is not current and complete: `make paper` (nmp-train paper --table table1) first")
    record = json.loads((table1 / "results.json").read_text())
    seed = config.paper.seeds[0]
    chosen: list[tuple[str, Path, str]] = []
    for base in config.bases:
        for preset, name, what in (
            (None, base.ship_base_as, f"{base.name} base model (stage 1), no prior"),
            ("baseline", base.ship_baseline_as, f"{base.name} matched baseline"),
            (config.model.nmp_preset, base.ship_nmp_as, f"{base.name} + NMP"),
        ):
            if name:
                chosen.append((name, _finished(config, base, preset, seed), f"{what} (seed {seed})"))
    # every run found before any is copied: a release is the whole set or nothing
    config.ship_dir.mkdir(parents=True, exist_ok=True)
    shipped: dict[str, str] = {}
    for name, source, what in chosen:
        shutil.copyfile(source, config.ship_dir / name)
        shipped[name] = what
    write_model_card(config.ship_dir / "MODEL_CARD.md", config=config, table1=record, shipped=shipped)
    return shipped


def _finished(config: ExperimentConfig, base: BaseModelSpec, preset: str | None, seed: int) -> Path:
    """The weights of the finished run of stage 1 (``preset`` None) or of stage 2 ``preset`` at ``seed``."""
    settings: dict[str, Any]
    if preset is None:
        stage, settings = "stage1", stage1_settings(config, base)
    else:
        stage, settings = stage2_name(config, preset, seed), stage2_settings(config, base, preset, seed)
    run = config.run_dir(base.name, stage)
    text = _settings_text(settings)
    for folder in (run, _carried(config, run)):
        if _progress(folder, text) == math.inf:
            return folder / "model.pt"
    raise ReleaseError(
        f"{run.name}: no finished run of the current settings and training code in {run.parent} or "
        f"{_carried(config, run).parent}: `make paper` trains it"
    )
