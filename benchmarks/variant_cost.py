"""What each ``[[paper.variants]]`` costs to train, against the main config: one training step per frame.

    .venv/bin/python benchmarks/variant_cost.py [--config configs/paper.toml] [--base geometric] [--iters 5]

A step is what stage 1 does per frame (encode 6 cameras at 128 × 352, fuse with an empty prior, decode,
backward, SGD update) on fresh weights of each configuration's shapes; the median of ``--iters`` steps
after one warm-up, and the ratio to the main config measured in the same run.  Stage 2 trains on cached
features, so its ratio is smaller than stage 1's; both grow with the number of BEV cells.  Use it to size a
variant before ``make paper`` trains it (if it is too slow, shrink the network, not the range).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from nmp.model import NMPModel
from nmp.model.testing import random_frame
from nmp.training.config import ExperimentConfig, load_config

REPO = Path(__file__).resolve().parents[1]


def step_seconds(config: ExperimentConfig, base: str, iters: int) -> float:
    model = NMPModel(config.model.nmp_config(config.base(base), config.model.nmp_preset)).train()
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-3)
    images, intrinsics, sensor2ego = random_frame(generator=torch.Generator().manual_seed(0))
    times = []
    for _ in range(iters + 1):
        t0 = time.perf_counter()
        current = model.encode(images, intrinsics, sensor2ego, image_size=(1600, 900))
        logits = model.step(current).logits
        logits.float().mean().backward()
        optimizer.step()
        optimizer.zero_grad()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "paper.toml")
    ap.add_argument("--base", default=None, help="base model (default: the config's paper.ablation_base)")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    config = load_config(args.config)
    base = args.base or config.paper.ablation_base
    rows = [("main", config), *((v.name, config.variant(v)) for v in config.paper.variants)]
    reference = None
    print(f"{'configuration':<16} {'BEV cells':>10} {'ms / frame':>11} {'× main':>7}")
    for name, cfg in rows:
        seconds = step_seconds(cfg, base, args.iters)
        reference = reference or seconds
        bev = cfg.model.nmp_config(cfg.base(base), "baseline").bev
        print(f"{name:<16} {f'{bev.width}×{bev.height}':>10} {seconds * 1000:>11.0f} {seconds / reference:>7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
