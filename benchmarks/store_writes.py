"""The local store's write path without HTTP: commits/s and CPU per commit, next to the raw fsync loop.

    python benchmarks/store_writes.py [--seconds 5] [--writers 16 1] [--no-fsync]

``ZarrTileStore.put`` from N threads in this process, each an If-Match read-modify-write of its own 1 MiB tile
(the tiles of ``serving.py``), against N threads of ``serving.py``'s raw write + fsync + rename + folder-fsync
loop on the same disk, in one run.  It prints commits/s, their ratio, and the process's CPU per commit (user
and system), which says whether the disk or the Python around it is the limit.  ``--no-fsync`` is a
diagnostic, not a configuration: the store's file fsyncs become no-ops (SQLite still syncs its WAL), so the
rate it prints is what the disk costs nothing; if it barely moves, the disk is not what bounds the writes.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import nmp.server.storage.zarr_store as zarr_store
from nmp.contract.api import MapConfig
from nmp.server.storage.zarr_store import ZarrTileStore

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serving import CONFIG, KEYS, SHAPE, _run_threads, raw_load  # noqa: E402  # the same tiles, threads and reference


def store_load(store: ZarrTileStore, writers: int, seconds: float) -> tuple[float, float, float]:
    """``(commits/s, user ms per commit, system ms per commit)`` of ``writers`` threads for ``seconds``."""
    tile = np.random.default_rng(0).standard_normal(SHAPE).astype(np.float16)
    etags = {k: store.put("bench", k, tile.tobytes(), if_none_match=True)[0].etag for k in KEYS[:writers]}

    def body(i: int, stop, latencies: list[float]) -> None:
        key, own = KEYS[i], tile.copy()
        while not stop.is_set():
            own.flat[len(latencies) % own.size] += 1  # the modification
            t0 = time.perf_counter()
            etags[key] = store.put("bench", key, own.tobytes(), if_match=etags[key])[0].etag
            latencies.append(time.perf_counter() - t0)

    r0 = resource.getrusage(resource.RUSAGE_SELF)
    latencies, wall = _run_threads(writers, seconds, body)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    n = max(len(latencies), 1)
    return n / wall, (r1.ru_utime - r0.ru_utime) / n * 1e3, (r1.ru_stime - r0.ru_stime) / n * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--writers", type=int, nargs="+", default=[16, 1])
    p.add_argument("--tmp", type=Path, default=None, help="folder on the disk to measure (default: the system's)")
    p.add_argument("--no-fsync", action="store_true", help="diagnostic: the store's file fsyncs become no-ops")
    args = p.parse_args()
    if args.no_fsync:
        zarr_store._fsync = lambda path: None  # the diagnostic only: never a setting of the product
    data = np.random.default_rng(1).standard_normal(SHAPE).astype(np.float16).tobytes()
    print(f"ZarrTileStore.put in-process (no HTTP){' with its file fsyncs off' if args.no_fsync else ''}; 1 MiB tiles")
    print("| writers | store commits/s | CPU ms/commit (user + sys) | raw loop ops/s | store / raw |")
    print("|---|---|---|---|---|")
    for writers in args.writers:
        with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
            store = ZarrTileStore(Path(tmp) / "store")
            try:
                store.create_map("bench", MapConfig(**CONFIG))
                rate, user, system = store_load(store, writers, args.seconds)
            finally:
                store.close()
            raw = raw_load(Path(tmp) / "raw", data, writers, args.seconds)
        print(
            f"| {writers} | {rate:,.0f} | {user + system:.1f} ({user:.1f} + {system:.1f}) | {raw.rate:,.0f} | "
            f"**{rate / raw.rate:.2f}** |"
        )


if __name__ == "__main__":
    main()
