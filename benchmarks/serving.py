"""Serving at the hardware's pace: nmp-server next to nginx (GETs, 304s) and a raw fsync loop (PUTs).

    python benchmarks/serving.py [--workers 2] [--seconds 4] [--rounds 3]

Needs ``nginx`` and ``wrk`` (Debian: ``apt-get install -y nginx wrk``).  Everything runs on
loopback in a temporary folder on the disk of ``--tmp``:

* 64 tiles of 32 × 128 × 128 float16 (1 MiB each, standard normal values) are written to a fresh
  ``nmp-server --workers N`` (auth off: nginx checks no tokens either).  nginx (``worker_processes N``,
  sendfile) serves the same bytes from files: the identity payloads, and the very zstd bytes
  nmp-server sends for ``Accept-Encoding: zstd``.
* GET identity, GET zstd and conditional GET (``If-None-Match`` → 304) are driven by the same
  ``wrk -t2 -c32`` against both, cycling over the 64 tiles.
* PUT: writers (threads with httpx) loop If-Match read-modify-writes of their own tile (1, 4, 16
  writers on distinct tiles) or of one hot tile (16 writers; a 412 re-reads and retries).  The
  reference is the same number of threads each looping write + fsync + rename + directory fsync of
  the same bytes, on the same disk.

Three interleaved rounds (server, reference, server, reference, …); the table gives medians and
the median of the per-round ratios.

``--profile DIR`` instead runs each load once under ``py-spy record`` (every server process) and
prints, per load, the functions where the server spends its time; the raw profiles (collapsed
stacks, for flamegraph tools or speedscope) stay in DIR.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from nmp.contract.api import map_path, tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support: the servers the tests use too
from tests.support import LiveServer  # noqa: E402

MAP = "bench"
CONFIG = {"resolution_m": 0.3, "tile_cells": 128, "channels": 32}
SHAPE = (32, 128, 128)
KEYS = [TileKey(tx, ty) for ty in range(8) for tx in range(8)]
OCTETS = {"Content-Type": "application/octet-stream", "Accept-Encoding": "identity"}
PY_SPY = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")  # the dev extra's, in the venv


@dataclass
class Load:
    """What one load run measured."""

    rate: float  # requests (or commits) per second
    mb_s: float
    p50_ms: float
    p99_ms: float


# -- GETs: wrk --------------------------------------------------------------------------------------

_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 60e3}
_BYTES = {"B": 1, "KB": 1 << 10, "MB": 1 << 20, "GB": 1 << 30}


def _ms(text: str) -> float:
    m = re.fullmatch(r"([\d.]+)(us|ms|s|m)", text)
    assert m, text
    return float(m.group(1)) * _UNITS[m.group(2)]


def wrk(url: str, script: Path, seconds: float) -> Load:
    out = subprocess.run(
        ["wrk", "-t2", "-c32", f"-d{seconds:g}s", "--latency", "-s", str(script), url],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    value, unit = re.search(r"Transfer/sec:\s+([\d.]+)(\w+)", out).groups()
    p50 = _ms(re.search(r"\s50%\s+(\S+)", out).group(1))
    p99 = _ms(re.search(r"\s99%\s+(\S+)", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    if non2xx:
        raise RuntimeError(f"{url}: {non2xx.group(1)} failed responses\n{out}")
    return Load(rate, float(value) * _BYTES[unit] / 1e6, p50, p99)


def wrk_script(path: Path, paths: list[str], headers: list[dict[str, str]]) -> Path:
    """A wrk Lua script cycling over ``paths``, each with its own headers."""

    def row(path: str, h: dict[str, str]) -> str:
        fields = ", ".join(f"[{lua(k)}] = {lua(v)}" for k, v in h.items())
        return f"{{{lua(path)}, {{{fields}}}}}"

    rows = ",\n".join(row(p, h) for p, h in zip(paths, headers))
    path.write_text(
        textwrap.dedent(
            """\
            local reqs = {
            %s
            }
            local i = 0
            request = function()
              i = i %% #reqs + 1
              return wrk.format("GET", reqs[i][1], reqs[i][2])
            end
            """
        )
        % rows
    )
    return path


def lua(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


NGINX_CONF = """\
{user}
worker_processes {workers};
pid {root}/nginx.pid;
error_log {root}/nginx-error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    tcp_nopush on;
    keepalive_requests 1000000;
    default_type application/octet-stream;
    server {{
        listen 127.0.0.1:{port};
        root {root}/www;
    }}
}}
"""


class Nginx:
    def __init__(self, root: Path, workers: int) -> None:
        self.root, self.port = root, _free_port()
        user = "user root;" if os.geteuid() == 0 else ""  # the workers read our (0700) temporary folder
        conf = NGINX_CONF.format(user=user, workers=workers, root=root, port=self.port)
        (root / "nginx.conf").write_text(conf)

    def __enter__(self) -> Nginx:
        subprocess.run(["nginx", "-c", str(self.root / "nginx.conf")], check=True)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                httpx.get(f"http://127.0.0.1:{self.port}/", timeout=1)
                return self
            except httpx.TransportError:
                time.sleep(0.05)
        raise RuntimeError("nginx did not start")

    def __exit__(self, *exc: object) -> None:
        subprocess.run(["nginx", "-c", str(self.root / "nginx.conf"), "-s", "stop"], check=False)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- PUTs: threads ----------------------------------------------------------------------------------


def _run_threads(n: int, seconds: float, body) -> tuple[list[float], float]:
    """Run ``body(i, stop, latencies)`` in ``n`` threads for ``seconds``; all latencies (s) and the wall time."""
    stop = threading.Event()
    lat: list[list[float]] = [[] for _ in range(n)]
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            body(i, stop, lat[i])
        except BaseException as exc:
            errors.append(exc)
            stop.set()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return [x for part in lat for x in part], time.perf_counter() - start


def _load(latencies: list[float], wall: float, nbytes: int) -> Load:
    q = np.quantile(latencies, [0.5, 0.99]) * 1e3 if latencies else (float("nan"),) * 2
    return Load(len(latencies) / wall, len(latencies) * nbytes / wall / 1e6, float(q[0]), float(q[1]))


def put_load(url: str, writers: int, hot: bool, seconds: float) -> Load:
    """If-Match read-modify-writes: commits/s and PUT latency (a 412 re-reads and retries)."""
    rng = np.random.default_rng(writers)

    def body(i: int, stop: threading.Event, lat: list[float]) -> None:
        key = KEYS[0] if hot else KEYS[i]
        with httpx.Client(base_url=url, headers=OCTETS, timeout=60) as http:
            r = http.get(tile_path(MAP, key))
            etag, tile = r.headers["ETag"], np.frombuffer(r.content, "<f2").reshape(SHAPE).copy()
            while not stop.is_set():
                tile[0, 0, i] = rng.standard_normal()  # the modification
                t0 = time.perf_counter()
                w = http.put(tile_path(MAP, key), content=encode_tile(tile), headers={"If-Match": etag})
                if w.status_code == 200:
                    lat.append(time.perf_counter() - t0)
                    etag = w.headers["ETag"]
                elif w.status_code == 412:  # rebase: read the new version, apply again
                    r = http.get(tile_path(MAP, key))
                    etag, tile = r.headers["ETag"], np.frombuffer(r.content, "<f2").reshape(SHAPE).copy()
                else:
                    raise RuntimeError(f"PUT {w.status_code}: {w.text}")

    return _load(*_run_threads(writers, seconds, body), 2 * int(np.prod(SHAPE)))


def raw_load(folder: Path, data: bytes, writers: int, seconds: float) -> Load:
    """Each thread: write + fsync + rename over its file + fsync of the folder, in a loop."""
    folder.mkdir(parents=True, exist_ok=True)

    def body(i: int, stop: threading.Event, lat: list[float]) -> None:
        target, tmp = folder / f"tile-{i}", folder / f"tile-{i}.tmp"
        while not stop.is_set():
            t0 = time.perf_counter()
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.rename(tmp, target)
            dfd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
            lat.append(time.perf_counter() - t0)

    return _load(*_run_threads(writers, seconds, body), len(data))


# -- the run ----------------------------------------------------------------------------------------


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=2, help="nmp-server workers and nginx worker_processes")
    p.add_argument("--seconds", type=float, default=4.0, help="length of each load run")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--tmp", type=Path, default=None, help="folder on the disk to measure (default: the system's)")
    p.add_argument("--profile", type=Path, default=None, help="profile each load with py-spy into this folder")
    args = p.parse_args()
    for tool in ("nginx", "wrk") + ((PY_SPY,) if args.profile else ()):
        if shutil.which(tool) is None:
            raise SystemExit(f"{tool} is needed: apt-get install -y nginx wrk")
    root = Path(tempfile.mkdtemp(prefix="nmp-serving-", dir=args.tmp))
    server = LiveServer(
        root / "store",
        extra_args=("--workers", str(args.workers)),
        env={"NMP_SERVER_AUTH": "false"},
        log_level="warning",
    )
    try:
        server.start()
        if args.profile:
            profile(server, root, args)
            return
        results = run(server, root, args)
    finally:
        server.stop()
        shutil.rmtree(root, ignore_errors=True)
    print_table(results, args)


def seed(server: LiveServer, root: Path) -> None:
    """The map and its 64 tiles on the server; nginx's copies (identity and zstd bytes) under ``root/www``."""
    rng = np.random.default_rng(0)
    www = root / "www"
    with httpx.Client(base_url=server.url, headers=OCTETS, timeout=60) as http:
        made = http.put(map_path(MAP), json=CONFIG, headers={"Content-Type": "application/json"})
        assert made.status_code == 201, made.text
        for k in KEYS:
            data = encode_tile(rng.standard_normal(SHAPE).astype(np.float16))
            r = http.put(tile_path(MAP, k), content=data, headers={"If-None-Match": "*"})
            assert r.status_code == 201, r.text
            zstd, _ = _raw_zstd(server.url, k)
            for kind, body in (("id", data), ("zstd", zstd)):
                f = www / kind / str(k.tx) / str(k.ty)
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_bytes(body)


def get_scripts(root: Path) -> dict[str, tuple[Path, Path]]:
    """The wrk scripts of the GET loads: (against nmp-server, against nginx)."""
    paths = {kind: [f"/{kind}/{k.tx}/{k.ty}" for k in KEYS] for kind in ("id", "zstd")}
    tiles = [tile_path(MAP, k) for k in KEYS]
    return {
        "GET identity": (
            wrk_script(root / "id.lua", tiles, [{"Accept-Encoding": "identity"}] * 64),
            wrk_script(root / "id-ng.lua", paths["id"], [{}] * 64),
        ),
        "GET zstd": (
            wrk_script(root / "zstd.lua", tiles, [{"Accept-Encoding": "zstd"}] * 64),
            wrk_script(root / "zstd-ng.lua", paths["zstd"], [{}] * 64),
        ),
    }


def revalidation_script(server: LiveServer, root: Path) -> Path:
    """The 304 load against the tiles' current ETags (the PUT loads change them)."""
    current = [_head_etag(server.url, k) for k in KEYS]
    headers = [{"If-None-Match": e, "Accept-Encoding": "identity"} for e in current]
    return wrk_script(root / "304.lua", [tile_path(MAP, k) for k in KEYS], headers)


def run(server: LiveServer, root: Path, args: argparse.Namespace) -> dict[str, list[tuple[Load, Load | None]]]:
    seed(server, root)
    scripts = get_scripts(root)
    paths = [f"/id/{k.tx}/{k.ty}" for k in KEYS]
    results: dict[str, list[tuple[Load, Load | None]]] = {}
    data = encode_tile(np.random.default_rng(1).standard_normal(SHAPE).astype(np.float16))
    with Nginx(root, args.workers) as nginx:
        ng_etags = [httpx.head(nginx.url + p).headers["ETag"] for p in paths]
        for _ in range(args.rounds):
            scripts["conditional GET → 304"] = (
                revalidation_script(server, root),
                wrk_script(root / "304-ng.lua", paths, [{"If-None-Match": e} for e in ng_etags]),
            )
            for name, (ours, theirs) in scripts.items():
                mine = wrk(server.url, ours, args.seconds)
                ref = wrk(nginx.url, theirs, args.seconds)
                if "304" in name and mine.mb_s / mine.rate > 0.01:  # MB per answer: bodies, not 304s
                    raise RuntimeError(f"{name}: {mine.mb_s / mine.rate * 1e6:.0f} bytes per answer, not 304s")
                results.setdefault(name, []).append((mine, ref))
            for writers, hot in ((1, False), (4, False), (16, False), (16, True)):
                name = (
                    f"PUT, {writers} writer{'s' if writers > 1 else ''}, {'one hot tile' if hot else 'distinct tiles'}"
                )
                mine = put_load(server.url, writers, hot, args.seconds)
                ref = None if hot else raw_load(root / "raw", data, writers, args.seconds)
                results.setdefault(name, []).append((mine, ref))
    return results


def profile(server: LiveServer, root: Path, args: argparse.Namespace, top: int = 12) -> None:
    """Each load once under py-spy; per load, the functions with the most samples (self and total)."""
    seed(server, root)
    args.profile.mkdir(parents=True, exist_ok=True)
    loads = {name: (lambda s=ours: wrk(server.url, s, args.seconds)) for name, (ours, _) in get_scripts(root).items()}
    loads["conditional GET → 304"] = lambda: wrk(server.url, revalidation_script(server, root), args.seconds)
    for writers in (1, 16):
        loads[f"PUT, {writers} writers"] = lambda w=writers: put_load(server.url, w, False, args.seconds)
    for name, load in loads.items():
        out = args.profile / (re.sub(r"\W+", "-", name).strip("-").lower() + ".txt")
        spy = subprocess.Popen(
            [
                PY_SPY,
                "record",
                "--pid",
                str(server.process.pid),
                "--subprocesses",
                "--format",
                "raw",
                "--duration",
                f"{args.seconds:g}",
                "--rate",
                "250",
                "--output",
                str(out),
                "--nonblocking",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(0.5)  # py-spy attaches
        got = load()
        spy.wait()
        print(f"\n## {name}: {got.rate:,.0f}/s under the profiler ({out})")
        print_profile(out, top)


def print_profile(path: Path, top: int) -> None:
    """Shares of samples per function, from py-spy's collapsed stacks ("frame;frame;… count")."""
    own: dict[str, int] = {}
    total: dict[str, int] = {}
    samples = 0
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        n = int(count)
        frames = [re.sub(r" \(/.*/(site-packages|main)/", " (", f) for f in stack.split(";")[1:]]  # no process
        samples += n
        if frames:
            own[frames[-1]] = own.get(frames[-1], 0) + n
        for f in set(frames):
            total[f] = total.get(f, 0) + n
    if not samples:
        print("  no samples (is py-spy allowed to attach? it needs ptrace)")
        return
    print("| self % | total % | function |\n|---|---|---|")
    for f, n in sorted(own.items(), key=lambda x: -x[1])[:top]:
        print(f"| {100 * n / samples:.1f} | {100 * total[f] / samples:.1f} | `{f}` |")


def _head_etag(url: str, key: TileKey) -> str:
    """The current identity ETag of a tile."""
    return httpx.head(url + tile_path(MAP, key), headers={"Accept-Encoding": "identity"}).headers["ETag"]


def _raw_zstd(url: str, key: TileKey) -> tuple[bytes, str]:
    """The zstd bytes nmp-server sends, undecoded, and their ETag."""
    with httpx.Client(base_url=url) as http:
        with http.stream("GET", tile_path(MAP, key), headers={"Accept-Encoding": "zstd"}) as r:
            assert r.headers["Content-Encoding"] == "zstd"
            return b"".join(r.iter_raw()), r.headers["ETag"]


def print_table(results: dict[str, list[tuple[Load, Load | None]]], args: argparse.Namespace) -> None:
    med = statistics.median
    print(f"nmp-server --workers {args.workers} vs nginx (worker_processes {args.workers}) and a raw fsync loop;")
    print(f"{args.rounds} interleaved rounds of {args.seconds:g} s, medians; wrk -t2 -c32 for GETs; 1 MiB tiles")
    print()
    print("| figure | nmp-server | reference | ratio |")
    print("|---|---|---|---|")
    for name, rounds in results.items():
        mine = [m for m, _ in rounds]
        unit = "commits/s" if name.startswith("PUT") else "req/s"
        ours = (
            f"{med(m.rate for m in mine):,.0f} {unit}, {med(m.mb_s for m in mine):,.0f} MB/s, "
            f"p50 {med(m.p50_ms for m in mine):.1f} ms, p99 {med(m.p99_ms for m in mine):.1f} ms"
        )
        refs = [r for _, r in rounds if r is not None]
        if not refs:
            print(f"| {name} | {ours} | – | – |")
            continue
        label = "raw fsync loop" if name.startswith("PUT") else "nginx"
        theirs = (
            f"{label} {med(r.rate for r in refs):,.0f}/s, {med(r.mb_s for r in refs):,.0f} MB/s, "
            f"p50 {med(r.p50_ms for r in refs):.1f} ms, p99 {med(r.p99_ms for r in refs):.1f} ms"
        )
        ratio = med(m.rate / r.rate for m, r in rounds if r is not None)
        print(f"| {name} | {ours} | {theirs} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
