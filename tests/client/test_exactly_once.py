"""Exactly once: a write whose answer is lost must not make the vehicle apply its observations twice.

The service is the real app in-process (``conftest.service``); a transport drops the answer of a
batch write *after* the server committed it, as a SIGKILL between commit and response does.
The tests that compare bytes run with the lossless uplink (float16 deltas: equal to float16
precision) and with the default 8-bit deltas (equal to within one quantisation step per channel);
the audit, which counts observations in the log, must hold exactly either way.
"""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from nmp.client.audit import audit_log
from nmp.client.uploader import UploadPolicy
from nmp.client.vehicle import Vehicle
from nmp.contract.api import BatchWriteResponse
from nmp.contract.geometry import Pose, TileKey
from nmp.contract.observations import ObservationIds

from .conftest import tile_client
from .test_vehicle import drain, make_vehicle, stored

KEY = TileKey(0, 0)
# Two frames of one car, both footprints inside tile (0, 0), overlapping: the second fuses on the first.
POSES = (Pose(5.0, 5.0, 0.0), Pose(5.5, 5.2, 0.05))
LOSSLESS, QUANTISED = UploadPolicy(quantise=False), UploadPolicy(quantise=True)


@pytest.fixture(params=[LOSSLESS, QUANTISED], ids=["float16", "8bit"])
def policy(request) -> UploadPolicy:
    return request.param


def assert_same_tile(got: np.ndarray, expected: np.ndarray, policy: UploadPolicy) -> None:
    """Equal as float16 writes can be; with 8-bit deltas, within one step (range / 255) of each channel."""
    atol = 2e-3
    if policy.quantise:
        span = np.ptp(expected.reshape(len(expected), -1), axis=1)
        atol = atol + (span / 255)[:, None, None]
    assert (np.abs(got - expected) <= atol).all(), float(np.abs(got - expected).max())


class LoseWriteAnswers(httpx.AsyncBaseTransport):
    """Forwards everything; the next ``lose`` batch writes reach the server, but their answers are dropped.

    With ``before=True`` the request is dropped instead (the server never sees it).
    """

    def __init__(self, inner: httpx.AsyncBaseTransport) -> None:
        self.inner = inner
        self.lose = 0
        self.before = False

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        losing = self.lose > 0 and request.url.path.endswith("tiles:write")
        if losing:
            self.lose -= 1
            if self.before:
                raise httpx.WriteError("connection reset while sending (test)", request=request)
        response = await self.inner.handle_async_request(request)
        if losing:
            await response.aread()  # the server has committed by now
            raise httpx.ReadError("connection reset before the answer (test)", request=request)
        return response


async def lossy_vehicle(service, model, writer: str, policy: UploadPolicy) -> tuple[Vehicle, LoseWriteAnswers]:
    outage, http = await service()
    lossy = LoseWriteAnswers(outage.inner)
    outage.inner = lossy  # in front of the app, behind the test's request log
    return await make_vehicle(http, model, writer, policy=policy), lossy


async def reference_tile(service, model, cameras, policy: UploadPolicy) -> np.ndarray:
    """What the tile holds when every answer arrives: frame 1 committed, then frame 2 on top of it."""
    _, http = await service()
    car = await make_vehicle(http, model, "car-ref", policy=policy)
    for k, pose in enumerate(POSES):
        await car.step(cameras, pose, timestamp=0.5 * k)
        await drain(car)
    return await stored(car.client, KEY)


async def test_a_lost_answer_then_new_frames_applies_each_observation_once(service, tiny_model, cameras, policy):
    """The retry carries another Idempotency-Key (frame 2 arrived), gets 412, and must not re-fuse frame 1."""
    expected = await reference_tile(service, tiny_model, cameras, policy)
    car, lossy = await lossy_vehicle(service, tiny_model, "car-a", policy)
    await car.step(cameras, POSES[0], timestamp=0.0)
    lossy.lose = 1
    assert not await car.uploader.flush_once()  # committed on the server, answer lost
    await car.step(cameras, POSES[1], timestamp=0.5)  # pending now: frames 1 and 2
    await drain(car)  # 412 → the log shows frame 1 committed → rebase re-applies frame 2 only

    report = await audit_log(car.client, car.client.traffic.acked_etags, [car.uploader.acknowledged_ids()])
    assert report.duplicated_observations == 0, "frame 1 was fused into the tile twice"
    assert report.acked_observations == 2 and report.lost_observations == 0 and report.ok
    log = await car.client.commits(KEY)
    run = car.uploader.run
    assert [c.observations for c in log] == [f"{run}:1", f"{run}:2"]
    # The bytes, independently of any bookkeeping: as if no answer had been lost.
    assert_same_tile(await stored(car.client, KEY), expected, policy)
    stats = car.uploader.stats
    assert stats.unanswered == 1 and stats.found_in_log == 1 and stats.conflicts == 1
    assert stats.observations_reapplied == 1, "only frame 2 is re-applied on the version that holds frame 1"


async def test_a_request_lost_before_the_server_saw_it_is_not_taken_as_committed(service, tiny_model, cameras, policy):
    """The log lookup must not mark observations done that no commit holds."""
    expected = await reference_tile(service, tiny_model, cameras, policy)
    car, lossy = await lossy_vehicle(service, tiny_model, "car-a", policy)
    await car.step(cameras, POSES[0], timestamp=0.0)
    lossy.lose, lossy.before = 1, True
    assert not await car.uploader.flush_once()  # never reached the server
    await car.step(cameras, POSES[1], timestamp=0.5)
    await drain(car)  # creates the tile with frames 1 and 2: no conflict at all

    assert car.uploader.stats.unanswered == 1 and car.uploader.stats.found_in_log == 0
    log = await car.client.commits(KEY)
    assert [c.observations for c in log] == [f"{car.uploader.run}:1-2"]
    assert_same_tile(await stored(car.client, KEY), expected, policy)


async def test_a_lost_answer_under_another_cars_commit_is_found_and_not_reapplied(service, tiny_model, cameras):
    """Car B builds on A's unacknowledged commit; A's rebase re-applies only what the log does not hold."""
    outage, http = await service()
    lossy = LoseWriteAnswers(outage.inner)
    outage.inner = lossy
    car_a = await make_vehicle(http, tiny_model, "car-a")
    car_b = Vehicle(tiny_model, tile_client(http, "car-b"))
    await car_a.step(cameras, POSES[0], timestamp=0.0)
    lossy.lose = 1
    assert not await car_a.uploader.flush_once()
    await car_b.step(cameras, Pose(8.0, 12.0, 0.0), timestamp=0.0)  # B reads A's commit, adds its own
    await drain(car_b)
    await car_a.step(cameras, POSES[1], timestamp=0.5)
    await drain(car_a)

    acked = [car_a.uploader.acknowledged_ids(), car_b.uploader.acknowledged_ids()]
    acked_etags = car_a.client.traffic.acked_etags + car_b.client.traffic.acked_etags
    report = await audit_log(car_a.client, acked_etags, acked)
    assert report.duplicated_observations == 0 and report.lost_observations == 0 and report.ok
    assert report.acked_observations == 3  # A's frames 1 and 2, B's frame 1, all in tile (0, 0)
    log = await car_a.client.commits(KEY)
    assert [c.writer for c in log] == ["car-a", "car-b", "car-a"]
    ids = [ObservationIds.parse(c.observations) for c in log]
    assert [list(i) for i in ids] == [[1], [1], [2]] and ids[0].run == ids[2].run != ids[1].run
    assert car_a.uploader.stats.found_in_log == 1


class AnswerOutcomeUnknown(httpx.AsyncBaseTransport):
    """Forwards everything; the next batch write commits, but its tiles come back 503 ``outcome_unknown``.

    What the server says when a write's intent is durable but it could not confirm the commit.
    """

    def __init__(self, inner: httpx.AsyncBaseTransport) -> None:
        self.inner = inner
        self.armed = False

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await self.inner.handle_async_request(request)
        if not (self.armed and request.url.path.endswith("tiles:write")):
            return response
        self.armed = False
        body = BatchWriteResponse.model_validate_json(await response.aread())
        for r in body.tiles:
            r.status, r.etag, r.error = 503, None, "outcome_unknown: the write may still commit (test)"
        return httpx.Response(200, json=json.loads(body.model_dump_json()), headers={"Retry-After": "1"})


async def test_a_per_tile_outcome_unknown_is_kept_and_settled_through_the_log(service, tiny_model, cameras, policy):
    """A 5xx for one tile of a batch is not a refusal: keep the observations, retry, and never apply them twice."""
    expected = await reference_tile(service, tiny_model, cameras, policy)
    outage, http = await service()
    unknown = AnswerOutcomeUnknown(outage.inner)
    outage.inner = unknown
    car = await make_vehicle(http, tiny_model, "car-a", policy=policy)
    await car.step(cameras, POSES[0], timestamp=0.0)
    unknown.armed = True
    assert not await car.uploader.flush_once()  # committed, but answered 503 for the tile
    assert car.uploader.stats.rejected == 0 and car.cache.get(KEY).dirty, "nothing dropped"
    await car.step(cameras, POSES[1], timestamp=0.5)
    await drain(car)

    report = await audit_log(car.client, car.client.traffic.acked_etags, [car.uploader.acknowledged_ids()])
    assert report.duplicated_observations == 0 and report.lost_observations == 0 and report.acked_observations == 2
    assert_same_tile(await stored(car.client, KEY), expected, policy)
    assert car.uploader.stats.unanswered == 1 and car.uploader.stats.found_in_log == 1
