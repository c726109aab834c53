"""Per-frame CPU latency of each base model vs base + NMP fusion on the same inputs (acceptance C4).

    .venv/bin/python benchmarks/model_latency.py [--config configs/paper.toml] [--iters 20] [--threads N]

The architectures are the ones an experiment config trains and ships (default ``configs/paper.toml``):
6 cameras at the dataset's image size, the config's BEV, C and fusion sizes; the shipped
checkpoints (the config's ``ship_dir``) when they are there, else fresh weights of the same shapes.
For every base model, the baseline (encoder → decoder) and base + NMP (encoder → PE + C2P +
ConvGRU → decoder) see the same images and the same random non-empty prior (a second traversal,
so every fusion branch does real work).  The two are timed frame by frame in alternating order
(ABBA), so a noisy neighbour slows both alike; medians of ``--iters`` frames are reported after
warm-up, and the overhead as the median over the back-to-back pairs (robust to a machine whose
speed drifts, as a shared one does).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from nmp.model import NMPModel, load_checkpoint
from nmp.model.testing import random_frame
from nmp.training.config import BaseModelSpec, ExperimentConfig, load_config

REPO = Path(__file__).resolve().parents[1]


def _frame_ms(model: NMPModel, inputs: tuple[torch.Tensor, ...], prior: torch.Tensor) -> float:
    images, intrinsics, sensor2ego = inputs
    start = time.perf_counter()
    model(images, intrinsics, sensor2ego, prior, image_size=(images.shape[-1], images.shape[-2]))
    return 1e3 * (time.perf_counter() - start)


def _model(config: ExperimentConfig, base: BaseModelSpec, preset: str, shipped_as: str | None) -> NMPModel:
    """The shipped checkpoint of this base model and preset, or fresh weights of the same architecture."""
    path = config.ship_dir / shipped_as if config.ship_dir and shipped_as else None
    if path is not None and path.is_file():
        model = load_checkpoint(path).model
        if model.config == config.model.nmp_config(base, preset):
            print(f"  {base.name} {preset}: {path.relative_to(REPO) if path.is_relative_to(REPO) else path}")
            return model.eval()
    print(f"  {base.name} {preset}: fresh weights (no matching shipped checkpoint)")
    return NMPModel(config.model.nmp_config(base, preset)).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "paper.toml", help="experiment config")
    parser.add_argument("--iters", type=int, default=20, help="timed frames per model (median reported)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--base", action="append", help="only these base models (names in the config)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    config = load_config(args.config)
    gen = config.data.generate
    image_hw = (gen.height, gen.width) if gen else (128, 352)
    print(
        f"CPU x{torch.get_num_threads()} threads, config {config.name}: 6x{image_hw[0]}x{image_hw[1]} images, "
        f"C={config.model.channels}, fusion {config.model.nmp_preset}; median of {args.iters} frames"
    )
    torch.manual_seed(0)
    inputs = random_frame(1, image_hw=image_hw, original_size=(image_hw[1], image_hw[0]))
    for base in config.bases:
        if args.base and base.name not in args.base:
            continue
        baseline = _model(config, base, "baseline", base.ship_baseline_as)
        nmp = _model(config, base, config.model.nmp_preset, base.ship_nmp_as)
        prior = torch.rand(1, *nmp.prior_shape) * 2 - 1
        empty = baseline.empty_prior(1)  # the baseline reads no prior (nor an evidence channel)
        times: dict[str, list[float]] = {"base": [], "nmp": [], "fusion": []}
        current = torch.randn(1, nmp.config.channels, *nmp.config.bev.shape)
        with torch.inference_mode():
            for k in range(args.warmup + args.iters):
                if k % 2:  # ABBA order: neither model always runs on the other's warm caches
                    n = _frame_ms(nmp, inputs, prior)
                    b = _frame_ms(baseline, inputs, empty)
                else:
                    b = _frame_ms(baseline, inputs, empty)
                    n = _frame_ms(nmp, inputs, prior)
                t = time.perf_counter()
                nmp.fuse(current, prior)
                f = 1e3 * (time.perf_counter() - t)
                if k >= args.warmup:
                    times["base"].append(b)
                    times["nmp"].append(n)
                    times["fusion"].append(f)
        base_ms, nmp_ms, fusion_ms = (statistics.median(times[k]) for k in ("base", "nmp", "fusion"))
        # The overhead of each pair of back-to-back frames: robust to the machine speeding up or slowing down.
        paired = sorted(100 * (n - b) / b for b, n in zip(times["base"], times["nmp"], strict=True))
        q1, q2, q3 = statistics.quantiles(paired, n=4)
        print(
            f"  {base.name:10s} ({base.encoder}): base {base_ms:7.1f} ms/frame, base+NMP {nmp_ms:7.1f} ms/frame "
            f"(medians); NMP adds {q2:+.1f} % (median of paired frames; quartiles {q1:+.1f} … {q3:+.1f} %); "
            f"fusion alone {fusion_ms:.1f} ms ({100 * fusion_ms / base_ms:.1f} % of base)"
        )


if __name__ == "__main__":
    main()
