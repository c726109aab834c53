"""Co-tenants: what one token subject can do to another vehicle's writes, and must not.

* an observation run belongs to its writer: another subject naming it in ``X-NMP-Observations``
  makes its own commits, and ``commits?run=`` answers the caller's (what the uploader settles on);
* an idempotency key belongs to its writer: another subject's equal key is another key (no 422 for
  the owner, no replay of the owner's answer);
* a write is authorised again where it commits: a quarantine while its body is still arriving
  stores nothing of it (401);
* with ``--backend s3`` the revocations live in the shared database: a quarantine through one
  replica stops the vehicle's writes through another at once (replicas in folders of their own).

In-process over httpx's ASGI transport (memory and Zarr stores); the replica test runs real
servers on the session's PostgreSQL and SeaweedFS (tests/scaleout_fixtures.py).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import httpx
import pytest

from nmp.contract.api import (
    BATCH_MEDIA_TYPE,
    IDEMPOTENCY_HEADER,
    OBSERVATIONS_HEADER,
    QUARANTINE_PATH,
    REVOCATIONS_PATH,
    TILE_MEDIA_TYPE,
    BatchWriteResponse,
    CommitLog,
    batch_write_path,
    commits_path,
    map_path,
    tile_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.tokens import mint_token
from nmp.contract.wire import encode_batch
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore, TileStore, ZarrTileStore
from tests.server.test_scaleout_replicas import start_replicas  # noqa: F401  (a fixture)
from tests.support import LiveServer
from tests.support.auth import TEST_SIGNING_KEY, auth_settings, bearer
from tests.support.store_suite import CONFIG, MAP, tile_bytes

OCTETS = {"Content-Type": TILE_MEDIA_TYPE}
ADMIN_JSON = {**bearer("alice", "admin"), "Content-Type": "application/json"}


@pytest.fixture(params=["memory", "zarr"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TileStore]:
    s: TileStore = (
        MemoryTileStore(history_versions=3)
        if request.param == "memory"
        else ZarrTileStore(tmp_path / "store", history_versions=3)
    )
    s.create_map(MAP, CONFIG)
    yield s
    s.close()


@pytest.fixture
async def client(store: TileStore, tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    settings = ServerSettings(backend="memory", **auth_settings(tmp_path / "revoked.json"))
    app = create_app(settings, store=store)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as c:
        yield c


async def put(client: httpx.AsyncClient, subject: str, key: TileKey, value: float, **headers: str) -> httpx.Response:
    return await client.put(
        tile_path(MAP, key), content=tile_bytes(value), headers={**OCTETS, **bearer(subject, "write"), **headers}
    )


async def run_log(client: httpx.AsyncClient, subject: str, run: str, key: TileKey) -> list:
    r = await client.get(
        commits_path(MAP), params={"run": run, "tx": key.tx, "ty": key.ty}, headers=bearer(subject, "read")
    )
    assert r.status_code == 200, r.text
    return CommitLog.model_validate_json(r.content).commits


# -- observation runs ----------------------------------------------------------------------------


async def test_another_subject_naming_a_vehicles_run_is_not_taken_for_that_vehicle(
    client: httpx.AsyncClient,
) -> None:
    key, run = TileKey(0, 0), "a1b2c3d4e5f6"
    r = await put(client, "vehicle-a", key, 1, **{"If-None-Match": "*", OBSERVATIONS_HEADER: f"{run}:1-3"})
    assert r.status_code == 201, r.text
    # B read A's run id in the log and names it, with observations A has not committed yet
    r = await put(client, "vehicle-b", key, 2, **{"If-Match": r.headers["ETag"], OBSERVATIONS_HEADER: f"{run}:4-60"})
    assert r.status_code == 200, r.text  # B's own commit: its observations, under its own name
    # what A's uploader asks after a lost answer: only A's commits of its run
    mine = await run_log(client, "vehicle-a", run, key)
    assert [(c.writer, c.observations) for c in mine] == [("vehicle-a", f"{run}:1-3")]
    # B's commit is B's run of that name; any run of another writer is asked for by name
    assert [c.writer for c in await run_log(client, "vehicle-b", run, key)] == ["vehicle-b"]
    r = await client.get(commits_path(MAP), params={"run": run, "writer": "vehicle-b"}, headers=bearer("x", "read"))
    assert [c.observations for c in CommitLog.model_validate_json(r.content).commits] == [f"{run}:4-60"]


# -- idempotency keys ----------------------------------------------------------------------------


async def test_a_key_squatted_by_another_subject_does_not_refuse_its_owner(client: httpx.AsyncClient) -> None:
    key, k = TileKey(1, 0), "run7/1/0/predictable"
    squat = await put(client, "vehicle-b", key, 9, **{"If-None-Match": "*", IDEMPOTENCY_HEADER: k})
    assert squat.status_code == 201, squat.text
    mine = await put(client, "vehicle-a", key, 1, **{"If-Match": squat.headers["ETag"], IDEMPOTENCY_HEADER: k})
    assert mine.status_code == 200, mine.text  # not 422 idempotency_key_reused
    again = await put(client, "vehicle-a", key, 1, **{"If-Match": squat.headers["ETag"], IDEMPOTENCY_HEADER: k})
    assert (again.status_code, again.headers["ETag"]) == (200, mine.headers["ETag"])  # A's own replay still works


async def test_another_subject_replaying_a_key_gets_no_answer_of_it(
    client: httpx.AsyncClient, store: TileStore
) -> None:
    key, k = TileKey(2, 0), "run7/2/0/predictable"
    mine = await put(client, "vehicle-a", key, 1, **{"If-None-Match": "*", IDEMPOTENCY_HEADER: k})
    assert mine.status_code == 201, mine.text
    replay = await put(client, "vehicle-b", key, 1, **{"If-None-Match": "*", IDEMPOTENCY_HEADER: k})
    assert replay.status_code == 412, replay.text  # decided as B's own write: the tile exists
    assert [c.writer for c in store.commits(MAP, tile=key)] == ["vehicle-a"]
    body = encode_batch([{"tx": key.tx, "ty": key.ty, "if_none_match": "*", "idempotency_key": k}], [tile_bytes(1)])
    r = await client.post(
        batch_write_path(MAP), content=body, headers={"Content-Type": BATCH_MEDIA_TYPE, **bearer("vehicle-b", "write")}
    )
    assert BatchWriteResponse.model_validate_json(r.content).tiles[0].status == 412


# -- authorisation where the write commits --------------------------------------------------------


async def test_a_write_in_flight_when_its_vehicle_is_quarantined_stores_nothing(
    client: httpx.AsyncClient, store: TileStore
) -> None:
    key = TileKey(3, 0)
    data = tile_bytes(5)
    half_sent, quarantined = asyncio.Event(), asyncio.Event()

    async def body() -> AsyncIterator[bytes]:
        yield data[: len(data) // 2]
        half_sent.set()
        await quarantined.wait()  # the token was checked when the request began; now it is revoked
        yield data[len(data) // 2 :]

    headers = {**OCTETS, **bearer("vehicle-q", "write"), "If-None-Match": "*", "Content-Length": str(len(data))}
    write = asyncio.create_task(client.put(tile_path(MAP, key), content=body(), headers=headers))
    await asyncio.wait_for(half_sent.wait(), 10)
    r = await client.post(QUARANTINE_PATH, json={"subject": "vehicle-q"}, headers=ADMIN_JSON)
    assert r.status_code == 200, r.text
    quarantined.set()
    r = await asyncio.wait_for(write, 10)
    assert r.status_code == 401, r.text
    assert "revoked" in r.json()["detail"]
    assert store.head(MAP, key) is None and store.commits(MAP, writer="vehicle-q") == []


async def test_a_batch_in_flight_when_its_token_is_revoked_stores_nothing(
    client: httpx.AsyncClient, store: TileStore
) -> None:
    payload = encode_batch(
        [{"tx": 4, "ty": 0, "if_none_match": "*"}, {"tx": 5, "ty": 0, "if_none_match": "*"}], [tile_bytes(1)] * 2
    )
    half_sent, revoked = asyncio.Event(), asyncio.Event()

    async def body() -> AsyncIterator[bytes]:
        yield payload[:100]
        half_sent.set()
        await revoked.wait()
        yield payload[100:]

    headers = {"Content-Type": BATCH_MEDIA_TYPE, **bearer("vehicle-r", "write"), "Content-Length": str(len(payload))}
    write = asyncio.create_task(client.post(batch_write_path(MAP), content=body(), headers=headers))
    await asyncio.wait_for(half_sent.wait(), 10)
    r = await client.post(REVOCATIONS_PATH, json={"subject": "vehicle-r"}, headers=ADMIN_JSON)
    assert r.status_code == 200, r.text
    revoked.set()
    r = await asyncio.wait_for(write, 10)
    assert r.status_code == 401, r.text
    assert store.list_tiles(MAP) == [] and store.commits(MAP) == []


# -- revocations shared by replicas (S3 + PostgreSQL) ---------------------------------------------


@pytest.mark.scaleout
@pytest.mark.e2e
def test_a_quarantine_through_one_replica_holds_on_another(request: pytest.FixtureRequest) -> None:
    start: Callable[[int], list[LiveServer]] = request.getfixturevalue("start_replicas")
    one, two = start(2)  # each in a folder of its own: no revocation file is shared
    assert one.store != two.store
    m = "cotenant"
    admin = {**bearer("alice", "admin"), "Content-Type": "application/json"}
    vehicle = {**bearer("vehicle-x", "write"), **OCTETS, "If-None-Match": "*"}  # issued before the quarantine
    with httpx.Client(timeout=30.0) as http:
        assert http.put(one.url + map_path(m), json=CONFIG.model_dump(), headers=admin).status_code == 201
        r = http.put(two.url + tile_path(m, TileKey(0, 0)), content=tile_bytes(1), headers=vehicle)
        assert r.status_code == 201, r.text
        r = http.post(one.url + QUARANTINE_PATH, json={"subject": "vehicle-x", "maps": [m]}, headers=admin)
        assert r.status_code == 200, r.text
        # at once on the other replica: its commit checks the database (its copy follows within a second)
        r = http.put(two.url + tile_path(m, TileKey(1, 0)), content=tile_bytes(2), headers=vehicle)
        assert r.status_code == 401, r.text
        assert http.get(two.url + tile_path(m, TileKey(1, 0)), headers=admin).status_code == 404
        # a token revoked through one replica: the other refuses it within a second
        reader = mint_token(TEST_SIGNING_KEY, subject="reader-1", scopes="read")
        read = {"Authorization": f"Bearer {reader.token}"}
        assert http.get(two.url + commits_path(m), headers=read).status_code == 200
        r = http.post(one.url + REVOCATIONS_PATH, json={"jti": reader.jti}, headers=admin)
        assert r.status_code == 200, r.text
        deadline = time.monotonic() + 1.0
        while http.get(two.url + commits_path(m), headers=read).status_code == 200:
            assert time.monotonic() < deadline, "the other replica still accepts the revoked token after 1 s"
            time.sleep(0.05)
        listed = http.get(two.url + REVOCATIONS_PATH, headers=admin).json()  # the same list through either
        assert [s["subject"] for s in listed["subjects"]] == ["vehicle-x"]
        assert [t["jti"] for t in listed["tokens"]] == [reader.jti]
