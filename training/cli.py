"""``nmp-train``: the paper's tables on our data, and the training steps one by one, from a TOML experiment file.

Subcommands::

    nmp-train paper  --config configs/paper.toml [--table table1 ...]   make results/paper/<table>/ (resumable)
    nmp-train paper  --config configs/paper.toml --table change --variant no-confidence --base geometric
                     only the main rows and that variant of one base train; the rest from their steps (partial)
    nmp-train status --config configs/paper.toml [--table table3]       per table: current? the steps still to run
    nmp-train carry  --config configs/paper.toml [--variant NAME]       this machine's runs into results/ (to commit)
    nmp-train release --config configs/paper.toml                      the chosen checkpoints into model/checkpoints/
    nmp-train all    --config configs/paper.toml                        every table (= make paper)
    nmp-train data   --config configs/paper.toml                        render the datasets the config names
    nmp-train stage1 --config configs/paper.toml [--base geometric]
    nmp-train stage2 --config configs/paper.toml [--base geometric] [--preset baseline] [--seed 1]

Every step resumes: finished runs, evaluations and current tables are skipped, an interrupted run
continues from its last epoch.  ``paper`` and ``all`` write under the config's ``results_dir`` (and its ``out_dir``)
only; ``release`` is the one command that writes into the product.  The table names are the registry's
(:mod:`training.tables`).  Parsing only: the work is in :mod:`training.pipeline` and :mod:`training.release`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from nmp.training.config import ConfigError, ExperimentConfig, load_config
from nmp.training.release import ReleaseError
from nmp.training.state import StaleRunError

__all__ = ["add_common_arguments", "config_from_args", "main"]


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", type=Path, required=True, help="experiment TOML file (configs/paper.toml, configs/tiny.toml)"
    )
    p.add_argument("--out-dir", type=Path, help="override out_dir of the config (runs, features, results)")
    p.add_argument("--threads", type=int, help="torch intra-op threads (overrides the config)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")


def add_seeds_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--seeds", type=int, nargs="+", metavar="SEED", help="only these stage-2 seeds (overrides [paper] seeds)"
    )


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    config = load_config(args.config, out_dir=args.out_dir, threads=args.threads, seeds=getattr(args, "seeds", None))
    if config.threads:
        torch.set_num_threads(config.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    return config


def _bases(config: ExperimentConfig, name: str | None):
    return config.bases if name is None else [config.base(name)]


def _cmd_tables(args: argparse.Namespace) -> int:
    from nmp.training.pipeline import run_tables

    config = config_from_args(args)
    tables = getattr(args, "table", None)
    made = run_tables(
        config,
        tables,
        progress=not args.no_progress,
        command=" ".join(["nmp-train", *args.argv]),
        partial=getattr(args, "partial", False),
        variants=getattr(args, "variant", None),
        bases=getattr(args, "base", None),
    )
    for table, record in made.items():
        print(f"{table}: {config.results_dir / table / 'results.md'}")
        print("\n".join(record.get("targets", [])))
    return 0


def _cmd_release(args: argparse.Namespace) -> int:
    from nmp.training.release import release

    config = config_from_args(args)
    for name, what in release(config).items():
        print(f"{config.ship_dir / name}: {what}")
    print(f"{config.ship_dir / 'MODEL_CARD.md'}: written from {config.results_dir / 'table1' / 'results.json'}")
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from nmp.training.pipeline import code_digest, table_status

    config = config_from_args(args)
    print(f"experiment {config.name}, code digest {code_digest()}: what `make paper` would still make")
    for table, status in table_status(config, args.table).items():
        missing = status["missing_steps"]
        todo = f"steps to run ({len(missing)}): {', '.join(missing)}" if missing else "every step made: to write"
        print(f"{table:8} {'current' if status['current'] else todo}")
    return 0


def _cmd_carry(args: argparse.Namespace) -> int:
    from nmp.training.pipeline import carry_runs

    config = config_from_args(args)
    carried = carry_runs(config, args.variant)
    for run in carried:
        finished = (run / "model.pt").is_file()
        print(f"{run}: {'finished' if finished else 'unfinished (its last epoch)'}")
    print(f"{len(carried)} runs carried; commit them with the steps (git add {config.results_dir})")
    return 0


def _cmd_data(args: argparse.Namespace) -> int:
    from nmp.training.pipeline import ensure_data

    config = config_from_args(args)
    for data in [config.data, *config.train_also, *config.eval.heldout, *config.eval.changing]:
        print(ensure_data(data, log=logging.getLogger("nmp.data")))
    return 0


def _cmd_stage(args: argparse.Namespace) -> int:
    from nmp.training.stage1 import train_stage1
    from nmp.training.stage2 import train_stage2

    config = config_from_args(args)
    for base in _bases(config, args.base):
        if args.command == "stage1":
            print(train_stage1(config, base, progress=not args.no_progress))
        else:
            print(train_stage2(config, base, preset=args.preset, seed=args.seed, progress=not args.no_progress))
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="nmp-train",
        description="Train NMP base models (stage 1) and their prior fusion (stage 2) from a TOML experiment file.",
    )
    sub = ap.add_subparsers(dest="command", required=True)
    from nmp.training.tables import names

    p = sub.add_parser("paper", help="the paper tables into results_dir (results/paper/<table>/), skips current ones")
    add_common_arguments(p)
    add_seeds_argument(p)
    p.add_argument("--table", action="append", choices=names(), help="only this table (repeatable; default: all)")
    p.add_argument(
        "--partial",
        action="store_true",
        help="write the tables from the evaluation steps already made (train and evaluate nothing)",
    )
    p.add_argument(
        "--variant",
        action="append",
        help="train and evaluate only this [[paper.variants]] name besides the main config (repeatable); "
        "the other variants' rows come from their steps, as with --partial",
    )
    p.add_argument(
        "--base", action="append", help="train and evaluate only this base model (repeatable); the rest as --variant"
    )
    p.set_defaults(run=_cmd_tables)
    st = sub.add_parser("status", help="per table: current or not, and the steps still to run; trains nothing")
    add_common_arguments(st)
    add_seeds_argument(st)
    st.add_argument("--table", action="append", choices=names(), help="only this table (repeatable; default: all)")
    st.set_defaults(run=_cmd_status)
    c = sub.add_parser(
        "carry", help="copy this machine's runs, finished or not, to results_dir/runs/ to commit before it goes away"
    )
    add_common_arguments(c)
    c.add_argument("--variant", action="append", help="only the main config's runs and this variant's (repeatable)")
    c.set_defaults(run=_cmd_carry)
    r = sub.add_parser(
        "release", help="copy the chosen checkpoints into ship_dir (model/checkpoints/) and write their model card"
    )
    add_common_arguments(r)
    r.set_defaults(run=_cmd_release)
    a = sub.add_parser("all", help="every table of the config: data, both stages, evaluations (= paper)")
    add_common_arguments(a)
    a.set_defaults(run=_cmd_tables)
    d = sub.add_parser("data", help="render the datasets the config names, if missing")
    add_common_arguments(d)
    d.set_defaults(run=_cmd_data)
    for name, text in (
        ("stage1", "train base models (encoder + decoder) on single frames"),
        ("stage2", "freeze the encoder; train PE + C2P + ConvGRU + decoder on multi-traversal sequences"),
    ):
        s = sub.add_parser(name, help=text)
        add_common_arguments(s)
        s.add_argument("--base", help="only this base model (a name in [[bases]])")
        if name == "stage2":
            s.add_argument("--preset", help="fusion preset (model.PRESETS; 'baseline' = the matched baseline)")
            s.add_argument("--seed", type=int, help="stage-2 seed (default: the config's seed)")
        s.set_defaults(run=_cmd_stage)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    try:
        return args.run(args)
    except (ConfigError, FileNotFoundError, KeyError, StaleRunError, ReleaseError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc  # str(KeyError) adds quotes
        print(f"nmp-train {args.command}: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
