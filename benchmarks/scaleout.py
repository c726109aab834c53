"""The scale-out backend's throughput and per-request costs, next to the local Zarr backend.

    python benchmarks/scaleout.py [--seconds 3] [--writers 4]

Starts everything itself on loopback, in a temporary folder: PostgreSQL and SeaweedFS
(tests.support.services), then, one after the other,

* ``zarr``: one ``nmp-server`` process on the local Zarr backend;
* ``s3 ×1``: one ``nmp-server --backend s3`` replica;
* ``s3 ×2``: two replicas on one bucket and database, behind ``tests.support.balancer.Balancer``
  (round robin over connections; the writers and wrk hold several connections, so both serve).

Each gets benchmarks/serving.py's 64 tiles of 32 × 128 × 128 float16 (1 MiB) and its loads:
commits/s of ``--writers`` threads looping If-Match read-modify-writes on distinct tiles
(``serving.put_load``) and GET/s of ``wrk -t2 -c32`` cycling over the 64 tiles (identity).
Auth is off (as in serving.py).  The replicas reach S3 through a counting ``Balancer`` in front of
SeaweedFS, which counts their S3 requests and request bytes (obstore has no counter).

Then the costs of one request on the s3 backend, for capacity planning: PostgreSQL transactions
(``pg_stat_database.xact_commit``), rows written, WAL bytes and database growth per commit, S3
requests and bytes per commit, and the same for a GET of a tile the replica does not hold yet
(cold) and of one it holds (warm).  PostgreSQL publishes a session's statistics when the session
ends, so each measured batch runs on a freshly started replica that is stopped before the counters
are read, and the cost of a start and stop alone is subtracted.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import psycopg

sys.path.insert(0, str(Path(__file__).parent))  # serving.py, run as a script from anywhere
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support: the servers the tests use too

import serving  # noqa: E402  (the loads: put_load, wrk, seed, get_scripts)

from nmp.contract.api import tile_path  # noqa: E402
from nmp.contract.wire import encode_tile  # noqa: E402
from tests.support import LiveServer  # noqa: E402
from tests.support.balancer import Balancer  # noqa: E402
from tests.support.services import PostgresServer, SeaweedS3  # noqa: E402

NO_AUTH = {"NMP_SERVER_AUTH": "false"}


@dataclass
class Counters:
    """PostgreSQL's and S3's counters at one moment (the database of one configuration)."""

    xact_commit: int
    tup_inserted: int
    tup_updated: int
    tup_deleted: int
    wal_lsn: str
    db_bytes: int
    s3_requests: dict[str, int]
    s3_body_bytes: dict[str, int]

    def minus(self, other: Counters, wal_bytes: int) -> dict[str, float]:
        methods = set(self.s3_requests) | set(other.s3_requests)
        return {
            "pg_transactions": self.xact_commit - other.xact_commit,
            "pg_rows_inserted": self.tup_inserted - other.tup_inserted,
            "pg_rows_updated": self.tup_updated - other.tup_updated,
            "pg_rows_deleted": self.tup_deleted - other.tup_deleted,
            "pg_wal_bytes": wal_bytes,
            "pg_db_growth_bytes": self.db_bytes - other.db_bytes,
            **{f"s3_{m}": self.s3_requests.get(m, 0) - other.s3_requests.get(m, 0) for m in sorted(methods)},
            "s3_bytes_sent": sum(self.s3_body_bytes.values()) - sum(other.s3_body_bytes.values()),
        }


class CostMeter:
    """Reads the counters of one database and of the S3 balancer; differences between two readings."""

    def __init__(self, pg: PostgresServer, database: str, s3_counter: Balancer) -> None:
        self.pg, self.database, self.s3_counter = pg, database, s3_counter

    def read(self) -> Counters:
        time.sleep(0.5)  # the stopped replica's PostgreSQL sessions finish exiting (and publish their stats)
        with psycopg.connect(self.pg.dsn, autocommit=True) as conn:
            row = conn.execute(
                "SELECT xact_commit, tup_inserted, tup_updated, tup_deleted, pg_current_wal_lsn()::text,"
                " pg_database_size(datname) FROM pg_stat_database WHERE datname = %s",
                (self.database,),
            ).fetchone()
        counts = self.s3_counter.counts
        return Counters(*row, dict(counts.requests), dict(counts.body_bytes))

    def wal_bytes(self, later: Counters, earlier: Counters) -> int:
        with psycopg.connect(self.pg.dsn, autocommit=True) as conn:
            return int(conn.execute("SELECT pg_wal_lsn_diff(%s, %s)", (later.wal_lsn, earlier.wal_lsn)).fetchone()[0])

    def diff(self, later: Counters, earlier: Counters) -> dict[str, float]:
        return later.minus(earlier, self.wal_bytes(later, earlier))


def measure(label: str, url: str, root: Path, seconds: float, writers: int) -> dict[str, serving.Load]:
    serving.seed(_At(url), root)
    script = serving.get_scripts(root)["GET identity"][0]
    out = {"PUT": serving.put_load(url, writers, hot=False, seconds=seconds), "GET": serving.wrk(url, script, seconds)}
    print(f"  {label}: {out['PUT'].rate:.1f} commits/s, {out['GET'].rate:.0f} GET/s", flush=True)
    return out


@dataclass
class _At:
    """What ``serving.seed`` needs of a server: its URL (here also a balancer's)."""

    url: str


def s3_replica(root: Path, s3_url: str, bucket: str, dsn: str, s3: SeaweedS3) -> LiveServer:
    env = {
        **NO_AUTH,
        "NMP_SERVER_S3_ACCESS_KEY": s3.access_key,
        "NMP_SERVER_S3_SECRET_KEY": s3.secret_key,
        "NMP_SERVER_S3_REGION": s3.region,
    }
    args = ("--s3-url", s3_url, "--bucket", bucket, "--database-url", dsn)
    return LiveServer(root, backend="s3", extra_args=args, env=env)


def costs(replica: LiveServer, meter: CostMeter, commits: int) -> dict[str, dict[str, float]]:
    """Per commit, per cold GET and per warm GET, each batch on a fresh replica, the start and stop subtracted."""
    keys = serving.KEYS

    def batch(work: Callable[[httpx.Client], None]) -> dict[str, float]:
        before = meter.read()
        replica.start()
        with httpx.Client(base_url=replica.url, headers=serving.OCTETS, timeout=60) as http:
            work(http)
        replica.stop()
        return meter.diff(meter.read(), before)

    def commit_loop(http: httpx.Client) -> None:
        tile = np.random.default_rng(2).standard_normal(serving.SHAPE).astype(np.float16)
        etag = http.head(tile_path(serving.MAP, keys[0])).headers["ETag"]
        for i in range(commits):
            tile[0, 0, 0] = i
            w = http.put(tile_path(serving.MAP, keys[0]), content=encode_tile(tile), headers={"If-Match": etag})
            assert w.status_code == 200, w.text
            etag = w.headers["ETag"]

    def get_all(times: int) -> Callable[[httpx.Client], None]:
        def work(http: httpx.Client) -> None:
            for _ in range(times):
                for k in keys:
                    assert http.get(tile_path(serving.MAP, k)).status_code == 200

        return work

    replica.stop()
    idle = batch(lambda http: None)
    written = batch(commit_loop)
    cold = batch(get_all(1))
    cold_and_warm = batch(get_all(3))

    def per(total: dict[str, float], n: int, *minus: dict[str, float]) -> dict[str, float]:
        return {k: (v - sum(m.get(k, 0) for m in minus)) / n for k, v in total.items()}

    return {
        "start + stop of a replica (once)": idle,
        "per commit (If-Match PUT, 1 MiB tile)": per(written, commits, idle),
        "per GET, tile not held by the replica": per(cold, len(keys), idle),
        "per GET, tile held (warm)": per(cold_and_warm, 2 * len(keys), idle, cold),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=3.0, help="length of each load run")
    p.add_argument("--writers", type=int, default=4, help="PUT threads, each on its own tile")
    p.add_argument("--commits", type=int, default=40, help="commits in the cost measurement")
    args = p.parse_args()
    if shutil.which("wrk") is None:
        raise SystemExit("wrk is needed: apt-get install -y wrk")
    root = Path(tempfile.mkdtemp(prefix="nmp-scaleout-"))
    pg = PostgresServer(Path(tempfile.mkdtemp(prefix="nmp-scaleout-pg-")))  # the postgres user must reach it
    s3 = SeaweedS3(root / "s3")
    servers: list[LiveServer] = []
    balancers: list[Balancer] = []
    results: dict[str, dict[str, serving.Load]] = {}
    try:
        began = time.perf_counter()
        pg.start()
        s3.start()
        s3_counter = Balancer([s3.endpoint_url], count_requests=True).start()
        balancers.append(s3_counter)
        print(f"PostgreSQL and SeaweedFS up in {time.perf_counter() - began:.1f} s; loads of {args.seconds:g} s")

        zarr = LiveServer(root / "zarr" / "store", env=NO_AUTH)
        servers.append(zarr.start())
        results["zarr, 1 process"] = measure("zarr, 1 process", zarr.url, root / "zarr", args.seconds, args.writers)
        zarr.stop()

        one = s3_replica(
            root / "s3x1" / "replica", s3_counter.url, s3.create_bucket("one"), pg.create_database("one"), s3
        )
        servers.append(one.start())
        results["s3, 1 replica"] = measure("s3, 1 replica", one.url, root / "s3x1", args.seconds, args.writers)

        bucket, dsn = s3.create_bucket("two"), pg.create_database("two")
        two = [s3_replica(root / "s3x2" / f"replica-{i}", s3_counter.url, bucket, dsn, s3) for i in range(2)]
        for r in two:
            servers.append(r.start())
        front = Balancer([r.url for r in two]).start()
        balancers.append(front)
        results["s3, 2 replicas"] = measure("s3, 2 replicas", front.url, root / "s3x2", args.seconds, args.writers)
        print(f"  (balancer connections per replica: {front.connections})")
        for r in two:
            r.stop()

        print(f"costs: {args.commits} commits, 64 cold and 128 warm GETs on the 's3, 1 replica' store", flush=True)
        cost = costs(one, CostMeter(pg, "one", s3_counter), args.commits)
        assert s3_counter.counts.unparsed == 0, "a chunked S3 request: the S3 counts are incomplete"
        total = time.perf_counter() - began
    finally:
        for b in balancers:
            b.stop()
        for s in servers:
            s.stop()
        s3.stop()
        pg.stop()
        shutil.rmtree(root, ignore_errors=True)
        shutil.rmtree(pg.root, ignore_errors=True)
    print_tables(results, cost, args)
    print(f"\n(all of it in {total:.0f} s)")


def print_tables(results: dict[str, dict[str, serving.Load]], cost: dict[str, dict[str, float]], args) -> None:
    print(f"\nthroughput ({args.writers} writers on distinct 1 MiB tiles; wrk -t2 -c32 GET identity)")
    head = ("commits/s", "PUT p50 ms", "PUT p99 ms", "GET/s", "GET MB/s", "GET p99 ms")
    print(f"{'':18}" + "".join(f"{h:>12}" for h in head))
    for label, r in results.items():
        put, get = r["PUT"], r["GET"]
        row = (put.rate, put.p50_ms, put.p99_ms, get.rate, get.mb_s, get.p99_ms)
        print(f"{label:18}" + "".join(f"{v:12.1f}" for v in row))
    fields = sorted({k for c in cost.values() for k in c}, key=_field_order)
    print("\ncosts on the s3 backend (PostgreSQL: pg_stat_database, WAL; S3: requests counted at a balancer in front)")
    print("  columns: start+stop of a replica (once) | per commit | per GET, tile not held | per GET, tile held")
    print("  (rows include TOAST chunks of the 1 MiB payload; batches are subtracted, so ±0.05 is noise)")
    for k in fields:
        print(f"  {k:20}" + "".join(f"{c.get(k, 0):>14.{0 if 'bytes' in k else 2}f}" for c in cost.values()))


def _field_order(name: str) -> tuple[int, str]:
    return (0 if name.startswith("pg_") else 1, name)


if __name__ == "__main__":
    main()
