"""Per-frame CPU latency of the base model vs base + NMP fusion at the default sizes; prints one line.

    .venv/bin/python benchmarks/model_latency.py [--iters 10] [--threads N]

Default sizes: 6 cameras at 128×352, BEV 60 m × 30 m at 0.3 m (100×200 cells), C = 64.
Both models share the same encoder and decoder architecture; the prior is a random one (a
second traversal), so every fusion branch does real work.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from model import NMPConfig, NMPModel
from model.testing import random_frame


def median_ms(model: NMPModel, inputs: tuple[torch.Tensor, ...], prior: torch.Tensor, iters: int) -> float:
    images, intrinsics, sensor2ego = inputs
    times = []
    with torch.inference_mode():
        for k in range(iters + 2):  # two warm-up frames
            start = time.perf_counter()
            model(images, intrinsics, sensor2ego, prior, image_size=(1600, 900))
            if k >= 2:
                times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iters", type=int, default=10, help="timed frames per model (median reported)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    base = NMPModel(NMPConfig.preset("baseline")).eval()
    nmp = NMPModel(NMPConfig.preset("nmp")).eval()
    inputs = random_frame(1)
    prior = torch.rand(1, *nmp.prior_shape) * 2 - 1
    base_ms = median_ms(base, inputs, prior, args.iters)
    nmp_ms = median_ms(nmp, inputs, prior, args.iters)
    h, w = nmp.bev.shape
    print(
        f"CPU x{torch.get_num_threads()} threads, 6x128x352 -> {h}x{w} BEV, C={nmp.config.channels}: "
        f"base {base_ms:.1f} ms/frame, base+NMP {nmp_ms:.1f} ms/frame (fusion +{nmp_ms - base_ms:.1f} ms), "
        f"median of {args.iters}"
    )


if __name__ == "__main__":
    main()
