"""``nmp-train``: train the base models and their NMP fusion from a TOML experiment file.

Subcommands::

    nmp-train all    --config configs/full.toml     data → stage 1 → stage 2 → evaluation → results, checkpoints
    nmp-train data   --config configs/full.toml     render the datasets the config names (if missing)
    nmp-train stage1 --config configs/full.toml [--base geometric]
    nmp-train stage2 --config configs/full.toml [--base geometric]

Every step resumes: finished runs are skipped, an interrupted one continues from its last epoch.
Parsing only: the work is in :mod:`training.pipeline`, :mod:`training.stage1`, :mod:`training.stage2`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from training.config import ConfigError, ExperimentConfig, load_config
from training.state import StaleRunError

__all__ = ["add_common_arguments", "config_from_args", "main"]


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="experiment TOML file (configs/tiny.toml, full.toml)")
    p.add_argument("--out-dir", type=Path, help="override out_dir of the config (runs, features, results)")
    p.add_argument("--threads", type=int, help="torch intra-op threads (overrides the config)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    config = load_config(args.config, out_dir=args.out_dir, threads=args.threads)
    if config.threads:
        torch.set_num_threads(config.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    return config


def _bases(config: ExperimentConfig, name: str | None):
    return config.bases if name is None else [config.base(name)]


def _cmd_all(args: argparse.Namespace) -> int:
    from training.pipeline import run_all
    from training.report import markdown_table

    config = config_from_args(args)
    results = run_all(config, progress=not args.no_progress, command=" ".join(["nmp-train", *args.argv]))
    print(markdown_table(results))
    print(f"results in {config.results_dir}")
    return 0


def _cmd_data(args: argparse.Namespace) -> int:
    from training.pipeline import ensure_data

    config = config_from_args(args)
    for data in [config.data, *config.eval.heldout]:
        print(ensure_data(data, log=logging.getLogger("nmp.data")))
    return 0


def _cmd_stage(args: argparse.Namespace) -> int:
    from training.stage1 import train_stage1
    from training.stage2 import train_stage2

    config = config_from_args(args)
    train = train_stage1 if args.command == "stage1" else train_stage2
    for base in _bases(config, args.base):
        print(train(config, base, progress=not args.no_progress))
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="nmp-train",
        description="Train NMP base models (stage 1) and their prior fusion (stage 2) from a TOML experiment file.",
    )
    sub = ap.add_subparsers(dest="command", required=True)
    a = sub.add_parser("all", help="the whole experiment: data, both stages for every base model, evaluation")
    add_common_arguments(a)
    a.set_defaults(run=_cmd_all)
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
        s.set_defaults(run=_cmd_stage)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    try:
        return args.run(args)
    except (ConfigError, FileNotFoundError, KeyError, StaleRunError) as exc:
        print(f"nmp-train {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
