"""A replica whose PostgreSQL hangs: every answer within its bound, /healthz at once, nothing acknowledged lost.

A real ``nmp-server --backend s3`` (``LiveServer``) over the session's PostgreSQL and SeaweedFS
(tests/scaleout_fixtures.py).  Every process of the PostgreSQL cluster (the postmaster, then each process
under it) is SIGSTOPped for :data:`FREEZE_S`: the server's ``statement_timeout`` cannot fire and
the kernel keeps the TCP connections alive, so only the replica's own bounds can answer.  While it
is frozen:

* ``/healthz`` answers within 1 s, 503 ``degraded`` with ``"database": "timeout"`` (the bucket ok);
* single-tile GETs and PUTs, a batch read and the commit log, two waves of them at once, are each
  answered 503 with ``Retry-After`` within the documented bound (docs/api.md "Timeouts").

After SIGCONT: /healthz is 200 again, every write acknowledged before is there, each PUT answered
503 during the freeze either committed (its retry with the same Idempotency-Key replays that commit)
or left nothing visible (the tile still has its old head), and writes succeed again.
"""

from __future__ import annotations

import glob
import os
import signal
import threading
import time
import uuid
from pathlib import Path

import httpx
import psycopg
import pytest

from nmp.contract.api import IDEMPOTENCY_HEADER, batch_read_path, commits_path, map_path, tile_path
from nmp.contract.geometry import TileKey
from tests.server.test_e2e import CONFIG, IDENTITY, all_commits, assert_chain, payload
from tests.server.test_scaleout_replicas import replica_env
from tests.support import LiveServer
from tests.support.auth import bearer

pytestmark = [pytest.mark.scaleout, pytest.mark.e2e]

STORAGE_TIMEOUT_S = 2  # NMP_SERVER_STORAGE_TIMEOUT_S: each statement, connection wait, S3 request
DEADLINE_S = 8  # NMP_SERVER_READ_TIMEOUT_S and NMP_SERVER_WRITE_TIMEOUT_S
BOUND_S = DEADLINE_S + 1.5  # every answer while frozen (the slack: a loaded CI machine)
FREEZE_S = 40  # a database hung for 40 s: three waves of requests, each answered within the bound
KEYS = [TileKey(tx, 2) for tx in range(4)]
OCTETS = {"Content-Type": "application/octet-stream", **IDENTITY}
JSON = {"Content-Type": "application/json"}


@pytest.fixture
def replica(tmp_path: Path, s3_server, bucket: str, database_url: str):
    env = {
        **replica_env(s3_server),
        "NMP_SERVER_STORAGE_TIMEOUT_S": str(STORAGE_TIMEOUT_S),
        "NMP_SERVER_READ_TIMEOUT_S": str(DEADLINE_S),
        "NMP_SERVER_WRITE_TIMEOUT_S": str(DEADLINE_S),
    }
    args = ("--s3-url", s3_server.endpoint_url, "--bucket", bucket, "--database-url", database_url)
    live = LiveServer(tmp_path / "replica", backend="s3", extra_args=args, env=env).start()
    yield live
    live.stop()


def _cluster(postmaster: int) -> list[int]:
    """The postmaster and every process under it (each backend is a process group of its own: ``setsid``)."""
    parents: dict[int, int] = {}
    for stat_path in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat_path) as f:
                fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": state, ppid, ...
        except OSError:  # exited while we looked
            continue
        parents[int(stat_path.split("/")[2])] = int(fields[1])
    cluster = [postmaster]
    for pid in cluster:  # grows as children are found
        cluster += [child for child, parent in parents.items() if parent == pid]
    return cluster


def _signal(pids: list[int], sig: signal.Signals) -> None:
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def _client(url: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={**bearer("car-1", "admin"), **OCTETS}, timeout=60.0)


def _timed(http: httpx.Client, method: str, url: str, **kwargs) -> tuple[httpx.Response | BaseException, float]:
    start = time.monotonic()
    try:
        answer: httpx.Response | BaseException = http.request(method, url, **kwargs)
    except BaseException as exc:  # httpx timeouts, reported by the caller
        answer = exc
    return answer, time.monotonic() - start


def _health(url: str) -> tuple[httpx.Response, float]:
    start = time.monotonic()
    r = httpx.get(url + "/healthz", timeout=1.0)  # raises if it takes longer
    return r, time.monotonic() - start


class _Wave:
    """GETs, If-Match PUTs (each with its own Idempotency-Key), a batch read and the commit log, at once."""

    def __init__(self, url: str, map_id: str, heads: dict[TileKey, str], value: float) -> None:
        self.url, self.map_id, self.heads, self.value = url, map_id, heads, value
        self.answers: list[tuple[str, httpx.Response | BaseException, float]] = []
        self.puts: dict[TileKey, str] = {}  # the Idempotency-Key each tile's PUT carried
        self._lock = threading.Lock()

    def _one(self, what: str, method: str, url: str, **kwargs) -> None:
        with _client(self.url) as http:
            answer, took = _timed(http, method, url, **kwargs)
        with self._lock:
            self.answers.append((what, answer, took))

    def run(self) -> None:
        jobs = []
        for key, etag in self.heads.items():
            jobs.append(("GET", "GET", tile_path(self.map_id, key), {}))
            idem = self.puts[key] = uuid.uuid4().hex
            headers = {"If-Match": etag, IDEMPOTENCY_HEADER: idem}
            put = {"content": payload(self.value), "headers": headers}
            jobs.append(("PUT", "PUT", tile_path(self.map_id, key), put))
        tiles = [{"tx": k.tx, "ty": k.ty} for k in self.heads]
        jobs.append(("batch read", "POST", batch_read_path(self.map_id), {"json": {"tiles": tiles}, "headers": JSON}))
        jobs.append(("commit log", "GET", commits_path(self.map_id), {}))
        threads = [threading.Thread(target=self._one, args=(w, m, u), kwargs=kw) for w, m, u, kw in jobs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def check(self) -> None:
        for what, answer, took in self.answers:
            assert isinstance(answer, httpx.Response), f"{what}: no answer: {answer!r}"
            assert answer.status_code == 503, f"{what}: {answer.status_code} {answer.text}"
            assert answer.headers.get("Retry-After"), f"{what}: 503 without Retry-After"
            assert took <= BOUND_S, f"{what}: answered after {took:.1f} s (bound {BOUND_S} s)"


def test_a_frozen_database_gets_bounded_answers_and_loses_no_acknowledged_write(
    replica: LiveServer, postgres_server, database_url: str
) -> None:
    m = "frozen"
    heads: dict[TileKey, str] = {}
    with _client(replica.url) as http:
        assert http.put(map_path(m), json=CONFIG, headers=JSON).status_code == 201
        for i, key in enumerate(KEYS):
            r = http.put(tile_path(m, key), content=payload(i), headers={"If-None-Match": "*"})
            assert r.status_code == 201, r.text
            heads[key] = r.headers["ETag"]  # acknowledged
    health, _ = _health(replica.url)
    assert health.status_code == 200 and health.json()["database"] == "ok"

    waves: list[_Wave] = []
    postmaster = postgres_server.process.pid
    os.kill(postmaster, signal.SIGSTOP)  # first: it forks no backend while the others are stopped
    frozen_at = time.monotonic()
    cluster = [postmaster]
    try:
        cluster = _cluster(postmaster)
        _signal(cluster, signal.SIGSTOP)
        # /healthz never waits on the database: within 1 s each time, degraded within a few seconds.
        while True:
            health, took = _health(replica.url)
            assert took < 1.0
            if health.status_code == 503:
                break
            assert time.monotonic() - frozen_at < 5, "/healthz still says ok 5 s into the freeze"
            time.sleep(0.2)
        body = health.json()
        assert body["status"] == "degraded" and body["database"] == "timeout", body
        assert body["object_store"] == "ok" and health.headers.get("Retry-After"), body

        for value in (100.0, 200.0, 300.0):  # later waves meet the connections the first one left behind
            wave = _Wave(replica.url, m, heads, value)
            runner = threading.Thread(target=wave.run)
            runner.start()
            while runner.is_alive():  # /healthz answers at once while the requests wait
                health, took = _health(replica.url)
                assert took < 1.0 and health.status_code == 503, (took, health.text)
                time.sleep(0.5)
            wave.check()
            waves.append(wave)
        assert time.monotonic() - frozen_at < FREEZE_S, "the waves took longer than the freeze"
        while time.monotonic() - frozen_at < FREEZE_S:  # to the end of the freeze, health still answers at once
            health, took = _health(replica.url)
            assert took < 1.0 and health.status_code == 503, (took, health.text)
            time.sleep(0.5)
    finally:
        _signal(cluster, signal.SIGCONT)

    deadline = time.monotonic() + 15
    while (health := _health(replica.url)[0]).status_code != 200:
        assert time.monotonic() < deadline, f"/healthz still degraded 15 s after SIGCONT: {health.text}"
        time.sleep(0.2)
    assert health.json()["database"] == "ok"
    with _client(replica.url) as http:  # the pool reconnects within its short back-off
        while (r := http.get(tile_path(m, KEYS[0]))).status_code != 200:
            assert r.status_code == 503 and time.monotonic() < deadline, r.text
            time.sleep(0.2)

    with psycopg.connect(database_url) as db:
        committed = dict(
            db.execute(
                "SELECT idempotency_key, etag FROM commits WHERE map_id = %s AND idempotency_key IS NOT NULL", (m,)
            ).fetchall()
        )
    with _client(replica.url) as http:
        for key in KEYS:
            current = http.get(tile_path(m, key))
            assert current.status_code == 200, current.text
            landed = [committed[w.puts[key]] for w in waves if w.puts[key] in committed]
            # Each PUT answered 503 either committed (the head is its commit, or the other wave's on it)
            # or left nothing visible (the head is still the write acknowledged before the freeze).
            assert current.headers["ETag"] == (landed[-1] if landed else heads[key]), (key, landed)
            # A retry with the same Idempotency-Key finds the commit of a PUT that landed.
            for wave in waves:
                if wave.puts[key] in committed:
                    retry = http.put(
                        tile_path(m, key),
                        content=payload(wave.value),
                        headers={"If-Match": heads[key], IDEMPOTENCY_HEADER: wave.puts[key]},
                    )
                    assert retry.status_code == 200 and retry.headers["ETag"] == committed[wave.puts[key]]
            # Writes work again.
            again = http.put(tile_path(m, key), content=payload(7.0), headers={"If-Match": current.headers["ETag"]})
            assert again.status_code == 200, again.text
        log = all_commits(http, m)
    assert_chain(log)
    first = {(c.tx, c.ty): c.etag for c in reversed(log)}  # each tile's first commit
    assert all(first[(k.tx, k.ty)] == heads[k] for k in KEYS)  # the acknowledged writes are in the log
    assert len(log) == 2 * len(KEYS) + len(committed)  # the creations, the frozen PUTs that landed, the last writes
