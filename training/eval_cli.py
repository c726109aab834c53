"""``nmp-eval``: baseline vs +NMP of every trained base model, chronologically, prior starting empty.

    nmp-eval --config configs/full.toml [--out-dir DIR] [--base NAME ...]

Needs the finished stage-1 and stage-2 runs of the config (``nmp-train all`` or ``stage1`` + ``stage2``).
Writes ``metrics.json``, ``results.md`` and the plots to ``<out_dir>/results`` and prints the table.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from training.cli import add_common_arguments, config_from_args
from training.config import ConfigError

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="nmp-eval", description=__doc__.splitlines()[0])
    add_common_arguments(ap)
    ap.add_argument("--base", action="append", help="only this base model (repeatable; default: all in the config)")
    args = ap.parse_args(argv)
    from training.evaluate import evaluate_experiment
    from training.report import markdown_table, write_results

    try:
        config = config_from_args(args)
        results = evaluate_experiment(config, bases=args.base, progress=not args.no_progress)
    except (ConfigError, FileNotFoundError, KeyError) as exc:
        print(f"nmp-eval: {exc}", file=sys.stderr)
        return 2
    files = write_results(results, config.results_dir)
    print(markdown_table(results))
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
