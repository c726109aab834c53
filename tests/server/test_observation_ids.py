"""Observation ids in the commit log: over HTTP (header and batch field), through crash recovery, and
in a store written before the column existed."""

from __future__ import annotations

import sqlite3
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest

from nmp.contract.api import (
    BATCH_MEDIA_TYPE,
    OBSERVATIONS_HEADER,
    TILE_MEDIA_TYPE,
    BatchWriteResponse,
    CommitLog,
    ErrorBody,
    batch_write_path,
    commits_path,
    tile_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_batch
from nmp.server.app import create_app
from nmp.server.errors import StorageError
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore, ZarrTileStore
from nmp.server.storage.zarr_store import META_FILENAME
from tests.support.store_suite import CONFIG, KEY, MAP, tile_bytes

PUT_HEADERS = {"Content-Type": TILE_MEDIA_TYPE, "If-None-Match": "*"}


@pytest.fixture
async def client() -> AsyncIterator[httpx.AsyncClient]:
    store = MemoryTileStore()
    store.create_map(MAP, CONFIG)
    # auth=False: this file is about what the log records, not who may write it
    app = create_app(ServerSettings(backend="memory", auth=False), store=store)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as client:
        yield client


async def log_of(client: httpx.AsyncClient, **params: str | int) -> list:
    resp = await client.get(commits_path(MAP), params=params)
    assert resp.status_code == 200, resp.text
    return CommitLog.model_validate_json(resp.content).commits


async def test_a_put_records_the_observations_header_in_canonical_form(client: httpx.AsyncClient) -> None:
    headers = {**PUT_HEADERS, OBSERVATIONS_HEADER: "car7run:9,1-3,4"}
    resp = await client.put(tile_path(MAP, KEY), content=tile_bytes(1), headers=headers)
    assert resp.status_code == 201
    assert [c.observations for c in await log_of(client)] == ["car7run:1-4,9"]


@pytest.mark.parametrize("bad", ["1-3", "run:", "run:5-2", "r u n:1", "run:1;2", "run:" + "1," * 3000 + "1"])
async def test_a_malformed_observations_header_is_400_and_stores_nothing(client: httpx.AsyncClient, bad: str) -> None:
    resp = await client.put(
        tile_path(MAP, KEY), content=tile_bytes(1), headers={**PUT_HEADERS, OBSERVATIONS_HEADER: bad}
    )
    assert resp.status_code == 400, resp.text
    body = ErrorBody.model_validate_json(resp.content)
    assert body.error == "invalid_request" and OBSERVATIONS_HEADER in body.detail
    assert await log_of(client) == []


def batch(*items: dict) -> bytes:
    return encode_batch([{"if_none_match": "*", **item} for item in items], [tile_bytes(1)] * len(items))


async def test_batch_items_carry_their_own_observations(client: httpx.AsyncClient) -> None:
    body = batch(
        {"tx": 0, "ty": 0, "observations": "a1:2,1"}, {"tx": 1, "ty": 0, "observations": "a1:1-2"}, {"tx": 2, "ty": 0}
    )
    resp = await client.post(batch_write_path(MAP), content=body, headers={"Content-Type": BATCH_MEDIA_TYPE})
    assert resp.status_code == 200
    assert [r.status for r in BatchWriteResponse.model_validate_json(resp.content).tiles] == [201, 201, 201]
    assert [(c.tx, c.observations) for c in await log_of(client)] == [(0, "a1:1-2"), (1, "a1:1-2"), (2, None)]


async def test_a_malformed_batch_observations_field_fails_the_batch(client: httpx.AsyncClient) -> None:
    body = batch({"tx": 0, "ty": 0, "observations": "a1:1"}, {"tx": 1, "ty": 0, "observations": "a1:x"})
    resp = await client.post(batch_write_path(MAP), content=body, headers={"Content-Type": BATCH_MEDIA_TYPE})
    assert resp.status_code == 400
    body = ErrorBody.model_validate_json(resp.content)
    assert body.error == "invalid_batch" and "observations" in body.detail
    assert await log_of(client) == []


async def test_the_commit_log_filters_by_run(client: httpx.AsyncClient) -> None:
    for tx, ids in enumerate(("r1:1", "r2:1", "r1:2-3", None)):
        headers = PUT_HEADERS if ids is None else {**PUT_HEADERS, OBSERVATIONS_HEADER: ids}
        assert (await client.put(tile_path(MAP, TileKey(tx, 0)), content=tile_bytes(1), headers=headers)).is_success
    assert [c.observations for c in await log_of(client, run="r1")] == ["r1:1", "r1:2-3"]
    assert [c.observations for c in await log_of(client, run="r1", tx=2, ty=0)] == ["r1:2-3"]
    assert (await client.get(commits_path(MAP), params={"run": "not a run"})).status_code == 422


# -- the Zarr backend -------------------------------------------------------------------------


def test_an_intent_rolled_forward_keeps_its_observations(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGKILL between intent and commit: recovery commits the write with the observations it named."""
    root = tmp_path / "store"
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)

        def crash(self: ZarrTileStore, intent_id: int, write) -> None:
            raise OSError("simulated crash after the intent")

        with monkeypatch.context() as patch:
            patch.setattr(ZarrTileStore, "_roll_forward", crash)
            with pytest.raises(StorageError):
                store.put(MAP, KEY, tile_bytes(1), if_none_match=True, observations="run9:4-6")
        store._unsettled.clear()  # as if the process died here
    with ZarrTileStore(root) as store:
        assert store.recovery.intents_rolled_forward == 1
        assert [c.observations for c in store.commits(MAP)] == ["run9:4-6"]


def test_a_store_from_before_observation_ids_opens_and_migrates(tmp_path: Path) -> None:
    """Schema 1 had no observations column: opening adds it (ALTER TABLE), old commits read as None."""
    root = tmp_path / "store"
    with ZarrTileStore(root) as store:
        store.create_map(MAP, CONFIG)
        v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True, writer="old")
    with sqlite3.connect(root / META_FILENAME) as db:  # turn it into a schema-1 store
        db.execute("ALTER TABLE commits DROP COLUMN observations")
        db.execute("ALTER TABLE intents DROP COLUMN observations")
        for table in ("commits", "intents"):  # schema 4's column, newer still
            db.execute(f"ALTER TABLE {table} DROP COLUMN delta_bytes")
        db.execute("PRAGMA user_version=1")
    with ZarrTileStore(root) as store:
        assert [(c.etag, c.observations) for c in store.commits(MAP)] == [(v1.etag, None)]
        v2, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, observations="new:1")
        assert [c.observations for c in store.commits(MAP)] == [None, "new:1"]
        assert [c.delta_bytes for c in store.commits(MAP)] == [None, None]
        assert store.get(MAP, KEY).etag == v2.etag
    with sqlite3.connect(root / META_FILENAME) as db:
        assert db.execute("PRAGMA user_version").fetchone()[0] >= 2
        for table in ("commits", "intents"):
            assert {"observations", "delta_bytes"} <= {row[1] for row in db.execute(f"PRAGMA table_info({table})")}
