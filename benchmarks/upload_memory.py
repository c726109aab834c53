"""Server memory with many large uploads in flight at once, with and without the upload cap.

    .venv/bin/python benchmarks/upload_memory.py [--uploads 32] [--tile-mib 16] [--caps 16,1000]

For each cap it starts ``nmp-server --max-concurrent-uploads CAP`` (Zarr store in a temporary
folder), creates a map whose tiles are ``--tile-mib`` MiB, and sends ``--uploads`` tile PUTs at
once, each body trickled over about 3 s so that they are all in flight together.  It samples the
server's RSS every 20 ms and prints the baseline, the peak, the peak's growth per upload in flight,
and the statuses.  A cap far above ``--uploads`` is the uncapped case.  Loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import sys
import tempfile
import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import numpy as np

from nmp.contract.api import TILE_MEDIA_TYPE, map_path, tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support: the servers the tests use too
from tests.support import LiveServer  # noqa: E402

CHUNK = 1 << 20


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


async def _trickle(data: bytes, seconds: float) -> AsyncIterator[bytes]:
    pause = seconds / max(1, len(data) // CHUNK)
    for i in range(0, len(data), CHUNK):
        yield data[i : i + CHUNK]
        await asyncio.sleep(pause)


async def _upload_all(url: str, headers: dict[str, str], payload: bytes, n: int) -> collections.Counter:
    limits = httpx.Limits(max_connections=n + 4)
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=120, limits=limits) as http:

        async def one(i: int) -> str:
            r = await http.put(
                tile_path("bench", TileKey(i, 0)),
                content=_trickle(payload, 3.0),
                headers={"If-None-Match": "*", "Content-Type": TILE_MEDIA_TYPE},
            )
            return f"{r.status_code} {r.json().get('error') or ''}".strip()

        return collections.Counter(await asyncio.gather(*(one(i) for i in range(n))))


def run(cap: int, uploads: int, tile_mib: int) -> None:
    cells = 256
    channels = tile_mib * (1 << 20) // (cells * cells * 2)  # channels × 256² cells × 2 bytes = tile_mib MiB
    payload = encode_tile(np.random.default_rng(0).standard_normal((channels, cells, cells)).astype(np.float16))
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        server = LiveServer(Path(tmp) / "store", extra_args=("--max-concurrent-uploads", str(cap))).start()
        assert server.process is not None
        pid = server.process.pid
        headers = server.auth_headers("bench", "write")
        config = {"resolution_m": 0.3, "tile_cells": cells, "channels": channels}
        assert httpx.put(server.url + map_path("bench"), json=config, headers=headers).status_code == 201
        baseline = _rss_mib(pid)
        samples: list[float] = []
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                samples.append(_rss_mib(pid))
                time.sleep(0.02)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        start = time.monotonic()
        statuses = asyncio.run(_upload_all(server.url, headers, payload, uploads))
        took = time.monotonic() - start
        done.set()
        sampler.join()
        server.stop()
    peak = max(samples)
    in_flight = min(cap, uploads)
    print(
        f"cap {cap:5d}: {uploads} uploads of {len(payload) >> 20} MiB in {took:.1f} s, statuses {dict(statuses)}; "
        f"RSS {baseline:.0f} MiB before, peak {peak:.0f} MiB: +{peak - baseline:.0f} MiB, "
        f"{(peak - baseline) / in_flight:.0f} MiB per upload in flight (at most {in_flight})"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--uploads", type=int, default=32)
    p.add_argument("--tile-mib", type=int, default=16)
    p.add_argument("--caps", default="16,1000", help="comma-separated --max-concurrent-uploads to compare")
    args = p.parse_args()
    for cap in (int(c) for c in args.caps.split(",")):
        run(cap, args.uploads, args.tile_mib)


if __name__ == "__main__":
    main()
