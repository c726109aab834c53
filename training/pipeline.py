"""``make paper``: the paper's tables on our data, each a resumable step that writes ``results/paper/<table>/``.

::

    data ─► stage 1 per base (shared) ─► stage 2 runs ─► evaluations (cached) ─► tables

The tables are the registry's (:mod:`training.tables`, one module each: its steps, rows, page and plots); this
module trains, evaluates and caches the steps they ask for, and writes each table under the config's
``results_dir``.  Nothing here writes into the product: ``nmp-train release`` (:mod:`training.release`) copies the
chosen checkpoints into ``model/checkpoints/`` and writes their model card.

Every step skips finished work: a complete dataset rendered by the current renderer, a finished run
trained by the current training code (``training.state.Run``, ``training/sources.py``), an
evaluation step whose inputs are unchanged (``results/paper/steps/*.json``, keyed by the runs'
settings, the data spec, the levels and the code digest), and a table whose ``results.json``
records the digest of the current config and code.  Steps and tables are small files meant to be
committed as they land, and so is each finished stage 1 (``results/paper/runs/``, about 1 MB) and
whatever ``nmp-train carry`` copies there before a machine goes away (:func:`carry_runs`): on a fresh
machine ``make paper`` then trains only what no committed step covers, resuming from a committed run
where its settings and training code are current, so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from nmp.model import PRESETS
from nmp.sim.localization import PoseError
from nmp.training import tables
from nmp.training.config import BaseModelSpec, DataSpec, ExperimentConfig
from nmp.training.data import SimDataset
from nmp.training.evaluate import ModelSet, evaluate_models
from nmp.training.features import FeatureCache
from nmp.training.report import paper_summary, write_table
from nmp.training.sources import CODE, ROOT, code_digest, dataset_digest, recipe_digest
from nmp.training.stage1 import stage1_settings, train_stage1
from nmp.training.stage2 import feature_folder, stage2_name, stage2_settings, train_stage2
from nmp.training.state import load_state, run_logger

__all__ = [
    "TABLES",
    "carry_runs",
    "code_digest",
    "config_digest",
    "ensure_data",
    "run_tables",
    "table_digest",
    "table_status",
    "write_summary",
]

# Every registered table, in the order `make paper` makes them (training.tables.Table.order).
TABLES = tables.names()

# Stage-2 settings that a model reading no prior (a matched baseline) trains the same without: train_stage2 uses them
# only to read and write the prior, and its random draws do not depend on them (blind_scenes draws once per traversal
# whatever the fraction; stale blocks are drawn only for a model that reads the prior).
PRIOR_ONLY = frozenset({"prior_dropout", "stale_prior", "pose_error"})


# Where `nmp-train release` copies the checkpoints to: no number depends on it.
_RELEASE_FIELDS = {"ship_dir": True, "bases": {"__all__": {"ship_base_as", "ship_baseline_as", "ship_nmp_as"}}}


def config_digest(config: ExperimentConfig) -> str:
    return hashlib.sha256(config.model_dump_json(exclude=_RELEASE_FIELDS).encode()).hexdigest()[:16]


def table_digest(config: ExperimentConfig, table: str) -> str:
    """What a table's numbers depend on: the config, the code that makes them, and which steps it is made of."""
    key = f"{table}:{config_digest(config)}:{code_digest()}:{recipe_digest()}"
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def git_commit() -> str:
    """The commit the code ran at (``+dirty`` when the sources differ from it)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", *CODE], cwd=ROOT, capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def ensure_data(data: DataSpec, *, log=None) -> Path:
    """The dataset folder, rendered with ``nmp-sim dataset`` first if it is missing or incomplete.

    A generated dataset is stamped with its spec and the renderer's code (``made_by.json``); when either
    differs it is rendered again, so no run trains on what older code drew.
    """
    stamp = data.path / "made_by.json"
    if (data.path / "manifest.json").is_file():
        if data.generate is None:
            return data.path
        if stamp.is_file() and json.loads(stamp.read_text()) == _made_by(data):
            return data.path
        if log is not None:
            log.info("dataset %s was rendered by another spec or renderer: rendering it again", data.path)
    if data.generate is None:
        raise FileNotFoundError(f"dataset {data.path} is missing and the config has no [generate] section for it")
    from nmp.interop.resco import ensure_world
    from nmp.sim.cli import load_world
    from nmp.sim.dataset import write_dataset

    if log is not None:
        log.info("generating dataset %s: world %s, %s", data.path, data.generate.world, data.generate.dataset)
    if data.path.exists():
        shutil.rmtree(data.path)  # an interrupted or stale render: start it again
    ensure_world(data.generate.world)  # a network converted from a package on first use (the validation cities)
    write_dataset(
        load_world(data.generate.world), data.path, data.generate.dataset, progress=False, workers=data.generate.workers
    )
    stamp.write_text(json.dumps(_made_by(data), indent=1, sort_keys=True))
    return data.path


def _made_by(data: DataSpec) -> dict[str, Any]:
    assert data.generate is not None
    return {"generate": data.generate.model_dump(mode="json", exclude={"workers"}), "code": dataset_digest()}


def _share(link: Path, target: Path) -> None:
    """``link`` → ``target`` (relative, so the out folder can move), unless ``link`` exists already."""
    if link.exists() or link.is_symlink():
        return
    link.parent.mkdir(parents=True, exist_ok=True)
    target.mkdir(parents=True, exist_ok=True)
    link.symlink_to(os.path.relpath(target, link.parent), target_is_directory=True)


def _settings_text(settings: dict[str, Any]) -> str:
    """A run's ``settings.json`` as :class:`training.state.Run` writes it."""
    return json.dumps(settings, indent=1, sort_keys=True, default=str)


def _progress(run: Path, settings: str) -> float:
    """How far the run in ``run`` is, if ``settings`` made it: ``inf`` finished, ``k`` after k epochs, else −1."""
    try:
        if (run / "settings.json").read_text() != settings:
            return -1
    except OSError:
        return -1
    if (run / "model.pt").is_file():
        return math.inf
    state = load_state(run / "state.pt")
    return -1 if state is None else int(state["epoch"])


def _carry(source: Path, target: Path, settings: str | None = None) -> bool:
    """Copy the run in ``source`` to ``target`` if ``settings`` made it (default: its own) and it is further on.

    Runs travel between a machine's ``out_dir/runs/`` and the committed ``results_dir/runs/``: a finished stage 1
    as it finishes (about 1 MB), anything else with ``nmp-train carry`` before a machine goes away (an unfinished
    run as its last epoch's ``state.pt``).  On a fresh machine a run is carried back before it would train, so it
    resumes instead of starting again — the longest (Table 3's widest range) take longer than a session.  The
    settings must be the ones asked for now, training digest included, so a run of older code is never taken.
    """
    if settings is None:
        try:
            settings = (source / "settings.json").read_text()
        except OSError:
            return False
    ahead = _progress(source, settings)
    if ahead < 0 or ahead <= _progress(target, settings):
        return False
    target.mkdir(parents=True, exist_ok=True)
    for name in ("model.pt", "state.pt"):
        (target / name).unlink(missing_ok=True)
    for name in ("settings.json", "model.pt" if ahead == math.inf else "state.pt"):  # the weights last
        tmp = target / f".{name}.tmp"
        shutil.copyfile(source / name, tmp)
        os.replace(tmp, target / name)
    return True


def _carried(config: ExperimentConfig, run: Path) -> Path:
    """Where the run folder ``run`` travels with the results (:func:`_carry`)."""
    return config.results_dir / "runs" / run.name


def _check_names(kind: str, asked: list[str] | None, known: list[str]) -> None:
    if asked is not None and set(asked) - set(known):
        raise KeyError(f"unknown {kind} {sorted(set(asked) - set(known))}; the config has {known}")


def _asked_for(config: ExperimentConfig, settings: str) -> bool:
    """Whether a run's ``settings.json`` is one that ``config`` asks for now: a stage 1 of one of its bases, or a
    stage 2 on one with any preset at the seed it records — so a run of the current code under an older config (a
    shorter stage 1, say) is not committed as if a fresh machine could resume it."""
    try:
        seed = json.loads(settings).get("stage2_seed")
    except (ValueError, AttributeError):  # a torn or foreign settings.json: nothing the config asks for
        return False
    for base in config.bases:
        if settings == _settings_text(stage1_settings(config, base)):
            return True
        if seed is not None and any(
            settings == _settings_text(stage2_settings(config, base, preset, seed)) for preset in PRESETS
        ):
            return True
    return False


def carry_runs(config: ExperimentConfig, variants: list[str] | None = None) -> list[Path]:
    """Copy every run in ``out_dir/runs/`` that the current config asks for (:func:`_asked_for`), finished or not, to
    ``results_dir/runs/`` (the main config's and the named variants', default all) to be committed; returns them."""
    _check_names("variants", variants, [v.name for v in config.paper.variants])
    carried = []
    chosen = [v for v in config.paper.variants if variants is None or v.name in variants]
    configs = [config, *(config.variant(v) for v in chosen)]
    if config.paper.capacity_control:  # Table 1's own control: its +NMP runs live under variants/capacity-control
        configs.append(config.capacity_control())
    for cfg in configs:
        for run in sorted((cfg.out_dir / "runs").glob("*")):
            made_by = run / "settings.json"
            if run.is_symlink() or not made_by.is_file():
                continue  # a run shared with the main config is carried there
            if not _asked_for(cfg, made_by.read_text()):
                continue  # older code or an older config: nothing would resume it
            if _carry(run, target := _carried(cfg, run)):
                carried.append(target)
    return carried


def _digest(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


class Pipeline:
    """One experiment's runs and evaluations, each computed once and cached on disk."""

    def __init__(
        self,
        config: ExperimentConfig,
        *,
        progress: bool = True,
        partial: bool = False,
        main: Pipeline | None = None,
        variants: frozenset[str] | None = None,
        bases: frozenset[str] | None = None,
    ) -> None:
        self.config = config
        self.main = main  # a variant's main experiment: the stage 1 they have in common is trained once
        self.progress = progress
        self.partial = partial  # assemble from the steps there are: train and evaluate nothing
        # only these variants and base models train and evaluate (None: all); the others' rows come from their steps
        self.run_variants = variants
        self.run_bases = bases
        self.missing: list[str] = []
        self.log = run_logger(f"{config.name}-pipeline", config.out_dir / "pipeline.log")
        self.timings: dict[str, float] = {}
        self.code = code_digest()
        self._control: Pipeline | None = None
        self._siblings: dict[str, Pipeline] = {}  # variants whose stage 1 others share (:meth:`_stage1_owner`)
        if main is None:
            tables.check_variants(config)  # a variant of a table that takes none fails now, not after training

    def timed(self, step: str, fn: Callable, *args, **kwargs):
        t0 = time.perf_counter()
        value = fn(*args, **kwargs)
        seconds = round(time.perf_counter() - t0, 1)
        self.timings[step] = round(self.timings.get(step, 0.0) + seconds, 1)
        if seconds > 1:
            self.log.info("%s: %.1f s", step, seconds)
        return value

    @property
    def datasets(self) -> list[DataSpec]:
        """The test sets of the tables: the main dataset's test areas and the held-out ones."""
        return [self.config.data, *self.config.eval.heldout]

    @property
    def validation(self) -> list[DataSpec]:
        """What every choice is made on, never a test set: the test areas of the ``[[train_also]]`` networks and the
        ``[[eval.validation]]`` networks that nothing trains on."""
        return [*(d.model_copy(update={"areas": "test"}) for d in self.config.train_also), *self.config.eval.validation]

    def validation_step(self, base: BaseModelSpec, seed: int) -> dict[str, dict[str, Any]]:
        """Per validation set, this pipeline's stage 1 / matched baseline / +NMP at exact poses (missing: left out)."""
        preset = self.config.model.nmp_preset
        out = {}
        for data in self.validation:
            if (res := self.evaluate(base, preset, seed, data, [PoseError()], False)) is not None:
                out[data.name] = res
        return out

    def data(self, data: DataSpec) -> Path:
        return self.timed(f"data {data.name}", ensure_data, data, log=self.log)

    def train_stage1(self, base: BaseModelSpec) -> Path:
        owner = self._stage1_owner(base)
        if owner is not self:
            # the main config's stage 1 or a sibling variant's: link its run and its frozen encoder's feature caches
            owner.train_stage1(owner.config.base(base.name))
            _share(self.config.run_dir(base.name, "stage1"), owner.config.run_dir(base.name, "stage1"))
            _share(self.config.out_dir / "features" / base.name, owner.config.out_dir / "features" / base.name)
            return self.run_path(base, "stage1")
        for data in (self.config.data, *self.config.train_also):
            self.data(data)
        settings = self._restore(base, "stage1", stage1_settings(self.config, base))
        path = self.timed(f"stage 1 {base.name}", train_stage1, self.config, base, progress=self.progress)
        run = self.config.run_dir(base.name, "stage1")
        _carry(run, _carried(self.config, run), settings)  # to be committed
        return path

    def _stage1_owner(self, base: BaseModelSpec) -> Pipeline:
        """Whose run this pipeline's stage 1 of ``base`` is: the main config's where the settings are the same; else,
        of the variants with these settings (config order), the first with it finished (here or committed), else the
        first. Variants that leave the main config only after a stage 1 of their own (the epochs table's stage-2
        rows on `stage1-4`'s) train it once between them, not once each."""
        main = self.main
        settings = stage1_settings(self.config, base)
        if main is None or stage1_settings(main.config, main.config.base(base.name)) == settings:
            return main or self
        same = [
            cfg
            for v in main.config.paper.variants
            if stage1_settings(cfg := main.config.variant(v), cfg.base(base.name)) == settings
        ]
        text = _settings_text(settings)

        def finished(cfg: ExperimentConfig) -> bool:  # its own run, not a link to another's
            run = cfg.run_dir(base.name, "stage1")
            return any(_progress(r, text) == math.inf and not r.is_symlink() for r in (run, _carried(cfg, run)))

        owner = next((cfg for cfg in same if finished(cfg)), same[0] if same else self.config)
        if owner.name == self.config.name:
            return self
        if owner.name not in main._siblings:
            main._siblings[owner.name] = Pipeline(
                owner, progress=self.progress, partial=self.partial, main=main, bases=self.run_bases
            )
        return main._siblings[owner.name]

    def _restore(self, base: BaseModelSpec, stage: str, settings: dict[str, Any]) -> str:
        """Carry the committed run of ``stage`` back if it is further on than this machine's; its settings text."""
        text = _settings_text(settings)
        run = self.config.run_dir(base.name, stage)
        if _carry(_carried(self.config, run), run, text):
            self.log.info("%s: carried back from %s (same settings and training code)", run, _carried(self.config, run))
        return text

    def stage2(self, base: BaseModelSpec, preset: str, seed: int) -> Path:
        main = self.main
        main_base = main.config.base(base.name) if main is not None else None
        if preset == "baseline" and main_base is not None and self._same_baseline(base, main, main_base, seed):
            # the prior-only settings differ at most: the main baseline is this one, trained once
            main.stage2(main_base, preset, seed)
            name = stage2_name(self.config, preset, seed)
            _share(
                self.config.run_dir(base.name, name),
                main.config.run_dir(base.name, stage2_name(main.config, preset, seed)),
            )
            return self.run_path(base, name)
        # A confidence-blend model builds on its matched baseline: this pipeline's, which a variant shares with its main
        baseline = None if preset == "baseline" else self.stage2(base, "baseline", seed)
        self._restore(base, stage2_name(self.config, preset, seed), stage2_settings(self.config, base, preset, seed))
        return self.timed(
            f"stage 2 {base.name} {preset} s{seed}",
            train_stage2,
            self.config,
            base,
            preset=preset,
            seed=seed,
            progress=self.progress,
            baseline_path=baseline,
        )

    def _same_baseline(self, base: BaseModelSpec, main: Pipeline, main_base: BaseModelSpec, seed: int) -> bool:
        """Whether this matched baseline is the main one: the same settings but the prior-only ones, and not yet
        trained apart (a run folder of its own, from before baselines were shared, is kept)."""
        link = self.config.run_dir(base.name, stage2_name(self.config, "baseline", seed))
        if link.exists() and not link.is_symlink():
            return False

        def settings(cfg: ExperimentConfig, b: BaseModelSpec) -> dict[str, Any]:
            s = stage2_settings(cfg, b, "baseline", seed)
            return {**s, "stage2": {k: v for k, v in s["stage2"].items() if k not in PRIOR_ONLY}}

        return settings(self.config, base) == settings(main.config, main_base)

    def run_path(self, base: BaseModelSpec, stage: str) -> Path:
        return self.config.run_dir(base.name, stage) / "model.pt"

    def evaluate(
        self, base: BaseModelSpec, preset: str, seed: int, data: DataSpec, levels: list[PoseError], controlled: bool
    ) -> dict[str, Any] | None:
        """Results of ``{stage 1, matched baseline of seed, preset of seed}`` on ``data`` (``None``: partial, missing).

        A step of its own: ``results_dir/steps/<base>-<preset>-s<seed>-<data>.json`` is keyed by what the
        numbers depend on (the runs' settings, the data, the levels, the code), not by checkpoint files, so a
        committed step is reused on a fresh machine without training its models again.
        """
        key = {
            **self._step_key(base, preset, seed, data),
            "levels": [e.model_dump() for e in levels],
            "controlled": controlled,
        }
        cached = self.config.results_dir / "steps" / f"{base.name}-{preset}-s{seed}-{data.name}.json"
        found = self._cached(cached, key, self._runs(base))
        if found is not None or not self._runs(base):
            return found
        models, dataset, refs, cache, scored = self._load_for_eval(base, preset, seed, data)
        result = self.timed(
            f"evaluate {base.name} {data.name}",
            evaluate_models,
            models,
            dataset,
            cache,
            refs,
            scored,
            pose_errors=levels,
            seed=seed,
            threshold=self.config.eval.threshold,
            far_m=self.config.eval.far_m,
            bands_m=self.config.eval.bands_m,
            controlled=controlled,
            progress=self.progress,
            desc=f"{base.name} {preset} s{seed} eval {data.name}",
        )
        for r in result.values():
            r.update(dataset=str(data.path), areas=data.areas, map_id=dataset.map_id)
        self._store(cached, key, result)
        self.log.info("evaluated %s %s s%d on %s", base.name, preset, seed, data.name)
        return result

    def evaluate_more(self, table: str, base: BaseModelSpec, preset: str, seed: int, data: DataSpec) -> Any:
        """A table's own evaluation of :meth:`evaluate`'s runs, ``steps/<table>-<base>-<preset>-s<seed>-<data>.json``.

        The table's :meth:`training.tables.Table.evaluate` scores them (vector AP, storage, the changing world).
        Cached like :meth:`evaluate`, by what the numbers depend on.
        """
        key = {**self._step_key(base, preset, seed, data), "table": table}
        cached = self.config.results_dir / "steps" / f"{table}-{base.name}-{preset}-s{seed}-{data.name}.json"
        found = self._cached(cached, key, self._runs(base))
        if found is not None or not self._runs(base):
            return found
        models, dataset, refs, cache, scored = self._load_for_eval(base, preset, seed, data)
        result = self.timed(
            f"{table} {base.name} {data.name}",
            tables.get(table).evaluate,
            models,
            dataset,
            cache,
            refs,
            scored,
            threshold=self.config.eval.threshold,
            progress=self.progress,
            desc=f"{base.name} {preset} s{seed} {table} {data.name}",
        )
        self._store(cached, key, result)
        self.log.info("%s: evaluated %s %s s%d on %s", table, base.name, preset, seed, data.name)
        return result

    # ---- steps: keys, the cache, what an evaluation loads --------------------------------------------------

    def _step_key(self, base: BaseModelSpec, preset: str, seed: int, data: DataSpec) -> dict[str, Any]:
        """What an evaluation's numbers depend on: the runs' settings, the data, the seed, the code."""
        cfg = self.config
        return {
            "runs": [
                stage1_settings(cfg, base),
                stage2_settings(cfg, base, "baseline", seed),
                stage2_settings(cfg, base, preset, seed),
            ],
            # a generated dataset is a function of its spec (sim.dataset renders it byte-identically)
            "data": {
                "name": data.name,
                "areas": data.areas,
                "generate": data.generate.model_dump(mode="json", exclude={"workers"}) if data.generate else None,
                "manifest": None if data.generate else _file_digest(data.path / "manifest.json"),
            },
            "seed": seed,
            "eval": cfg.eval.model_dump(mode="json", exclude={"heldout", "validation", "changing"}),
            "code": self.code,
        }

    def _runs(self, base: BaseModelSpec) -> bool:
        """Whether this pipeline trains and evaluates what ``base`` is missing (else the step stays missing)."""
        return not self.partial and (self.run_bases is None or base.name in self.run_bases)

    def _cached(self, path: Path, key: dict[str, Any], runs: bool) -> Any:
        """The step's stored result if its key is unchanged; else None (and, if it will not run, it is missing)."""
        if path.is_file():
            old = json.loads(path.read_text())
            if old.get("digest") == _digest(key):
                return old["levels"]
        if not runs:
            self.missing.append(path.stem)
        return None

    def _store(self, path: Path, key: dict[str, Any], result: Any) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        step = {"digest": _digest(key), "commit": git_commit(), "key": key, "levels": result}
        path.write_text(json.dumps(step, indent=1, default=str, allow_nan=True))

    def _load_for_eval(self, base: BaseModelSpec, preset: str, seed: int, data: DataSpec):
        """Train what is missing; the model set, the dataset, its replayed frames, their features, the scored scenes."""
        self.data(data)
        self.train_stage1(base)
        paths = (
            self.run_path(base, "stage1"),
            self.stage2(base, "baseline", seed),
            self.stage2(base, preset, seed),
        )
        models = ModelSet.load(*paths)
        dataset = SimDataset(data.path)
        replay, scored = dataset.eval_scenes(data.areas)
        refs = dataset.frames(replay)
        cache = self.timed(
            f"encode {base.name} {data.name}",
            FeatureCache.build,
            feature_folder(self.config, base.name, data.name, "eval"),
            models.nmp,
            dataset,
            refs,
            progress=self.progress,
            desc=f"{base.name} encoding {data.name} frames",
        )
        return models, dataset, refs, cache, scored

    # ---- tables -------------------------------------------------------------------------------------------

    @property
    def levels(self) -> list[PoseError]:
        return [PoseError.level(m, d) for m, d in self.config.paper.pose_errors]

    def controlled(self, data: DataSpec, seed: int) -> bool:
        """The controlled curve: on the main dataset, for the first seed."""
        cfg = self.config
        return cfg.eval.controlled_traversals and data is cfg.data and seed == cfg.paper.seeds[0]

    def configurations(self, table: str) -> Iterator[tuple[str, Pipeline, BaseModelSpec, dict[str, Any] | None]]:
        """The main config, then each variant of ``table``: ``(name, pipeline, base, results or None)``, first seed."""
        cfg = self.config
        for name, pipe in [("main", self), *((p.config.name, p) for p in self.variant_pipelines(table))]:
            base = pipe.config.base(cfg.paper.ablation_base)
            yield name, pipe, base, self.configuration_step(pipe, base, cfg.paper.seeds[0])
            if pipe is not self:
                self.absorb(pipe)

    def configuration_step(self, pipe: Pipeline, base: BaseModelSpec, seed: int) -> dict[str, Any] | None:
        """A configuration's evaluation at ``seed``: the main row is Table 1's own step; a variant's is scored at exact
        poses on its own data."""
        vc = pipe.config
        if pipe is self:
            return self.evaluate(base, vc.model.nmp_preset, seed, vc.data, self.levels, self.controlled(vc.data, seed))
        return pipe.evaluate(base, vc.model.nmp_preset, seed, vc.data, [PoseError()], False)

    def variant_pipelines(self, table: str) -> list[Pipeline]:
        """A pipeline for each ``[[paper.variants]]`` of ``table``, sharing this one's stage 1 where it is the same."""
        cfg = self.config
        return [
            Pipeline(
                cfg.variant(v),
                progress=self.progress,
                partial=self.partial or (self.run_variants is not None and v.name not in self.run_variants),
                main=self,
                bases=self.run_bases,
            )
            for v in cfg.paper.variants
            if v.table == table
        ]

    def capacity_control(self) -> Pipeline | None:
        """Table 1's capacity-matched control (:meth:`ExperimentConfig.capacity_control`): its own +NMP runs on this
        pipeline's stage 1 and matched baselines; None where the config has none."""
        if self.main is not None or not self.config.paper.capacity_control:
            return None
        if self._control is None:
            self._control = Pipeline(
                self.config.capacity_control(),
                progress=self.progress,
                partial=self.partial,
                main=self,
                bases=self.run_bases,
            )
        return self._control

    def absorb(self, pipe: Pipeline) -> None:
        """A variant's missing steps and timings are the table's."""
        self.missing += [f"{pipe.config.name}: {m}" for m in pipe.missing]
        self.timings.update({f"{pipe.config.name}: {k}": v for k, v in pipe.timings.items()})


def _table_done(path: Path, digest: str) -> bool:
    try:
        record = json.loads((path / "results.json").read_text())
        return record.get("digest") == digest and record.get("complete", True)
    except (OSError, ValueError):
        return False


def table_status(config: ExperimentConfig, names: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Per table: whether its ``results.json`` is current (``make paper`` skips it) and, if not, the evaluation
    steps the current code has not made yet (what it would train and evaluate).  Reads; trains and writes nothing."""
    pipe = Pipeline(config, progress=False, partial=True)
    status: dict[str, dict[str, Any]] = {}
    for table in names or TABLES:
        pipe.missing = []
        current = _table_done(config.results_dir / table, table_digest(config, table))
        if not current:
            tables.get(table).rows(pipe)
        status[table] = {"current": current, "missing_steps": list(dict.fromkeys(pipe.missing))}
    return status


def run_tables(
    config: ExperimentConfig,
    names: list[str] | None = None,
    *,
    progress: bool = True,
    command: str = "",
    partial: bool = False,
    variants: list[str] | None = None,
    bases: list[str] | None = None,
) -> dict[str, Any]:
    """Make each table (default: all) unless ``results_dir/<table>/results.json`` is current; returns them.

    Writes under ``results_dir`` (and the runs, features and logs under ``out_dir``), nowhere else.
    ``partial``: write each table from the evaluation steps that exist (marked ``complete: false``, with
    the missing steps named), training and evaluating nothing; a partial table is never taken as current.
    ``variants`` / ``bases``: train and evaluate only these ``[[paper.variants]]`` (the main config's rows
    still run) and base models; the rest is as with ``partial``.
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    names = list(TABLES) if names is None else names
    unknown = sorted(set(names) - set(TABLES))
    if unknown:
        raise KeyError(f"unknown tables {unknown}; have {list(TABLES)}")
    _check_names("variants", variants, [v.name for v in config.paper.variants])
    _check_names("bases", bases, [b.name for b in config.bases])
    command = command or " ".join(["nmp-train", *sys.argv[1:]])
    pipe = Pipeline(
        config,
        progress=progress,
        partial=partial,
        variants=None if variants is None else frozenset(variants),
        bases=None if bases is None else frozenset(bases),
    )
    pipe.log.info("experiment %s: %s (tables %s)", config.name, command, names)
    made: dict[str, Any] = {}
    for table in names:
        folder = config.results_dir / table
        digest = table_digest(config, table)
        if _table_done(folder, digest):
            pipe.log.info("%s is current (digest %s): skipped", table, digest)
            made[table] = json.loads((folder / "results.json").read_text())
            write_table(tables.get(table), made[table], folder)  # its numbers as they are, told by today's report
            continue
        t0 = time.perf_counter()
        pipe.timings, pipe.missing = {}, []
        data = tables.get(table).rows(pipe)
        if not data and (partial or pipe.missing):  # nothing yet: partial, or only other variants or bases ran
            pipe.log.info("%s: no evaluation step yet; nothing written", table)
            continue
        record = {
            "table": table,
            "digest": digest,
            "commit": git_commit(),
            "config": config.name,
            "config_digest": config_digest(config),
            "code_digest": code_digest(),
            "command": command,
            "seeds": config.paper.seeds[:1] if tables.get(table).first_seed_only else config.paper.seeds,
            "threads": torch.get_num_threads(),
            "seconds": round(time.perf_counter() - t0, 1),
            "timings": pipe.timings,
            "complete": not pipe.missing,
            "missing_steps": pipe.missing,
            "results": data,
        }
        write_table(tables.get(table), record, folder)
        made[table] = record
        pipe.log.info("%s written to %s in %.0f s", table, folder, record["seconds"])
    write_summary(config.results_dir)
    return made


def write_summary(results_dir: Path) -> Path | None:
    """``results_dir/summary.md``, the headline tables, from the tables there; None before Table 1."""
    records = {}
    for table in TABLES:
        try:
            records[table] = json.loads((results_dir / table / "results.json").read_text())
        except (OSError, ValueError):
            continue
    if "table1" not in records:
        return None
    path = results_dir / "summary.md"
    path.write_text(paper_summary(records))
    return path
