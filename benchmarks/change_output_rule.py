"""Would an output-side change detector close the change table's gap? A probe on the committed runs, not the product.

    .venv/bin/python benchmarks/change_output_rule.py [--config configs/paper.toml] [--base geometric] [--seed 0]
        [--data braunschweig-changing a10-motorway-changing braunschweig a10-motorway]

The default model's output blends the matched baseline's decoding ``b`` of the current view with the fusion's
``f`` by the prior's evidence (model.fusion.evidence).  A rule here changes only that output, never the prior
written back, so one replay of a dataset in time order scores every rule at once:

``add τ``        where the baseline is at least ``τ`` sure of paint, take ``max(f, b)``: the car sees what the
                 map lacks (a crossing painted, lanes moved, cones)
``add τ + rm ε`` as ``add 0.9``, and where the baseline is at most ``ε`` sure, ``min(f, b)``: the map's old
                 paint yields too (a crossing removed)

Printed per dataset: mIoU where nothing changed (the scored frames), and on the changed cells by traversals since the
change (``changed@0`` = the first drive on the new road), each with the matched baseline's beside it.  Choose on the
validation sets (the default ``--data``: the trained-on real networks' held-out areas, changed and unchanged) with
the change table's rule (training/tables/change.py, ``change_choice``); ``city2-changing`` and ``city0`` are the
test sets and only report a choice made without them.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch

from nmp.evaluation import ChangedCellsAccumulator
from nmp.evaluation.metrics import IoUAccumulator
from nmp.training.config import DataSpec, load_config
from nmp.training.evaluate import check_time_order, new_prior
from nmp.training.pipeline import Pipeline

Rule = tuple[float | None, float | None]  # (add above this logit, remove below this logit)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


RULES: dict[str, Rule] = {
    "blend": (None, None),
    **{f"add {t}": (_logit(t), None) for t in (0.7, 0.8, 0.9, 0.95)},
    **{f"add 0.9 + rm {e}": (_logit(0.9), _logit(e)) for e in (0.02, 0.05)},
}


def apply(rule: Rule, base: torch.Tensor, blend: torch.Tensor) -> torch.Tensor:
    add, remove = rule
    out = blend
    if add is not None:
        out = torch.where(base > add, torch.maximum(out, base), out)
    if remove is not None:
        out = torch.where(base < remove, torch.minimum(out, base), out)
    return out


def score(pipe: Pipeline, base_name: str, seed: int, data: DataSpec) -> dict[str, Any]:
    """Every rule's and the matched baseline's mIoU on ``data``, unchanged frames and changed cells."""
    base = pipe.config.base(base_name)
    models, dataset, refs, cache, scored = pipe._load_for_eval(base, pipe.config.model.nmp_preset, seed, data)
    check_time_order(dataset, refs)
    nmp = models.nmp
    if nmp.base_decoder is None:
        raise SystemExit("the +NMP model has no confidence blend: nothing for an output rule to act on")
    changes = dataset.changes or {}
    since = {r: r.traversal - changes[r.area]["traversal"] for r in refs if r.area in changes}
    changed: dict[tuple[str, int], ChangedCellsAccumulator] = defaultdict(ChangedCellsAccumulator)
    static: dict[str, IoUAccumulator] = defaultdict(IoUAccumulator)
    prior = new_prior(nmp)
    prior.reset()
    with torch.inference_mode():
        for ref in refs:
            current = torch.from_numpy(cache.features(ref).astype(np.float32))[None]
            pose = cache.pose(ref)
            out = nmp.step(current, torch.from_numpy(prior.read(dataset.map_id, pose))[None])
            prior.write(dataset.map_id, pose, out.prior_next[0].numpy())
            b = nmp.base_decoder(current)[0]  # the matched baseline's logits (frozen, as trained)
            j = since.get(ref, -1)
            mask = dataset.changed(ref) if j >= 0 else None
            logits = {"matched baseline": b, **{n: apply(r, b, out.logits[0]) for n, r in RULES.items()}}
            gt = cache.gt(ref)
            for name, value in logits.items():
                pred = (torch.sigmoid(value) > 0.5).numpy()
                if mask is not None and mask.any():
                    changed[(name, j)].add(pred, gt, mask)
                if ref.scene in scored:
                    static[name].add(pred, gt)
    rows = {}
    for name in ("matched baseline", *RULES):
        row = {"unchanged": round(static[name].miou(), 2)}
        for (n, j), acc in sorted(changed.items(), key=lambda kv: kv[0][1]):
            if n == name:
                row[f"changed@{j}"] = round(acc.summary()["miou"], 2)
        rows[name] = row
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--base", default="geometric")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--data", nargs="+", default=["braunschweig-changing", "a10-motorway-changing", "braunschweig", "a10-motorway"]
    )
    args = ap.parse_args()
    torch.set_num_threads(1)  # beside a training run; the replay is sequential anyway
    cfg = load_config(args.config)
    pipe = Pipeline(cfg, progress=False)
    named = {d.name: d for d in (cfg.data, *cfg.train_also, *cfg.eval.heldout, *cfg.eval.changing)}
    print(f"code digest {pipe.code}, config {args.config}, base {args.base}, seed {args.seed}")
    for name in args.data:
        t0 = time.perf_counter()
        rows = score(pipe, args.base, args.seed, named[name])
        cols = list(next(iter(rows.values())))
        print(f"\n{name} ({time.perf_counter() - t0:.0f} s)\n| rule | " + " | ".join(cols) + " |")
        print("|---" * (len(cols) + 1) + "|")
        for rule, row in rows.items():
            print(f"| {rule} | " + " | ".join(f"{row.get(c, float('nan')):.2f}" for c in cols) + " |")
        print("json " + json.dumps({name: rows}))


if __name__ == "__main__":
    main()
