"""``nmp-eval``: score a base model, its matched baseline and +NMP on a dataset folder, chronologically.

    nmp-eval --data out/data/berlin [--areas all] [--base geometric]
             [--stage1 PT] [--baseline PT] [--nmp PT] [--pose-error 0.5 0.5] [--seed 0] [--out DIR]

No training config needed: checkpoints by path (default: the shipped ones of ``--base``, see
``model/checkpoints/MODEL_CARD.md``) and a dataset folder in the ``nmp-sim dataset`` layout.
Writes ``metrics.json`` and ``results.md`` to ``--out`` and prints the table.  The encoder's
features are cached under ``--cache`` (rebuilt when the encoder or the frames differ).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from nmp.model.checkpoints import CHECKPOINT_DIR

__all__ = ["SHIPPED", "main"]

SHIPPED = {
    "geometric": ("geometric-base.pt", "geometric-baseline.pt", "nmp.pt"),
    "lss": ("lss-base.pt", "lss-baseline.pt", "lss-nmp.pt"),
}
"""Shipped (stage 1, matched baseline, +NMP) files per base model, as configs/paper.toml names them."""


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="nmp-eval", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset folder (nmp-sim dataset layout)")
    ap.add_argument(
        "--areas",
        choices=("test", "all"),
        default="test",
        help="score the geography split's test areas (default), or every later traversal of every area "
        "(for a city no training data came from)",
    )
    ap.add_argument("--base", choices=sorted(SHIPPED), default="geometric", help="which shipped models by default")
    for name, what in (("stage1", "stage-1 base model"), ("baseline", "matched baseline"), ("nmp", "+NMP model")):
        ap.add_argument(f"--{name}", type=Path, help=f"{what} checkpoint (default: the shipped one of --base)")
    ap.add_argument(
        "--pose-error",
        nargs=2,
        type=float,
        action="append",
        metavar=("M", "DEG"),
        help="localisation error level (sim.localization.PoseError.level; repeatable; default: exact only)",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the localisation error draws")
    ap.add_argument("--out", type=Path, default=Path("out/eval"), help="where metrics.json and results.md go")
    ap.add_argument("--cache", type=Path, default=Path(".nmp/eval-cache"), help="encoder feature caches")
    ap.add_argument("--threads", type=int, help="torch intra-op threads")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (progress lines still logged)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    from nmp.sim.localization import PoseError
    from nmp.training.data import SimDataset
    from nmp.training.evaluate import ModelSet, OutOfOrderError, evaluate_models
    from nmp.training.features import FeatureCache, encoder_digest
    from nmp.training.report import evaluation_markdown

    if args.threads:
        torch.set_num_threads(args.threads)
    shipped = dict(zip(("stage1", "baseline", "nmp"), (CHECKPOINT_DIR / f for f in SHIPPED[args.base])))
    paths = {k: getattr(args, k) or v for k, v in shipped.items()}
    levels = [PoseError.level(m, d) for m, d in (args.pose_error or [(0.0, 0.0)])]
    try:
        for name, path in paths.items():
            if not path.is_file():
                hint = "" if getattr(args, name) else " (make paper ships it; or name a checkpoint with this option)"
                raise FileNotFoundError(f"--{name} {path}: no such checkpoint{hint}")
        models = ModelSet.load(paths["stage1"], paths["baseline"], paths["nmp"])
        dataset = SimDataset(args.data)
        areas = args.areas
        replay, scored = dataset.eval_scenes(areas)
        refs = dataset.frames(replay)
        key = hashlib.sha256(f"{args.data.resolve()}:{areas}".encode()).hexdigest()[:12]
        folder = args.cache / f"{args.data.name}-{key}-{encoder_digest(models.nmp)[:12]}"
        cache = FeatureCache.build(folder, models.nmp, dataset, refs, progress=not args.no_progress)
        results = evaluate_models(
            models, dataset, cache, refs, scored, pose_errors=levels, seed=args.seed, progress=not args.no_progress
        )
    except (FileNotFoundError, KeyError, OutOfOrderError, ValueError) as exc:
        print(f"nmp-eval: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"data": str(args.data), "areas": areas, "checkpoints": {k: str(v) for k, v in paths.items()}}
    (args.out / "metrics.json").write_text(json.dumps({**record, "levels": results}, indent=1, allow_nan=True))
    table = evaluation_markdown(results, f"nmp-eval {args.data} ({areas} areas, {len(refs)} frames, base {args.base})")
    (args.out / "results.md").write_text(table)
    print(table)
    print(f"wrote {args.out / 'metrics.json'}, {args.out / 'results.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
