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
(``pg_stat_database.xact_commit``), rows written, WAL bytes (``pg_current_wal_lsn`` before and
after) and database growth per commit, S3 requests and bytes per commit, and per GET: a version's
first identity GET, later identity GETs and zstd GETs (each a 307 to a presigned URL of the version
object or of the identity object its write left beside it: the replica sends no S3 request).
PostgreSQL publishes a session's statistics when the session ends, so each measured batch runs on
a freshly started replica that is stopped before the counters are read; what a replica costs by
starting, stopping and idling (health checks) is measured and subtracted (``costs``).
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
    serving.seed(url, None)
    root.mkdir(parents=True, exist_ok=True)
    paths = [tile_path(serving.MAP, k) for k in serving.KEYS]
    script = serving.wrk_script(root / "get-identity.lua", paths, [{"Accept-Encoding": "identity"}] * len(paths))
    out = {"PUT": serving.put_load(url, writers, hot=False, seconds=seconds), "GET": serving.wrk(url, script, seconds)}
    print(f"  {label}: {out['PUT'].rate:.1f} commits/s, {out['GET'].rate:.0f} GET/s", flush=True)
    return out


def s3_replica(root: Path, s3_url: str, bucket: str, dsn: str, s3: SeaweedS3) -> LiveServer:
    env = {
        **NO_AUTH,
        "NMP_SERVER_S3_PRESIGN_READS": "true",  # GETs of a version: 307 to the bucket
        "NMP_SERVER_S3_ACCESS_KEY": s3.access_key,
        "NMP_SERVER_S3_SECRET_KEY": s3.secret_key,
        "NMP_SERVER_S3_REGION": s3.region,
    }
    args = ("--s3-url", s3_url, "--bucket", bucket, "--database-url", dsn)
    return LiveServer(root, backend="s3", extra_args=args, env=env)


IDENTITY = {**serving.OCTETS, "Accept-Encoding": "identity"}
ZSTD = {**serving.OCTETS, "Accept-Encoding": "zstd"}


def costs(replica: LiveServer, meter: CostMeter, commits: int) -> dict[str, dict[str, float]]:
    """Per commit and per GET, each batch on a fresh replica; what a replica costs by itself is subtracted.

    A replica costs PostgreSQL something by just running (its health check's ``SELECT 1`` once a
    second) and once per start and stop; both are measured idle and subtracted.  A replica's first
    request also loads the map's config (one query): the commit figure is the difference between a
    batch of ``commits + 1`` and one of 1 commit.  GETs do not follow the redirect: what the replica
    answers is counted (a 307 to a version object in the bucket, or the bytes); the redirects are
    followed afterwards, outside the batch, to check the bytes.
    """
    keys = serving.KEYS

    def batch(work: Callable[[httpx.Client], None]) -> tuple[dict[str, float], float]:
        before = meter.read()
        replica.start()
        with httpx.Client(base_url=replica.url, headers=serving.OCTETS, timeout=60) as http:
            began = time.perf_counter()
            work(http)
            elapsed = time.perf_counter() - began
        replica.stop()
        return meter.diff(meter.read(), before), elapsed

    def commit_loop(n: int) -> Callable[[httpx.Client], None]:
        def work(http: httpx.Client) -> None:
            tile = np.random.default_rng(n).standard_normal(serving.SHAPE).astype(np.float16)
            etag = http.head(tile_path(serving.MAP, keys[0])).headers["ETag"]
            for i in range(n):
                tile[0, 0, 0] = i
                w = http.put(tile_path(serving.MAP, keys[0]), content=encode_tile(tile), headers={"If-Match": etag})
                assert w.status_code == 200, w.text
                etag = w.headers["ETag"]

        return work

    located: list[str] = []

    def get_all(headers: dict[str, str], status: int) -> Callable[[httpx.Client], None]:
        def work(http: httpx.Client) -> None:
            for k in keys:
                r = http.get(tile_path(serving.MAP, k), headers=headers)
                assert r.status_code == status, (r.status_code, r.headers)
                if status == 307:
                    located.append(r.headers["Location"])

        return work

    def new_versions(http: httpx.Client) -> None:  # versions no client has read yet (not measured)
        rng = np.random.default_rng(7)
        for k in keys:
            etag = http.head(tile_path(serving.MAP, k)).headers["ETag"]
            tile = rng.standard_normal(serving.SHAPE).astype(np.float16)
            assert http.put(tile_path(serving.MAP, k), content=encode_tile(tile), headers={"If-Match": etag}).is_success

    replica.stop()
    idle, _ = batch(lambda http: None)
    waited, waited_s = batch(lambda http: time.sleep(10.0))
    per_second = {k: (v - idle.get(k, 0)) / waited_s for k, v in waited.items()}

    def net(result: tuple[dict[str, float], float], n: int, base: tuple[dict[str, float], float]) -> dict[str, float]:
        (total, seconds), (minus, minus_s) = result, base
        return {
            k: (v - minus.get(k, 0) - per_second.get(k, 0) * (seconds - minus_s)) / n
            for k, v in total.items()
            if k != "pg_db_growth_bytes" or n > 1
        }

    one_commit = batch(commit_loop(1))
    written = batch(commit_loop(commits + 1))
    batch(new_versions)
    first_identity = batch(get_all(IDENTITY, 307))  # each write left its identity object: no read comes to the app
    later_identity = batch(get_all(IDENTITY, 307))
    zstd = batch(get_all(ZSTD, 307))
    for url in located:  # the bucket answers with the version's bytes (signed for 5 minutes)
        assert httpx.get(url).status_code == 200, url
    no_work = (idle, 0.0)
    return {
        "start + stop of a replica (once)": idle,
        "idle replica, per second": per_second,
        "per commit (If-Match PUT, 1 MiB tile)": net(written, commits, one_commit),
        "per GET identity, a version's first (307)": net(first_identity, len(keys), no_work),
        "per GET identity, later (307)": net(later_identity, len(keys), no_work),
        "per GET zstd (307)": net(zstd, len(keys), no_work),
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

        print(f"costs: {args.commits} commits, 3 × 64 GETs on the 's3, 1 replica' store", flush=True)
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
    print("\ncosts on the s3 backend (PostgreSQL: pg_stat_database, WAL; S3: the replica's requests, counted at a")
    print("balancer in front of SeaweedFS; a client following a 307 fetches from the bucket, not counted here)")
    labels = list(cost)
    for i, label in enumerate(labels):
        print(f"  column {i + 1}: {label}")
    print("  (batches on fresh replicas, idle costs subtracted: ±0.05 is noise, e.g. an autovacuum worker's visit)")
    print(f"  {'':20}" + "".join(f"{i + 1:>12}" for i in range(len(labels))))
    for k in fields:
        print(f"  {k:20}" + "".join(f"{c.get(k, 0):>12.{0 if 'bytes' in k else 2}f}" for c in cost.values()))


def _field_order(name: str) -> tuple[int, str]:
    return (0 if name.startswith("pg_") else 1, name)


if __name__ == "__main__":
    main()
