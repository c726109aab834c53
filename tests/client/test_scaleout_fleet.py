"""A fleet over two s3-backend replicas behind a load balancer, through a 10 s outage of S3 or of PostgreSQL.

Eight vehicles (the tiny untrained model of ``conftest.py``, the small scene of test_fleet_faults.py)
drive against ``Balancer`` (tests/support/balancer.py), which spreads their connections over two
``nmp-server --backend s3`` replicas on one bucket and database.  Mid-fleet the session's object
store (first test) or PostgreSQL (second test) is stopped for 10 s and started again.  What the
clients saw is counted at their transport: during the outage the replicas answer 503 with
Retry-After (whole requests, or tiles inside a batch write), never a 500; the uploaders ride it out;
the fleet audit finds no lost and no duplicated observation; writes committed after the outage
show that service resumed without anyone restarting a replica.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import Counter
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np
import pytest

from nmp.client.fleet import run_fleet
from nmp.client.inference import FrozenModel
from nmp.contract.api import map_path, tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile
from tests.client.test_fleet_faults import all_commits, small_scene
from tests.server.test_scaleout_replicas import replica_env
from tests.support import LiveServer
from tests.support.auth import bearer, token
from tests.support.balancer import Balancer

pytestmark = [pytest.mark.scaleout, pytest.mark.e2e]

VEHICLES = 8
FRAMES = 30  # per vehicle
FRAME_PAUSE_S = 0.5  # the fleet drives ~15 s: the outage (from ~2 s, 10 s long) falls inside
OUTAGE_S = 10.0


class CountAnswers(httpx.AsyncBaseTransport):
    """httpx's transport, counting what came back: HTTP statuses, the tiles' statuses inside batch
    writes, and the 503s (either kind) that came without Retry-After."""

    def __init__(self) -> None:
        self.inner = httpx.AsyncHTTPTransport(limits=httpx.Limits(max_connections=4 * VEHICLES))
        self.statuses: Counter[int] = Counter()
        self.tile_statuses: Counter[int] = Counter()  # per tile of each batch write
        self.unavailable_without_retry_after = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await self.inner.handle_async_request(request)
        await response.aread()
        self.statuses[response.status_code] += 1
        tiles = []
        if request.url.path.endswith("tiles:write") and response.status_code == 200:
            tiles = [t["status"] for t in json.loads(response.content)["tiles"]]
            self.tile_statuses.update(tiles)
        if (response.status_code == 503 or 503 in tiles) and "retry-after" not in response.headers:
            self.unavailable_without_retry_after += 1
        return response

    def unavailable(self) -> int:
        return self.statuses[503] + self.tile_statuses[503]

    def server_errors(self) -> int:
        """5xx other than 503 (507 included: nothing here fills a disk)."""
        return sum(n for c in (self.statuses, self.tile_statuses) for s, n in c.items() if s >= 500 and s != 503)

    async def aclose(self) -> None:
        await self.inner.aclose()


class Outage(threading.Thread):
    """Once the fleet has committed something: stop ``service`` for ``OUTAGE_S`` seconds, start it again."""

    def __init__(self, service, answers: CountAnswers) -> None:
        super().__init__(daemon=True)
        self.service, self.answers = service, answers
        self.began = self.ended = 0.0  # time.time()
        self.unavailable_before = self.unavailable_during = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            deadline = time.monotonic() + 30
            while not self.answers.tile_statuses[201] and time.monotonic() < deadline:
                time.sleep(0.05)
            self.unavailable_before = self.answers.unavailable()
            self.began = time.time()
            self.service.stop()
            time.sleep(OUTAGE_S)
            self.unavailable_during = self.answers.unavailable() - self.unavailable_before
            self.service.start()
            self.ended = time.time()
        except BaseException as exc:  # surfaced by the test
            self.error = exc


@pytest.fixture
def fleet_replicas(tmp_path: Path, s3_server, bucket: str, database_url: str) -> Iterator[Balancer]:
    """Two replicas on the test's bucket and database, and a round-robin balancer in front of them."""
    args = ("--s3-url", s3_server.endpoint_url, "--bucket", bucket, "--database-url", database_url)
    replicas = [
        LiveServer(tmp_path / f"replica-{i}", backend="s3", extra_args=args, env=replica_env(s3_server))
        for i in range(2)
    ]
    balancer = Balancer([])
    try:
        for r in replicas:
            r.start()
        balancer = Balancer([r.url for r in replicas]).start()
        yield balancer
    finally:
        balancer.stop()
        for r in replicas:
            r.stop()


async def _fleet_through_outage(
    tmp_path: Path, tiny_model: FrozenModel, balancer: Balancer, service, name: str
) -> dict:
    loaded = small_scene(tmp_path, FRAMES)
    answers = CountAnswers()
    outage = Outage(service, answers)

    async def pace(frame: int) -> None:
        await asyncio.sleep(FRAME_PAUSE_S)
        if frame == FRAMES - 1:  # the outage ends while the fleet drives
            await asyncio.to_thread(outage.join, 60)

    started = time.perf_counter()
    outage.start()
    try:
        summary = await run_fleet(
            [loaded],
            VEHICLES,
            tiny_model,
            balancer.url,
            progress=False,
            tile_cells=64,
            on_frame=pace,
            uploader_options={"flush_interval_s": 0.3, "max_backoff_s": 1.0},
            drain_timeout_s=60.0,
            transport=answers,
            token_for=lambda writer: token(writer, "write"),
        )
    finally:
        outage.join(60)
        if not service.running:
            service.start()
    assert outage.error is None, outage.error
    log = all_commits(balancer.url, loaded.scene.map_id)
    after = [c for c in log if c.time > datetime.fromtimestamp(outage.ended, UTC)]

    # A write after the outage, by hand, through the balancer: it commits.
    with httpx.Client(base_url=balancer.url, headers=bearer("after-outage", "admin"), timeout=30.0) as http:
        m = f"after-{name}"
        config = {"resolution_m": 0.3, "tile_cells": 16, "channels": 4}
        assert http.put(map_path(m), json=config).status_code == 201
        w = http.put(
            tile_path(m, TileKey(0, 0)),
            content=encode_tile(np.ones((4, 16, 16), np.float16)),
            headers={"If-None-Match": "*", "Content-Type": "application/octet-stream"},
        )
        assert w.status_code == 201, w.text

    audit = summary["audit"][loaded.scene.map_id]
    report = {
        "outage": name,
        "seconds": round(time.perf_counter() - started, 1),
        "outage_s": round(outage.ended - outage.began, 1),
        "statuses": dict(answers.statuses),
        "batch_tile_statuses": dict(answers.tile_statuses),
        "unavailable_during_outage": outage.unavailable_during,
        "unavailable_without_retry_after": answers.unavailable_without_retry_after,
        "connections_per_replica": balancer.connections,
        "commits": audit["commits"],
        "commits_after_outage": len(after),
        "acked_observations": audit["acked_observations"],
        "lost_observations": audit["lost_observations"],
        "duplicated_observations": audit["duplicated_observations"],
        "lost_updates": audit["lost_updates"],
    }
    print("scale-out fleet:", json.dumps(report))
    assert outage.unavailable_before == 0, report  # the 503s are the outage's
    assert outage.unavailable_during > 0 and answers.unavailable_without_retry_after == 0, report
    assert answers.server_errors() == 0 and answers.statuses[500] == 0, report
    assert min(balancer.connections) > 0, report  # both replicas served the fleet
    assert summary["frames"] == VEHICLES * FRAMES and summary["all_uploads_committed"], report
    assert audit["lost_observations"] == 0 and audit["duplicated_observations"] == 0, report
    assert audit["lost_updates"] == 0 and audit["forks"] == 0 and audit["broken_chains"] == 0, report
    assert audit["hash_mismatches"] == 0 and summary["audit_ok"], report
    assert audit["acked_observations"] >= VEHICLES * FRAMES, report
    assert after, report  # the fleet's own writes committed again once the service was back
    return report


async def test_fleet_rides_out_the_object_store_stopped_for_10_s(
    tmp_path: Path, tiny_model: FrozenModel, fleet_replicas: Balancer, s3_server
) -> None:
    await _fleet_through_outage(tmp_path, tiny_model, fleet_replicas, s3_server, "s3")


async def test_fleet_rides_out_postgresql_stopped_for_10_s(
    tmp_path: Path, tiny_model: FrozenModel, fleet_replicas: Balancer, postgres_server
) -> None:
    await _fleet_through_outage(tmp_path, tiny_model, fleet_replicas, postgres_server, "postgresql")
