"""What a compiled commit reaches on this machine: the floor under ``serving.py``'s PUT targets.

    python benchmarks/write_floor.py [--seconds 4] [--rounds 2] [--writers 16 1] [--skip LETTERS]

An experiment, not the product: ``benchmarks/native/write_floor.c`` (built here with ``gcc``; needs the
headers of SQLite and OpenSSL — Debian ``libsqlite3-dev libssl-dev`` — and ``libzstd1``) does in C the work a
tile commit needs — size and finite check, SHA-256, zstd, a slot written and fsynced, a group commit in
SQLite's WAL with its fdatasync, the version object linked and the chunk renamed — and none of what the
product adds.  It is measured the way ``serving.py`` measures the deployment, in one run per round:

* **front**: ``wrk`` → nginx storing the body in a file (as ``make serve``'s front) → the C commit;
* **direct**: ``wrk`` straight to the C commit (the body in the request; no nginx);
* **reference**: the raw write + fsync + rename + folder-fsync loop on the same disk (``serving.raw_load``).

The same If-Match read-modify-writes (``serving.wrk_puts``), 16 and 1 writers; it prints commits/s, the ratio
to the raw loop, and the CPU a commit of the C process (user + system), nginx and ``wrk``.  If even this
misses a target, no app behind the front reaches it on this machine.  ``--skip`` (diagnostic) drops parts
of the commit: ``h`` hash and zstd, ``f`` the slot's fsync, ``w`` the WAL's, ``p`` publishing.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from nmp.contract.api import tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serving import KEYS, MAP, SHAPE, _free_port, _tree_cpu_s, proc_cpu_s, raw_load, wrk_puts  # noqa: E402  # the same loads

SOURCE = Path(__file__).resolve().parent / "native" / "write_floor.c"
FRONT_CONF = """\
{user}
worker_processes 2;
pid {root}/nginx.pid;
error_log {root}/nginx-error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    upstream commit {{ server unix:{root}/commit.sock; keepalive 64; }}
    server {{
        listen 127.0.0.1:{port};
        location /v1/ {{
            # the front's PUT settings (deploy/nginx-front.conf): the body into a file, the request without it
            client_max_body_size 4m;
            client_body_temp_path {root}/store/body;
            client_body_in_file_only clean;
            client_body_buffer_size 256k;
            proxy_pass http://commit;
            proxy_pass_request_body off;
            proxy_http_version 1.1;
            proxy_set_header Connection "";
            proxy_set_header Content-Length "";
            proxy_set_header Transfer-Encoding "";
            proxy_set_header X-NMP-Body-File $request_body_file;
        }}
    }}
}}
"""


def build(out: Path) -> Path:
    binary = out / "write_floor"
    libzstd = next((p for p in Path("/usr/lib").glob("*/libzstd.so.1")), None) or "-lzstd"
    cmd = ["gcc", "-O2", "-Wall", "-o", str(binary), str(SOURCE), "-lsqlite3", "-lcrypto", str(libzstd), "-lpthread"]
    subprocess.run(cmd, check=True)
    return binary


def heads(store: Path) -> dict[TileKey, str]:
    """The current ETag of every tile, as an If-Match value (the next round's starting point)."""
    with sqlite3.connect(store / "meta.db") as db:
        return {TileKey(tx, ty): f'"{e}"' for tx, ty, e in db.execute("SELECT tx, ty, etag FROM heads")}


def run(way: str, binary: Path, args: argparse.Namespace) -> None:
    root = Path(tempfile.mkdtemp(prefix="nmp-write-floor-", dir=args.tmp))
    (root / "store").mkdir()
    port, commit_port = _free_port(), _free_port()
    listen = f"tcp:{commit_port}" if way == "direct" else str(root / "commit.sock")
    env = {**os.environ, "CW_SKIP": args.skip}
    slots = str(int(2000 * args.seconds * args.rounds * len(args.writers)))
    server = subprocess.Popen(
        [str(binary), str(root / "store"), listen, slots], stderr=subprocess.PIPE, text=True, env=env
    )
    nginx_conf = root / "nginx.conf"
    try:
        if server.stderr.readline().strip() != "ready":
            raise RuntimeError("the C commit did not start")
        nginx = None
        if way == "front":
            user = "user root;" if os.geteuid() == 0 else ""
            nginx_conf.write_text(FRONT_CONF.format(user=user, root=root, port=port))
            subprocess.run(["nginx", "-c", str(nginx_conf)], check=True)
            time.sleep(0.3)
            nginx = int((root / "nginx.pid").read_text())
        url = f"http://127.0.0.1:{port if way == 'front' else commit_port}"
        tile = encode_tile(np.random.default_rng(1).standard_normal(SHAPE).astype(np.float16))
        for writers in args.writers:
            keys = KEYS[:writers]
            for k in keys:  # each writer's tile exists before its loop (If-Match "" creates)
                if k not in heads(root / "store"):
                    httpx.put(url + tile_path(MAP, k), content=tile).raise_for_status()
            ratios = []
            for _ in range(args.rounds):
                etags = heads(root / "store")
                u0, s0 = proc_cpu_s(server.pid)
                n0 = _tree_cpu_s(nginx) if nginx else 0.0
                load = wrk_puts(url, root, [tile_path(MAP, k) for k in keys], [etags[k] for k in keys], args.seconds)
                u1, s1 = proc_cpu_s(server.pid)
                n1 = _tree_cpu_s(nginx) if nginx else 0.0
                raw = raw_load(root / "raw", tile, writers, args.seconds)
                per = 1e3 / max(load.rate * args.seconds, 1.0)
                ratios.append(load.rate / raw.rate)
                print(
                    f"| {way} | {writers} | {load.rate:,.0f} | {load.p99_ms:.0f} | {raw.rate:,.0f}"
                    f" | **{ratios[-1]:.2f}** | {(u1 - u0) * per:.2f} + {(s1 - s0) * per:.2f}"
                    f" | {f'{(n1 - n0) * per:.2f}' if nginx else '–'} | {load.client_cpu_ms:.2f} |",
                    flush=True,
                )
            print(f"| {way} | {writers} | median of {args.rounds} | | | **{statistics.median(ratios):.2f}** | | | |")
    finally:
        if nginx_conf.exists():
            subprocess.run(["nginx", "-c", str(nginx_conf), "-s", "stop"], check=False, capture_output=True)
        server.kill()
        server.wait()
        subprocess.run(["rm", "-rf", str(root)], check=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--writers", type=int, nargs="+", default=[16, 1])
    p.add_argument("--ways", nargs="+", choices=["front", "direct"], default=["front", "direct"])
    p.add_argument("--skip", default="", help="diagnostic: parts of the commit left out (h, f, w, p)")
    p.add_argument("--tmp", type=Path, default=None, help="folder on the disk to measure (default: the system's)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as out:
        binary = build(Path(out))
        skipped = f"; left out: {args.skip}" if args.skip else ""
        print(f"A compiled commit (benchmarks/native/write_floor.c{skipped}) against the raw fsync loop; 1 MiB tiles\n")
        print("| way | writers | commits/s | p99 ms | raw ops/s | ratio | C CPU ms (user + sys) | nginx | wrk |")
        print("|---|---|---|---|---|---|---|---|---|")
        for way in args.ways:
            run(way, binary, args)


if __name__ == "__main__":
    main()
