"""20 000 idle, half-sent connections against one ``nmp-server``: does ``/healthz`` still answer in 1 s?

    .venv/bin/python benchmarks/idle_connections.py [--connections 20000] [--openers 2] [--max-connections N]

Starts ``nmp-server`` (Zarr store in a temporary folder, defaults unless ``--max-connections`` /
``--header-timeout-s`` are given) on 127.0.0.1, then ``--openers`` processes open
``--connections`` sockets in all, each sending half a request head (a slowloris), and hold them.
While they hold them it times 20 ``GET /healthz`` on fresh connections, then prints the statuses
and latencies, the server's open descriptors and RSS, and what the server logged (lines, bytes,
tracebacks, "Too many open files").  Loopback only; each opener lifts its own open-file limit.
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support: the servers the tests use too
from tests.support import LiveServer  # noqa: E402

HALF_HEAD = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: "


def opener(port: int, count: int) -> None:
    """Child process: open ``count`` half-sent connections, report, hold them until stdin closes."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    socks, failed = [], 0
    start = time.monotonic()
    for _ in range(count):
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(HALF_HEAD)
            socks.append(s)
        except OSError:
            failed += 1
    print(f"opened {len(socks)} failed {failed} in {time.monotonic() - start:.1f} s", flush=True)
    sys.stdin.read()  # hold until the parent closes our stdin


def _server_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _server_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _healthz_probes(url: str, n: int) -> list[tuple[int | str, float]]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        try:
            status: int | str = httpx.get(url + "/healthz", timeout=5).status_code
        except httpx.HTTPError as exc:
            status = type(exc).__name__
        out.append((status, time.perf_counter() - t))
        time.sleep(0.05)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connections", type=int, default=20_000)
    p.add_argument("--openers", type=int, default=2, help="processes (each holds connections/openers sockets)")
    p.add_argument("--max-connections", type=int, help="server --max-connections (default: the server's)")
    p.add_argument("--header-timeout-s", type=float, help="server --header-timeout-s (default: the server's)")
    p.add_argument("--opener", nargs=2, type=int, metavar=("PORT", "COUNT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.opener:
        opener(*args.opener)
        return
    extra: list[str] = []
    if args.max_connections:
        extra += ["--max-connections", str(args.max_connections)]
    if args.header_timeout_s:
        extra += ["--header-timeout-s", str(args.header_timeout_s)]
    with tempfile.TemporaryDirectory() as tmp:
        server = LiveServer(Path(tmp) / "store", log_level="info", extra_args=tuple(extra)).start()
        assert server.process is not None
        pid = server.process.pid
        before = _healthz_probes(server.url, 5)
        children = [
            subprocess.Popen(
                [sys.executable, __file__, "--opener", str(server.port), str(args.connections // args.openers)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
            for _ in range(args.openers)
        ]
        start = time.monotonic()
        reports = [c.stdout.readline().strip() for c in children if c.stdout is not None]
        opened_s = time.monotonic() - start
        fds_loaded = _server_fds(pid)
        probes = _healthz_probes(server.url, 20)
        rss = _server_rss_mib(pid)
        for c in children:
            assert c.stdin is not None
            c.stdin.close()
            c.wait(30)
        server.stop()
        log = server.log_path.read_text(errors="replace")
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    lat = sorted(t for _, t in probes)
    print(f"connections: {args.connections} half-sent heads from {args.openers} processes in {opened_s:.1f} s")
    for r in reports:
        print(f"  opener: {r}")
    print(f"open-file limit of this shell: soft {soft}, hard {hard}")
    print(f"server while they were held: {fds_loaded} open descriptors, RSS {rss:.0f} MiB")
    print(f"/healthz before: {[s for s, _ in before]}")
    statuses = sorted({str(s) for s, _ in probes})
    p50, worst = statistics.median(lat) * 1e3, lat[-1] * 1e3
    print(f"/healthz with them held: statuses {statuses}, p50 {p50:.1f} ms, max {worst:.1f} ms")
    print(
        f"server log: {len(log.splitlines())} lines, {len(log.encode())} bytes, {log.count('Traceback')} tracebacks, "
        f"{log.count('Too many open files')} 'Too many open files'"
    )
    for line in log.splitlines()[-5:]:
        print(f"  | {line[:160]}")


if __name__ == "__main__":
    main()
