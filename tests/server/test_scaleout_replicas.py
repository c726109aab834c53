"""Several ``nmp-server --backend s3`` replicas on one bucket and one database, end to end over HTTP.

Real processes (``LiveServer``) over the session's PostgreSQL and SeaweedFS (tests/scaleout_fixtures.py),
tokens on with the test key (every replica trusts it, as replicas behind one issuer do):

* the contention test of tests/server/test_e2e.py (16 writers × 50 read-modify-write increments of
  one tile), its writers spread over two replicas: exactly 800, one unforked chain (~45 s here: the
  tile's commits are serial, ~28 ms each uncontended, and the 412 back-offs of 16 writers add to it);
* three replicas SIGKILLed at random moments (at the next PUT in flight on them) and restarted,
  while the others serve and six writers (two per tile, on different replicas) go on: no
  acknowledged increment lost, none applied twice (a PUT whose answer died with its replica is
  retried on another with the same Idempotency-Key), and every tile read with plain zarr-python
  from the bucket is its head commit.
"""

from __future__ import annotations

import hashlib
import random
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import psycopg
import pytest
from zarr.storage import ObjectStore

from nmp.contract.api import IDEMPOTENCY_HEADER, Commit, map_path, tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile
from nmp.server.storage.s3_postgres import open_bucket, read_tile_from_bucket
from tests.server.test_e2e import CONFIG, IDENTITY, SHAPE, all_commits, assert_chain, payload
from tests.support import LiveServer
from tests.support.auth import TEST_PUBLIC_KEY, bearer

pytestmark = [pytest.mark.scaleout, pytest.mark.e2e]

OCTETS = {"Content-Type": "application/octet-stream", **IDENTITY}  # tile writes; a map's config is JSON
JSON = {"Content-Type": "application/json"}
KILLS = 10


def replica_env(s3_server) -> dict[str, str]:
    """What every replica gets: the test token key, the bucket's keys, short storage timeouts."""
    return {
        "NMP_SERVER_AUTH": "true",
        "NMP_SERVER_AUTH_PUBLIC_KEY": TEST_PUBLIC_KEY.decode(),
        "NMP_SERVER_S3_ACCESS_KEY": s3_server.access_key,
        "NMP_SERVER_S3_SECRET_KEY": s3_server.secret_key,
        "NMP_SERVER_S3_REGION": s3_server.region,
        "NMP_SERVER_STORAGE_TIMEOUT_S": "3",
    }


@pytest.fixture
def start_replicas(
    tmp_path: Path, s3_server, bucket: str, database_url: str
) -> Iterator[Callable[[int], list[LiveServer]]]:
    """``start_replicas(n)``: n replicas on the test's bucket and database, started (stopped at teardown)."""
    started: list[LiveServer] = []

    def start(n: int) -> list[LiveServer]:
        args = ("--s3-url", s3_server.endpoint_url, "--bucket", bucket, "--database-url", database_url)
        for _ in range(n):
            live = LiveServer(
                tmp_path / f"replica-{len(started)}", backend="s3", extra_args=args, env=replica_env(s3_server)
            )
            started.append(live)
            live.start()
        return started[-n:]

    yield start
    for live in started:
        live.stop()


def client(url: str, subject: str, **kwargs) -> httpx.Client:
    return httpx.Client(base_url=url, headers={**bearer(subject, "admin"), **OCTETS}, timeout=30.0, **kwargs)


def counter(content: bytes) -> np.ndarray:
    return np.frombuffer(content, dtype="<f2").reshape(SHAPE)


def assert_bucket_holds_heads(s3_server, bucket: str, map_id: str, log: list[Commit]) -> int:
    """zarr-python over the bucket, no server code but the S3 client's settings: each tile is its head commit."""
    reader = ObjectStore(
        open_bucket(
            s3_server.endpoint_url,
            bucket,
            region=s3_server.region,
            access_key=s3_server.access_key,
            secret_key=s3_server.secret_key,
            timeout_s=5.0,
        ),
        read_only=True,
    )
    heads = {TileKey(c.tx, c.ty): c for c in sorted(log, key=lambda c: c.seq)}
    for key, commit in heads.items():
        tile = read_tile_from_bucket(reader, map_id, key)
        assert hashlib.sha256(encode_tile(tile)).hexdigest() == commit.sha256, key
    return len(heads)


# -- the contention test, across replicas ---------------------------------------------------------


def test_contended_increments_across_two_replicas_end_exactly_at_800(
    start_replicas: Callable[[int], list[LiveServer]], s3_server, bucket: str
) -> None:
    writers, increments, replicas = 16, 50, 2
    servers = start_replicas(replicas)
    m, key = f"counter-{replicas}", TileKey(3, -3)
    url = tile_path(m, key)
    with client(servers[0].url, "setup") as http:
        assert http.put(map_path(m), json=CONFIG, headers=JSON).status_code == 201
        assert http.put(url, content=payload(0), headers={"If-None-Match": "*"}).status_code == 201
    conflicts = [0] * writers
    failures: list[BaseException] = []
    start = threading.Barrier(writers)

    def writer(n: int) -> None:
        try:
            with client(servers[n % replicas].url, f"car-{n}") as http:  # writer n talks to replica n % replicas
                start.wait()
                done = 0
                while done < increments:
                    r = http.get(url)
                    w = http.put(
                        url, content=encode_tile(counter(r.content) + 1), headers={"If-Match": r.headers["ETag"]}
                    )
                    if w.status_code == 200:
                        done += 1
                    elif w.status_code == 412:  # another writer (on any replica) got there first: rebase
                        conflicts[n] += 1
                        time.sleep(random.uniform(0, 0.5))  # as in test_e2e: spreads the retries
                    else:
                        raise AssertionError(f"unexpected {w.status_code}: {w.text}")
        except BaseException as exc:  # surfaced in the main thread
            failures.append(exc)

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not failures, failures[0]

    for server in servers:  # every replica serves the same final version
        with client(server.url, "check") as http:
            final = http.get(url)
            assert (counter(final.content) == writers * increments).all()
            log = all_commits(http, m)
    assert len(log) == writers * increments + 1
    assert_chain(log)
    assert log[-1].etag == final.headers["ETag"]
    assert log[-1].sha256 == hashlib.sha256(final.content).hexdigest()
    assert sum(conflicts) > 0  # the replicas did contend
    assert {c.writer for c in log[1:]} == {f"car-{n}" for n in range(writers)}
    assert assert_bucket_holds_heads(s3_server, bucket, m, log) == 1


# -- SIGKILLs while writers go on ------------------------------------------------------------------


class _Replicas:
    """The replicas, which ones are up, and the PUTs in flight on each (for the chaos thread to aim at)."""

    def __init__(self, servers: list[LiveServer]) -> None:
        self.servers = servers
        self.in_flight = [0] * len(servers)
        self.lock = threading.Lock()

    def url(self, i: int) -> str:
        return self.servers[i % len(self.servers)].url


class _IncrementWriter(threading.Thread):
    """Increments its tile again and again, each PUT with a fresh Idempotency-Key; a PUT whose answer is
    lost (its replica died) is sent again, unchanged, to the next replica until it has an answer."""

    def __init__(self, replicas: _Replicas, map_id: str, key: TileKey, n: int) -> None:
        super().__init__(name=f"writer-{n}")
        self.replicas, self.map_id, self.key, self.at = replicas, map_id, key, n
        self.stop = threading.Event()
        self.acked: list[str] = []  # the ETags of the increments acknowledged to this writer
        self.lost_answers = self.retried_503 = 0
        self.failure: BaseException | None = None
        self.clients: dict[int, httpx.Client] = {}  # one keep-alive connection per replica

    def _send(self, method: str, **kwargs) -> httpx.Response:
        """The request on the current replica; on a connection failure, the same request on the next one."""
        putting = method == "PUT"
        while True:
            i = self.at % len(self.replicas.servers)
            if i not in self.clients:
                self.clients[i] = client(self.replicas.url(i), self.name)
            with self.replicas.lock:
                self.replicas.in_flight[i] += putting
            try:
                return self.clients[i].request(method, tile_path(self.map_id, self.key), **kwargs)
            except httpx.TransportError:
                self.lost_answers += putting
                self.clients.pop(i).close()
                self.at += 1
                time.sleep(0.02)
            finally:
                with self.replicas.lock:
                    self.replicas.in_flight[i] -= putting

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                r = self._send("GET")
                assert r.status_code == 200, r.text
                body = encode_tile(counter(r.content) + 1)
                headers = {"If-Match": r.headers["ETag"], IDEMPOTENCY_HEADER: uuid.uuid4().hex}
                while True:
                    w = self._send("PUT", content=body, headers=headers)
                    if w.status_code != 503:
                        break
                    assert "Retry-After" in w.headers, w.text  # a replica's lock waits on a dead session
                    self.retried_503 += 1
                    time.sleep(0.1)
                self.at += 1  # the next increment on the next replica: each replica always has writes to die in
                if w.status_code == 200:  # new, or the replay of the same key's commit: counted once either way
                    self.acked.append(w.headers["ETag"])
                    time.sleep(0.02)  # leave the 2 cores some room for the restarts
                elif w.status_code == 412:
                    time.sleep(random.uniform(0, 0.05))
                else:
                    raise AssertionError(f"unexpected {w.status_code}: {w.text}")
        except BaseException as exc:  # surfaced in the main thread
            self.failure = exc
        finally:
            for http in self.clients.values():
                http.close()


class _Chaos(threading.Thread):
    """SIGKILL a random replica ``kills`` times, at the next PUT in flight on it (plus 0-30 ms), and restart it.

    Kills come every 0.3-0.8 s, so a restart (~2 s) may still be under way at the next one; a replica
    is killed only while another is up, so some replica always serves.
    """

    def __init__(self, replicas: _Replicas, writers: list[_IncrementWriter], kills: int, seed: int) -> None:
        super().__init__(daemon=True)
        self.replicas, self.writers, self.kills, self.rng = replicas, writers, kills, random.Random(seed)
        self.done = self.mid_write = 0
        self.acks_while_down: list[int] = []  # increments acknowledged while each killed replica was down
        self.errors: list[BaseException] = []
        self.down: set[int] = set()
        self.restart_s: list[float] = []

    def acks(self) -> int:
        return sum(len(w.acked) for w in self.writers)

    def _restart(self, i: int, acks_at_kill: int) -> None:
        try:
            time.sleep(self.rng.uniform(0.0, 0.3))
            started = time.monotonic()
            self.replicas.servers[i].start()
            self.restart_s.append(round(time.monotonic() - started, 1))
            self.acks_while_down.append(self.acks() - acks_at_kill)
        except BaseException as exc:
            self.errors.append(exc)
        finally:
            self.down.discard(i)

    def run(self) -> None:
        restarts = []
        try:
            for _ in range(self.kills):
                time.sleep(self.rng.uniform(0.3, 0.8))
                while len(self.down) >= len(self.replicas.servers) - 1:  # keep one up
                    time.sleep(0.01)
                i = self.rng.choice([j for j in range(len(self.replicas.servers)) if j not in self.down])
                deadline = time.monotonic() + 1.0
                while not self.replicas.in_flight[i] and time.monotonic() < deadline:
                    time.sleep(0.001)
                time.sleep(self.rng.uniform(0.0, 0.03))  # before, during or after its commit
                self.mid_write += self.replicas.in_flight[i] > 0
                self.down.add(i)
                self.replicas.servers[i].kill()
                self.done += 1
                restarts.append(threading.Thread(target=self._restart, args=(i, self.acks())))
                restarts[-1].start()
        except BaseException as exc:
            self.errors.append(exc)
        finally:
            for t in restarts:
                t.join(60)


def test_sigkilled_replicas_lose_no_acknowledged_increment(
    start_replicas: Callable[[int], list[LiveServer]], s3_server, bucket: str, database_url: str
) -> None:
    replicas = _Replicas(start_replicas(3))
    m = "chaos"
    keys = [TileKey(0, 0), TileKey(1, 0), TileKey(-2, 5)]
    with client(replicas.url(0), "setup") as http:
        assert http.put(map_path(m), json=CONFIG, headers=JSON).status_code == 201
        for key in keys:
            assert http.put(tile_path(m, key), content=payload(0), headers={"If-None-Match": "*"}).status_code == 201
    # Two writers per tile, each starting on another replica: the tiles are contended across replicas.
    writers = [_IncrementWriter(replicas, m, keys[n // 2], n) for n in range(2 * len(keys))]
    chaos = _Chaos(replicas, writers, KILLS, seed=12)
    began = time.monotonic()
    for w in writers:
        w.start()
    chaos.start()
    chaos.join(120)
    for w in writers:
        w.stop.set()
    for w in writers:
        w.join(60)
    assert not chaos.errors, chaos.errors[0]
    for w in writers:
        assert w.failure is None, w.failure
    report = {
        "kills": chaos.done,
        "kills_with_a_put_in_flight": chaos.mid_write,
        "acks": chaos.acks(),
        "acks_while_down": chaos.acks_while_down,
        "restart_s": chaos.restart_s,
        "seconds": round(time.monotonic() - began, 1),
        "lost_answers_retried": sum(w.lost_answers for w in writers),
        "503_retried": sum(w.retried_503 for w in writers),
    }
    print("replica chaos:", report)
    assert chaos.done >= KILLS and chaos.mid_write >= KILLS // 2, report
    assert all(n > 0 for n in chaos.acks_while_down), report  # the others kept serving
    assert report["lost_answers_retried"] > 0, report  # some answers did die with their replica

    # A replica killed between its commit and its publish leaves a head in its staged object; a replica's
    # start sweeps (publishes) such heads, as does a later write or read of the tile.
    unpublished = _query(database_url, "SELECT count(*) FROM heads WHERE source IS NOT NULL")[0][0]
    replicas.servers[0].restart()
    assert _query(database_url, "SELECT count(*) FROM heads WHERE source IS NOT NULL")[0][0] == 0, unpublished

    with client(replicas.url(1), "check") as http:
        log = all_commits(http, m)
        assert_chain(log)
        for key in keys:
            ours = [e for w in writers if w.key == key for e in w.acked]
            tile_log = [c for c in log if TileKey(c.tx, c.ty) == key]
            # exactly the acknowledged increments: none lost, none applied twice
            assert len(ours) == len(set(ours)) == len(tile_log) - 1, (key, report)
            assert set(ours) == {c.etag for c in tile_log[1:]}, key
            final = http.get(tile_path(m, key))
            assert final.headers["ETag"] == tile_log[-1].etag
            assert (counter(final.content) == len(ours)).all(), (key, len(ours))
    assert assert_bucket_holds_heads(s3_server, bucket, m, log) == len(keys)


def _query(database_url: str, sql: str) -> list[tuple]:
    with psycopg.connect(database_url, autocommit=True) as conn:
        return conn.execute(sql).fetchall()
