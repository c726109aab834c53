"""Serving at the hardware's pace: the single-machine deployment next to nginx static and a raw fsync loop.

    python benchmarks/serving.py [--workers 2] [--seconds 4] [--rounds 3]

Needs ``nginx`` and ``wrk`` (Debian: ``apt-get install -y nginx wrk``).  Everything runs on
loopback in a temporary folder on the disk of ``--tmp``, in one run, side by side:

* **front**: the deployment ``make serve`` starts (deploy/front.py: ``nmp-server --workers N`` behind
  its nginx front, which sends version objects from the store's disk; auth off, but every version
  read still passes the front's cached ``auth_request``);
* **embedded**: a plain ``nmp-server --workers N`` (no front; the embedded default's code path);
* **nginx**: nginx static (``worker_processes N``, sendfile) on the very same bytes (the identity
  payloads and the stored zstd bytes), and a raw write + fsync + rename + directory fsync loop on the
  same disk for PUTs;
* **ceiling** (PUTs only): the same ``wrk`` bodies to nginx's own PUT (its DAV module: a temporary file
  and a rename, no fsync, no app).  With the CPU of nginx, ``wrk`` and the raw loop it prints what this
  machine leaves any app behind the front at the targets: CPU a commit at the raw loop's rate, and for one
  writer the time a commit cannot go below.

64 tiles of 32 × 128 × 128 float16 (1 MiB each) are written to both servers.  GETs: ``wrk -t2 -c32``
cycling over the 64 tiles — the front on their immutable version URLs, the embedded server on
``/tiles/{tx}/{ty}``, nginx on the files.  Freshness: tiles whose current ETag a client learns per
second — the front through ``GET …/heads?bbox=`` (the 64 tiles per request), the embedded server
through per-tile conditional GETs (304s), nginx through 304s of its files.  PUT: writers loop If-Match
read-modify-writes of their own tile (1 and 16 writers; ``wrk`` with one connection per writer and a Lua
script that takes each answer's ETag, or ``--put-client httpx`` threads, which spend the same two cores in
Python), through the front and to the embedded server, against as many threads running the raw loop.

Interleaved rounds; the table gives medians and the medians of the per-round ratios.

``--profile DIR`` instead runs each load once under ``py-spy record`` (every process of the front's
app) and prints, per load, the functions where it spends its time; the raw profiles stay in DIR.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import httpx
import numpy as np

from nmp.contract.api import heads_path, map_path, tile_path, version_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile

_ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(_ROOT), str(_ROOT / "deploy")]  # tests.support (the servers the tests use), deploy/front.py
from front import Front  # noqa: E402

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
    cpu_ms: float | None = None  # the server's CPU (every process of it) per request, where measured
    client_cpu_ms: float | None = None  # the load generator's CPU per request (wrk; where measured)


def _tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` and its live descendants (a server's workers)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        parents[int(stat.parent.name)] = int(fields[1])
    tree, todo = set(), [pid]
    while todo:
        p = todo.pop()
        tree.add(p)
        todo += [c for c, parent in parents.items() if parent == p and c not in tree]
    total = 0.0
    for p in tree:
        try:
            total += sum(proc_cpu_s(p))
        except OSError:
            continue
    return total


def proc_cpu_s(pid: int) -> tuple[float, float]:
    """User and system CPU seconds of ``pid`` (from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tick, int(fields[12]) / tick


def with_cpu(pid: int, seconds: float, load: Callable[[], Load]) -> Load:
    """``load()`` (``seconds`` long) and the CPU the server ``pid`` spent per request meanwhile."""
    before = _tree_cpu_s(pid)
    got = load()
    spent = _tree_cpu_s(pid) - before
    return replace(got, cpu_ms=spent / max(got.rate * seconds, 1.0) * 1e3)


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
        # the PUT ceiling: nginx stores a body itself (temporary file, rename; no fsync, no app), with the
        # front's body settings, so what HTTP and the load generator alone cost is measured beside the rest
        location /dav/ {{
            dav_methods PUT;
            create_full_put_path on;
            client_max_body_size 4m;
            client_body_buffer_size 256k;
            client_body_temp_path {root}/dav-body;
        }}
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
    def pid(self) -> int:
        return int((self.root / "nginx.pid").read_text())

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


def _etag(r: httpx.Response) -> str:
    """The tile's ETag: the server's answer names it, a 307 too (a bucket it led to has its own)."""
    return (r.history[0] if r.history else r).headers["ETag"]


def put_load(url: str, writers: int, hot: bool, seconds: float) -> Load:
    """If-Match read-modify-writes: commits/s and PUT latency (a 412 re-reads and retries)."""
    rng = np.random.default_rng(writers)

    def body(i: int, stop: threading.Event, lat: list[float]) -> None:
        key = KEYS[0] if hot else KEYS[i]
        with httpx.Client(base_url=url, headers=OCTETS, timeout=60, follow_redirects=True) as http:
            r = http.get(tile_path(MAP, key))
            etag, tile = _etag(r), np.frombuffer(r.content, "<f2").reshape(SHAPE).copy()
            while not stop.is_set():
                tile[0, 0, i] = rng.standard_normal()  # the modification
                t0 = time.perf_counter()
                w = http.put(tile_path(MAP, key), content=encode_tile(tile), headers={"If-Match": etag})
                if w.status_code == 200:
                    lat.append(time.perf_counter() - t0)
                    etag = w.headers["ETag"]
                elif w.status_code == 412:  # rebase: read the new version, apply again
                    r = http.get(tile_path(MAP, key))
                    etag, tile = _etag(r), np.frombuffer(r.content, "<f2").reshape(SHAPE).copy()
                else:
                    raise RuntimeError(f"PUT {w.status_code}: {w.text}")

    return _load(*_run_threads(writers, seconds, body), 2 * int(np.prod(SHAPE)))


PUT_LUA = """\
-- {writers} writers, one connection each (wrk -t{writers} -c{writers}): thread k read-modify-writes tile k.
local paths = {{ {paths} }}
local etags = {{ {etags} }}
local n = 0
function setup(thread)
  n = n + 1
  thread:set("id", n)
end
function init(args)
  path, etag = paths[id], etags[id]
  local f = assert(io.open("{body}", "rb"))
  local base = f:read("*a")
  f:close()
  -- 8 modifications made once (one low byte of a float16: even offset, little-endian, so the value stays
  -- finite), sent in turn: consecutive PUTs differ, and no 1 MiB string is rebuilt per request (that cost
  -- the load generator ~2.8 ms a request, on the cores the server is measured on)
  bodies = {{}}
  for v = 1, 8 do
    local at = 2 * ((id * 7919 + v * 104729) % (#base / 2)) + 1
    bodies[v] = base:sub(1, at - 1) .. string.char((base:byte(at) + v) % 256) .. base:sub(at + 1)
  end
  k = 0
end
function request()
  k = k + 1
  local headers = {{["Content-Type"] = "application/octet-stream"}}
  if etag ~= "" then headers["If-Match"] = etag end  -- "": the ceiling's unconditional PUTs
  return wrk.format("PUT", path, headers, bodies[k % 8 + 1])
end
function response(status, headers, _)
  -- 200: our new version; 412: someone else's (its ETag rides on the answer), so the next PUT rebases on it
  etag = headers["etag"] or headers["ETag"] or etag
end
"""


def put_wrk(url: str, root: Path, writers: int, seconds: float) -> Load:
    """If-Match read-modify-writes from ``wrk`` (C, no Python in the load generator): commits/s and latency."""
    keys = KEYS[:writers]
    return wrk_puts(url, root, [tile_path(MAP, k) for k in keys], [_head_etag(url, k) for k in keys], seconds)


def put_ceiling(nginx: Nginx, root: Path, writers: int, seconds: float) -> Load:
    """The same bodies from the same ``wrk`` to nginx's own PUT (no app, no fsync), with nginx's and wrk's CPU."""
    paths = [f"/dav/tile-{i}" for i in range(writers)]
    return with_cpu(nginx.pid, seconds, partial(wrk_puts, nginx.url, root, paths, [""] * writers, seconds))


def wrk_puts(url: str, root: Path, paths: list[str], etags: list[str], seconds: float) -> Load:
    """``len(paths)`` writers, one connection each, PUTting 1 MiB bodies to their own path (If-Match its ETag)."""
    writers = len(paths)
    body = root / "put-body"
    body.write_bytes(encode_tile(np.random.default_rng(2).standard_normal(SHAPE).astype(np.float16)))
    script = root / f"put-{writers}.lua"
    script.write_text(
        PUT_LUA.format(
            writers=writers,
            paths=", ".join(lua(p) for p in paths),
            etags=", ".join(lua(e) for e in etags),
            body=body,
        )
    )
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(
        ["wrk", f"-t{writers}", f"-c{writers}", f"-d{seconds:g}s", "--latency", "-s", str(script), url],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    if non2xx:
        raise RuntimeError(f"PUT {url}: {non2xx.group(1)} answers were not 200\n{out}")
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    p50 = _ms(re.search(r"\s50%\s+(\S+)", out).group(1))
    p99 = _ms(re.search(r"\s99%\s+(\S+)", out).group(1))
    client = _cpu_s(after) - _cpu_s(before)
    return Load(rate, rate * body.stat().st_size / 1e6, p50, p99, client_cpu_ms=client / max(rate * seconds, 1) * 1e3)


def _cpu_s(usage: resource.struct_rusage) -> float:
    return usage.ru_utime + usage.ru_stime


def put(args: argparse.Namespace, url: str, root: Path, writers: int) -> Load:
    """The PUT load of ``--put-client``: wrk (the default) or Python threads (httpx, as measured before)."""
    if args.put_client == "httpx":
        return put_load(url, writers, False, args.seconds)
    return put_wrk(url, root, writers, args.seconds)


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

    before = _cpu_s(resource.getrusage(resource.RUSAGE_SELF))  # this process does nothing else meanwhile
    load = _load(*_run_threads(writers, seconds, body), len(data))
    spent = _cpu_s(resource.getrusage(resource.RUSAGE_SELF)) - before
    return replace(load, cpu_ms=spent / max(load.rate * seconds, 1.0) * 1e3)


# -- the run ----------------------------------------------------------------------------------------

FRONT, EMBEDDED, REFERENCE, CEILING = "front", "embedded", "reference", "ceiling"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=2, help="nmp-server workers and nginx worker_processes")
    p.add_argument("--seconds", type=float, default=4.0, help="length of each load run")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--tmp", type=Path, default=None, help="folder on the disk to measure (default: the system's)")
    p.add_argument("--profile", type=Path, default=None, help="profile each load with py-spy into this folder")
    p.add_argument("--gil", action="store_true", help="with --profile: sample only the threads holding the GIL")
    p.add_argument(
        "--put-client",
        choices=["wrk", "httpx"],
        default="wrk",
        help="the PUT load generator: wrk (C, one connection per writer) or httpx threads (Python, on the same cores)",
    )
    p.add_argument(
        "--only",
        choices=["get", "put"],
        default=None,
        help="run only the GET and freshness loads, or only the PUT loads (quicker turns while working on one side)",
    )
    args = p.parse_args()
    for tool in ("nginx", "wrk") + ((PY_SPY,) if args.profile else ()):
        if shutil.which(tool) is None and not Path("/usr/sbin", tool).exists():
            raise SystemExit(f"{tool} is needed: apt-get install -y nginx wrk")
    root = Path(tempfile.mkdtemp(prefix="nmp-serving-", dir=args.tmp))
    env = {"NMP_SERVER_AUTH": "false"}
    plain = LiveServer(root / "plain", extra_args=("--workers", str(args.workers)), env=env, log_level="warning")
    try:
        with Front(root / "store", workers=args.workers, env=env) as front:
            if args.profile:
                profile(front, root, args)
                return
            plain.start()
            results = run(front, plain, root, args)
    finally:
        plain.stop()
        shutil.rmtree(root, ignore_errors=True)
    print_table(results, args)


def seed(url: str, www: Path | None) -> None:
    """The map and its 64 tiles on a server; with ``www``, nginx's copies (identity and zstd bytes)."""
    rng = np.random.default_rng(0)
    with httpx.Client(base_url=url, headers=OCTETS, timeout=60, follow_redirects=True) as http:
        made = http.put(map_path(MAP), json=CONFIG, headers={"Content-Type": "application/json"})
        assert made.status_code == 201, made.text
        for k in KEYS:
            data = encode_tile(rng.standard_normal(SHAPE).astype(np.float16))
            r = http.put(tile_path(MAP, k), content=data, headers={"If-None-Match": "*"})
            assert r.status_code == 201, r.text
            if www is None:
                continue
            zstd = _raw(http, version_path(MAP, k, r.headers["ETag"], zstd=True))
            for kind, body in (("id", data), ("zstd", zstd)):
                f = www / kind / str(k.tx) / str(k.ty)
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_bytes(body)


def _raw(http: httpx.Client, path: str) -> bytes:
    with http.stream("GET", path) as r:
        assert r.status_code == 200, r.status_code
        return b"".join(r.iter_raw())


def current_versions(url: str) -> list[str]:
    """The 64 tiles' current ETags, learnt in one heads request; each version's URL read once (the first
    identity read of a version is the app's: it leaves the decoded bytes for the front)."""
    with httpx.Client(base_url=url, timeout=60) as http:
        heads = {(t["tx"], t["ty"]): t for t in http.get(heads_path(MAP), params={"bbox": BBOX}).json()["tiles"]}
        etags = [heads[(k.tx, k.ty)]["etag"] for k in KEYS]
        for k, e in zip(KEYS, etags):
            assert http.get(version_path(MAP, k, e), headers={"Accept-Encoding": "identity"}).status_code == 200
    return etags


# The 8 × 8 tiles of KEYS at 38.4 m: one heads request covers them all.
BBOX = "0,0,307.1,307.1"


def run(front: Front, plain: LiveServer, root: Path, args: argparse.Namespace) -> dict[str, list[dict[str, Load]]]:
    www = root / "www"
    seed(front.url, www)
    seed(plain.url, None)
    ng_paths = {kind: [f"/{kind}/{k.tx}/{k.ty}" for k in KEYS] for kind in ("id", "zstd")}
    tiles = [tile_path(MAP, k) for k in KEYS]
    results: dict[str, list[dict[str, Load]]] = {}
    data = encode_tile(np.random.default_rng(1).standard_normal(SHAPE).astype(np.float16))
    with Nginx(root, args.workers) as nginx:
        ng_etags = [httpx.head(nginx.url + p).headers["ETag"] for p in ng_paths["id"]]
        ng_id = wrk_script(root / "id-ng.lua", ng_paths["id"], [{}] * 64)
        ng_zstd = wrk_script(root / "zstd-ng.lua", ng_paths["zstd"], [{}] * 64)
        ng_304 = wrk_script(root / "304-ng.lua", ng_paths["id"], [{"If-None-Match": e} for e in ng_etags])
        for _ in range(args.rounds):
            etags = current_versions(front.url)
            plain_etags = [_head_etag(plain.url, k) for k in KEYS]
            versions = {z: [version_path(MAP, k, e, zstd=z) for k, e in zip(KEYS, etags)] for z in (False, True)}
            loads: dict[str, dict[str, object]] = {
                "GET 1 MiB, identity": {
                    FRONT: (front.url, wrk_script(root / "id-f.lua", versions[False], [{}] * 64)),
                    EMBEDDED: (plain.url, wrk_script(root / "id-e.lua", tiles, [{"Accept-Encoding": "identity"}] * 64)),
                    REFERENCE: (nginx.url, ng_id),
                },
                "GET 1 MiB, stored zstd": {
                    FRONT: (front.url, wrk_script(root / "z-f.lua", versions[True], [{}] * 64)),
                    EMBEDDED: (plain.url, wrk_script(root / "z-e.lua", tiles, [{"Accept-Encoding": "zstd"}] * 64)),
                    REFERENCE: (nginx.url, ng_zstd),
                },
                "freshness (tiles/s)": {
                    FRONT: (front.url, wrk_script(root / "heads.lua", [f"{heads_path(MAP)}?bbox={BBOX}"], [{}])),
                    EMBEDDED: (
                        plain.url,
                        wrk_script(
                            root / "304-e.lua",
                            tiles,
                            [{"If-None-Match": e, "Accept-Encoding": "identity"} for e in plain_etags],
                        ),
                    ),
                    REFERENCE: (nginx.url, ng_304),
                },
            }
            for name, targets in loads.items() if args.only != "put" else ():
                got: dict[str, Load] = {}
                for who, (url, script) in targets.items():
                    load = wrk(url, script, args.seconds)
                    per_answer = load.mb_s / load.rate
                    if name.startswith("freshness") and who == FRONT:
                        if per_answer > 0.1:  # MB per answer: one small JSON of 64 heads
                            raise RuntimeError(f"{name}: {per_answer * 1e6:.0f} bytes per heads answer")
                        load = Load(load.rate * len(KEYS), load.mb_s, load.p50_ms, load.p99_ms)
                    elif name.startswith("freshness") and per_answer > 0.01:
                        raise RuntimeError(f"{name} ({who}): {per_answer * 1e6:.0f} bytes per answer, not 304s")
                    elif name.startswith("GET") and per_answer < 0.9:
                        raise RuntimeError(f"{name} ({who}): {per_answer * 1e6:.0f} bytes per answer, not tiles")
                    got[who] = load
                results.setdefault(name, []).append(got)
            for writers in (16, 1) if args.only != "get" else ():
                name = f"PUT, {writers} writer{'s' if writers > 1 else ''}, distinct tiles"
                results.setdefault(name, []).append(
                    {
                        FRONT: with_cpu(front.app.pid, args.seconds, partial(put, args, front.url, root, writers)),
                        EMBEDDED: with_cpu(
                            plain.process.pid, args.seconds, partial(put, args, plain.url, root, writers)
                        ),
                        REFERENCE: raw_load(root / "raw", data, writers, args.seconds),
                        CEILING: put_ceiling(nginx, root, writers, args.seconds),
                    }
                )
    return results


def profile(front: Front, root: Path, args: argparse.Namespace, top: int = 12) -> None:
    """Each load once under py-spy (every process of the front's app); per load, the functions with the most samples."""
    seed(front.url, root / "www")
    current_versions(front.url)
    args.profile.mkdir(parents=True, exist_ok=True)
    heads = wrk_script(root / "heads.lua", [f"{heads_path(MAP)}?bbox={BBOX}"], [{}])
    loads = {"freshness (heads)": lambda: wrk(front.url, heads, args.seconds)}
    for writers in (16, 1):
        loads[f"PUT, {writers} writers"] = lambda w=writers: put(args, front.url, root, w)
    for name, load in loads.items():
        out = args.profile / (re.sub(r"\W+", "-", name).strip("-").lower() + ".txt")
        spy = subprocess.Popen(
            [PY_SPY, "record", "--pid", str(front.app.pid), "--subprocesses", "--format", "raw"]  # type: ignore[union-attr]
            + ["--duration", f"{args.seconds:g}", "--rate", "250", "--output", str(out), "--nonblocking"]
            + (["--gil"] if args.gil else []),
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


def _describe(load: Load, unit: str) -> str:
    cpu = "" if load.cpu_ms is None else f", server CPU {load.cpu_ms:.1f} ms each"
    return f"{load.rate:,.0f} {unit}, p50 {load.p50_ms:.1f} ms, p99 {load.p99_ms:.1f} ms{cpu}"


def print_table(results: dict[str, list[dict[str, Load]]], args: argparse.Namespace) -> None:
    med = statistics.median
    print(f"front = make serve (nmp-server --workers {args.workers} behind nginx); embedded = nmp-server alone;")
    print(f"reference = nginx static (worker_processes {args.workers}) on the same bytes, or the raw fsync loop;")
    print(f"{args.rounds} interleaved rounds of {args.seconds:g} s, medians; wrk -t2 -c32 for GETs; 1 MiB tiles")
    print()
    print("| figure | front | embedded | reference | front / ref | embedded / ref |")
    print("|---|---|---|---|---|---|")
    for name, rounds in results.items():
        unit = "commits/s" if name.startswith("PUT") else ("tiles/s" if name.startswith("fresh") else "req/s")

        def median_load(who: str, rounds: list[dict[str, Load]] = rounds) -> Load:
            loads = [r[who] for r in rounds]
            cpu = [x.cpu_ms for x in loads if x.cpu_ms is not None]
            return Load(
                *(med(getattr(x, f) for x in loads) for f in ("rate", "mb_s", "p50_ms", "p99_ms")),
                cpu_ms=med(cpu) if cpu else None,
            )

        ratio = {who: med(r[who].rate / r[REFERENCE].rate for r in rounds) for who in (FRONT, EMBEDDED)}
        cells = [_describe(median_load(w), unit) for w in (FRONT, EMBEDDED, REFERENCE)]
        print(f"| {name} | {' | '.join(cells)} | **{ratio[FRONT]:.2f}** | {ratio[EMBEDDED]:.2f} |")
    for name, rounds in results.items():
        if CEILING in rounds[0]:
            print_put_budget(name, rounds)


def print_put_budget(name: str, rounds: list[dict[str, Load]]) -> None:
    """What this machine leaves a PUT's app, from the ceiling (nginx storing the body itself) and the raw loop.

    Two bounds, medians over the rounds.  CPU: at the raw loop's rate the machine's cores give ``cores / rate``
    of CPU a commit; the load generator and nginx receiving the body (the ceiling's CPU) and the bytes' own
    durable write (the raw loop's CPU) come off it, and the rest is what any app may spend.  Time: one writer
    waits for each answer, so a commit takes at least the ceiling's round trip plus the raw loop's.
    """
    med = statistics.median
    cores = len(os.sched_getaffinity(0))
    raw, ceiling = (med(r[w].rate for r in rounds) for w in (REFERENCE, CEILING))
    transport = med(r[CEILING].cpu_ms + r[CEILING].client_cpu_ms for r in rounds)
    durable = med(r[REFERENCE].cpu_ms for r in rounds)
    app = med(r[FRONT].cpu_ms for r in rounds)
    budget = cores * 1e3 / raw
    left = budget - transport - durable
    print(f"\n{name}: the ceiling, nginx storing the same bodies itself (no app, no fsync), {ceiling:,.0f}/s.")
    print(
        f"  CPU at the raw loop's {raw:,.0f}/s: {budget:.2f} ms a commit on {cores} cores; wrk + nginx receiving"
        f" the body {transport:.2f}, the durable write (raw loop) {durable:.2f}: {left:.2f} ms left for an app"
        f" at 1.0x; the front's app spends {app:.2f}"
    )
    if "1 writer," in name:  # one writer: its commits are one after another
        front_ms, floor_ms = 1e3 / med(r[FRONT].rate for r in rounds), 1e3 / ceiling + 1e3 / raw
        print(
            f"  time: a commit takes the front {front_ms:.2f} ms; the ceiling's round trip plus the raw loop's"
            f" {floor_ms:.2f} ms, so an app behind this front stays below {(1e3 / raw) / floor_ms:.2f}x the raw loop"
        )


if __name__ == "__main__":
    main()
