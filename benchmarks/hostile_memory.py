"""Server memory under hostile requests: peak RSS growth of a real server, per attack, next to its limit.

Starts ``python -m nmp.server`` (tests/support/live.py) with the default limits on a temporary Zarr
store of the default grid (64 × 128² float16 = 2 MiB tiles), then, for each class of hostile
request (a fresh server process each, so that no allocator arena kept from one hides the next),
resets the process's peak RSS (``/proc/PID/clear_refs``; sampling ``VmRSS`` every 2 ms as well)
and measures how far above its resting RSS the request (or 16 of them at once) took it::

    python benchmarks/hostile_memory.py            # prints a table; exit 1 if a budget is broken

A request fails the check when it grows RSS by more than 4 × its limit (what the server may decode
or answer for it); 16 concurrent ones when they grow it by more than 2 GiB.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import zstandard

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nmp.contract.api import ADMIN_PREFIX, BATCH_MEDIA_TYPE, batch_read_path, batch_write_path, map_path  # noqa: E402
from nmp.contract.wire import BATCH_MAGIC, batch_header_limit, compress, encode_batch  # noqa: E402
from nmp.server.settings import ServerSettings  # noqa: E402
from tests.support.live import LiveServer  # noqa: E402

MiB = 1 << 20
GiB = 1 << 30
MAP = "hostile"
GRID = {"resolution_m": 0.3, "tile_cells": 128, "channels": 64}
TILE = 64 * 128 * 128 * 2
DEFAULTS = ServerSettings()
MAX_READ_TILES = (DEFAULTS.max_batch_read_bytes - 8) // (TILE + 160)  # the largest batch read that is answered


def status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(field)


class Peak:
    """Peak RSS of a process over a ``with`` block, above its RSS at the start."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.growth = 0

    def __enter__(self) -> Peak:
        self.base = status_kib(self.pid, "VmRSS")
        try:
            Path(f"/proc/{self.pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
            self.hwm = True
        except OSError:
            self.hwm = False
        self.sampled = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.sampled = max(self.sampled, status_kib(self.pid, "VmRSS"))
            time.sleep(0.002)

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.05)
        self._stop.set()
        self._thread.join()
        peak = max(self.sampled, status_kib(self.pid, "VmHWM") if self.hwm else 0)
        self.growth = max(0, peak - self.base)


def batch_body(header: bytes, payload: bytes = b"") -> bytes:
    return BATCH_MAGIC + struct.pack("<I", len(header)) + header + payload


def header_bomb(nbytes: int) -> bytes:
    """zstd of a batch whose header is ``nbytes`` of tiny items (1.4 kB for 16 MiB at level 19)."""
    item = b'{"length":0},'
    header = b'{"tiles":[' + item * (nbytes // len(item)) + b'{"length":0}]}'
    return zstandard.ZstdCompressor(level=19).compress(batch_body(header))


def max_upload(offset: int) -> bytes:
    """The largest zstd batch write the defaults take: ``MAX_READ_TILES`` 2 MiB tiles (zeros: ~tiny on the wire)."""
    n = MAX_READ_TILES
    items = [{"tx": offset + i, "ty": 99, "if_match": "*"} for i in range(n)]
    return compress(encode_batch(items, [bytes(TILE)] * n))


@dataclass
class Row:
    name: str
    count: int
    limit: int  # bytes the server may decode or answer for one request (0: not a memory case)
    growth: int
    statuses: str
    seconds: float
    note: str = ""

    @property
    def ok(self) -> bool:
        if self.count > 1:
            return self.growth <= 2 * GiB
        return self.limit == 0 or self.growth <= 4 * self.limit


class Bench:
    def __init__(self, root: Path) -> None:
        self.server = LiveServer(root / "store", log_level="warning")
        self.server.start()
        self.write = self.server.client(subject="car-1", scope="write", timeout=120)
        self.read = self.server.client(subject="car-2", scope="read", timeout=120)
        assert self.write.put(map_path(MAP), json=GRID).status_code in (200, 201)
        # the tiles the reads ask for (and the uploads replace with If-Match: *)
        rng = np.random.default_rng(0)
        for start in range(0, 2 * MAX_READ_TILES, MAX_READ_TILES):
            items = [{"tx": start + i, "ty": 99, "if_none_match": "*"} for i in range(MAX_READ_TILES)]
            tiles = [rng.standard_normal(TILE // 2).astype("<f2").tobytes() for _ in items]
            body = encode_batch(items, tiles)
            r = self.write.post(batch_write_path(MAP), content=body, headers={"Content-Type": BATCH_MEDIA_TYPE})
            assert r.status_code == 200, r.text
        self.rows: list[Row] = []

    def fresh(self) -> int:
        self.server.restart()
        for client in (self.write, self.read):  # keep-alive connections died with the old process
            client.close()
        self.write = self.server.client(subject="car-1", scope="write", timeout=120)
        self.read = self.server.client(subject="car-2", scope="read", timeout=120)
        self.read.post(batch_read_path(MAP), json={"tiles": [{"tx": 500, "ty": 500}]})  # warm the routes
        time.sleep(0.3)
        assert self.server.process is not None
        return self.server.process.pid

    def measure(self, name: str, limit: int, fn: Callable[[int], int], count: int = 1, note: str = "") -> Row:
        pid = self.fresh()
        start = time.monotonic()
        with Peak(pid) as peak, ThreadPoolExecutor(count) as pool:
            statuses = list(pool.map(fn, range(count)))
        row = Row(name, count, limit, peak.growth, _statuses(statuses), time.monotonic() - start, note)
        self.rows.append(row)
        print(_format(row), flush=True)
        return row


def _statuses(codes: list[int]) -> str:
    return " ".join(f"{n}×{c}" for c, n in sorted(Counter(codes).items()))


def _format(row: Row) -> str:
    limit = f"{row.limit / MiB:8.1f}" if row.limit else "       -"
    check = "2 GiB" if row.count > 1 else (f"{4 * row.limit / MiB:.0f} MiB" if row.limit else "-")
    return (
        f"{row.name:<44} {row.count:>3} {limit} {row.growth / MiB:9.1f} {check:>9} {row.seconds:7.2f}  "
        f"{'ok  ' if row.ok else 'FAIL'} {row.statuses}  {row.note}"
    )


def drip_case(bench: Bench) -> Row:
    """16 write-token connections of one subject dripping a byte every 2 s; another vehicle's PUT meanwhile."""
    pid = bench.fresh()
    token = bench.server.token("mule", "write")
    path = "/v1/maps/hostile/tiles/0/99"
    head = (
        f"PUT {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\nContent-Type: application/octet-stream\r\n"
        f"If-Match: *\r\nContent-Length: {TILE}\r\n\r\n"
    ).encode()
    socks = []
    start = time.monotonic()
    with Peak(pid) as peak:
        for _ in range(16):
            s = socket.create_connection((bench.server.host, bench.server.port))
            s.sendall(head)
            socks.append(s)
        time.sleep(0.5)
        t0 = time.monotonic()
        r = bench.write.put(path.replace("/0/99", "/1/99"), content=bytes(TILE), headers={"If-Match": "*"})
        honest = (r.status_code, time.monotonic() - t0)
        cut: list[float] = []
        while len(cut) < len(socks) and time.monotonic() - start < 60:
            for s in socks:
                if s.fileno() < 0:
                    continue
                s.settimeout(0.01)
                try:
                    s.sendall(b"\0")
                    data = s.recv(4096)
                except (TimeoutError, BlockingIOError):
                    continue
                except OSError:
                    data = b"closed"
                if data:
                    cut.append(time.monotonic() - start)
                    s.close()
            time.sleep(2.0 / 16)
    for s in socks:
        s.close()
    note = f"other vehicle's PUT {honest[0]} in {honest[1] * 1000:.0f} ms; drips cut after {max(cut, default=-1):.1f} s"
    row = Row("slow drips: 16 × 1 byte / 2 s (one subject)", 16, 0, peak.growth, f"{len(cut)}×cut", 0.0, note)
    row.seconds = time.monotonic() - start
    bench.rows.append(row)
    print(_format(row), flush=True)
    return row


def main() -> int:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    header_limit = batch_header_limit(DEFAULTS.max_batch_tiles)
    zstd = {"Content-Type": BATCH_MEDIA_TYPE, "Content-Encoding": "zstd"}
    with tempfile.TemporaryDirectory() as tmp:
        bench = Bench(Path(tmp))
        bomb16, bomb63 = header_bomb(16 * MiB), header_bomb(63 * MiB)
        uploads = [max_upload(0), max_upload(MAX_READ_TILES)]
        same = json.dumps({"tiles": [{"tx": 0, "ty": 99}] * 256})
        distinct = json.dumps({"tiles": [{"tx": i, "ty": 99} for i in range(MAX_READ_TILES)]})
        anon = httpx.Client(base_url=bench.server.url, timeout=60)
        print(f"{'request':<44} {'n':>3} {'limit MiB':>8} {'RSS+ MiB':>9} {'check':>9} {'s':>7}  ok   statuses  note")

        def post(client_of: Callable[[], httpx.Client], path: str, body: bytes | str, headers: dict) -> Callable:
            return lambda i: client_of().post(path, content=body, headers=headers).status_code

        w, rd = (lambda: bench.write), (lambda: bench.read)
        bw, br = batch_write_path(MAP), batch_read_path(MAP)
        ident = {"Content-Type": "application/json", "Accept-Encoding": "identity"}
        note16 = f"{len(bomb16)} B zstd → 16 MiB header"
        bench.measure("zstd batch, header of tiny items (16 MiB)", header_limit, post(w, bw, bomb16, zstd), note=note16)
        note63 = f"{len(bomb63)} B zstd → 63 MiB header"
        bench.measure("zstd batch, header of tiny items (63 MiB)", header_limit, post(w, bw, bomb63, zstd), note=note63)
        bench.measure("16 × zstd header bomb (63 MiB) at once", header_limit, post(w, bw, bomb63, zstd), count=16)
        limit = DEFAULTS.batch_body_limit
        note = f"{MAX_READ_TILES} tiles, {len(uploads[0])} B on the wire"
        bench.measure(
            "largest zstd batch write (decoded)",
            limit,
            lambda i: bench.write.post(bw, content=uploads[0], headers=zstd).status_code,
            note=note,
        )
        bench.measure(
            "16 × largest zstd batch write at once",
            limit,
            lambda i: bench.write.post(bw, content=uploads[i % 2], headers=zstd).status_code,
            count=16,
        )
        bench.measure("tiles:read of one tile ×256 (read token)", TILE, post(rd, br, same, ident), note="answered once")
        bench.measure("16 × tiles:read of one tile ×256", TILE, post(rd, br, same, ident), count=16)
        big = DEFAULTS.max_batch_read_bytes
        note = f"{MAX_READ_TILES} distinct tiles"
        bench.measure("largest tiles:read (identity)", big, post(rd, br, distinct, ident), note=note)
        bench.measure("16 × largest tiles:read at once", big, post(rd, br, distinct, ident), count=16)
        over = json.dumps({"tiles": [{"tx": i, "ty": 99} for i in range(MAX_READ_TILES + 1)]})
        bench.measure("tiles:read one tile over the answer cap", big, post(rd, br, over, ident))
        anon_body = b"{" + b" " * (200 * 1024) + b"}"
        jhead = {"Content-Type": "application/json"}

        def anonymous(i: int) -> int:  # 7 each: 112 requests, 16 at a time
            codes = [anon.post(f"{ADMIN_PREFIX}/quarantine", content=anon_body, headers=jhead) for _ in range(7)]
            return codes[-1].status_code

        bench.measure(
            "112 × anonymous 200 KiB JSON to admin route",
            DEFAULTS.max_json_body_bytes,
            anonymous,
            count=16,
            note="16 at a time",
        )
        elements = b"[" + b"{}," * (DEFAULTS.max_json_body_bytes // 3 - 2) + b"{}]"
        bench.measure(
            "JSON of tiny elements to PUT /v1/maps (write)",
            DEFAULTS.max_json_body_bytes,
            lambda i: bench.write.put(map_path("x"), content=elements, headers=jhead).status_code,
        )
        two = compress(bytes(TILE)) + compress(bytes(TILE))
        bench.measure(
            "zstd tile PUT of two frames",
            DEFAULTS.max_body_bytes,
            lambda i: (
                bench.write.put(
                    "/v1/maps/hostile/tiles/0/99",
                    content=two,
                    headers={"Content-Encoding": "zstd", "If-Match": "*", "Content-Type": "application/octet-stream"},
                ).status_code
            ),
            note="both frames read: 400",
        )
        drip_case(bench)
        anon.close()
        bench.write.close()
        bench.read.close()
        bench.server.stop()
    failed = [r for r in bench.rows if not r.ok]
    for r in failed:
        print(f"FAIL: {r.name}: RSS +{r.growth / MiB:.1f} MiB", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
