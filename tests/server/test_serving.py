"""Serving from stored bytes, 304s from metadata, group commit, and writers in two store instances."""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from nmp.contract.api import tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import decode_tile, encode_tile
from nmp.server.app import create_app
from nmp.server.errors import PreconditionFailed
from nmp.server.settings import ServerSettings
from nmp.server.storage import ZarrTileStore
from nmp.server.storage.zarr_store import SLOT_PREFIX
from tests.support.store_suite import CONFIG, KEY, MAP, tile_bytes


@pytest.fixture
def store(tmp_path: Path) -> Iterator[ZarrTileStore]:
    with ZarrTileStore(tmp_path / "store") as s:
        s.create_map(MAP, CONFIG)
        yield s


@pytest.fixture
async def client(store: ZarrTileStore) -> AsyncIterator[httpx.AsyncClient]:
    app = create_app(ServerSettings(backend="memory", auth=False), store=store)
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test") as c:
        yield c


def _chunk_file(store: ZarrTileStore, key: TileKey) -> Path:
    return store._chunk_path(MAP, key)


async def test_a_zstd_get_sends_the_stored_chunk_as_it_is(client: httpx.AsyncClient, store: ZarrTileStore) -> None:
    v, _ = store.put(MAP, KEY, encode_tile(np.random.default_rng(1).standard_normal((4, 16, 16))), if_none_match=True)
    async with client.stream("GET", tile_path(MAP, KEY), headers={"Accept-Encoding": "zstd"}) as r:
        raw = b"".join([part async for part in r.aiter_raw()])
    assert r.headers["Content-Encoding"] == "zstd" and r.headers["ETag"] == v.etag[:-1] + '-zstd"'
    assert raw == _chunk_file(store, KEY).read_bytes()  # no re-compression: the chunk is the representation
    r = await client.get(tile_path(MAP, KEY), headers={"Accept-Encoding": "identity"})
    assert r.content == v.data and r.headers["ETag"] == v.etag and "Content-Encoding" not in r.headers


async def test_a_304_reads_no_chunk(
    client: httpx.AsyncClient, store: ZarrTileStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    v, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)

    def no_chunk(*args: object, **kwargs: object) -> None:
        raise AssertionError("a conditional GET that ends in 304 read the chunk")

    monkeypatch.setattr(store, "read", no_chunk)
    monkeypatch.setattr(store, "get", no_chunk)
    for coding in ("identity", "zstd"):
        r = await client.get(tile_path(MAP, KEY), headers={"If-None-Match": v.etag, "Accept-Encoding": coding})
        assert r.status_code == 304 and r.content == b""
    body = {"tiles": [{"tx": KEY.tx, "ty": KEY.ty, "if_none_match": v.etag}]}
    r = await client.post(f"/v1/maps/{MAP}/tiles:read", json=body)
    assert r.status_code == 200, r.text


def test_concurrent_writes_share_a_commit(store: ZarrTileStore) -> None:
    groups: list[int] = []
    commit = store._group._commit
    gate = threading.Barrier(8)

    def counted(batch: list) -> None:
        groups.append(len(batch))
        commit(batch)

    store._group._commit = counted

    def writer(i: int) -> None:
        gate.wait()
        v, _ = store.put(MAP, TileKey(i, 0), tile_bytes(i), if_none_match=True)
        for n in range(4):
            v, _ = store.put(MAP, TileKey(i, 0), tile_bytes(n), if_match=v.etag)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(groups) == 40 and len(groups) < 40 and max(groups) > 1  # writes shared COMMITs
    assert all(store.get(MAP, TileKey(i, 0)).data == tile_bytes(3) for i in range(8))
    # every staged write was published: what is left are slots made ahead that no write filled yet
    left = list(store._pending.iterdir())
    assert left and all(p.name.startswith(SLOT_PREFIX) and p.stat().st_size == 0 for p in left)


def test_two_store_instances_decide_writes_in_sqlite(store: ZarrTileStore) -> None:
    """As two worker processes do: separate connections, tile locks and group commits on one store."""
    store.put(MAP, KEY, tile_bytes(0), if_none_match=True)
    with ZarrTileStore(store.root, worker=True) as other:
        store.create_map("later", CONFIG)
        assert other.map_config("later") == CONFIG  # a map another worker made
        grid, increments = CONFIG.grid(), 20

        def worker(s: ZarrTileStore) -> None:
            done = 0
            while done < increments:
                current = s.get(MAP, KEY)
                try:
                    s.put(MAP, KEY, encode_tile(decode_tile(current.data, grid) + np.float16(1)), if_match=current.etag)
                    done += 1
                except PreconditionFailed:
                    pass

        threads = [threading.Thread(target=worker, args=(s,)) for s in (store, other, store, other)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert (decode_tile(other.get(MAP, KEY).data, grid) == 4 * increments).all()
        log = store.commits(MAP, tile=KEY, limit=1000)
        assert len(log) == 4 * increments + 1
        assert all(later.base_etag == earlier.etag for earlier, later in zip(log, log[1:]))


@pytest.mark.parametrize("zstd", [False, True], ids=["identity", "zstd"])
def test_reads_come_from_memory_and_never_serve_an_old_version(
    store: ZarrTileStore, monkeypatch: pytest.MonkeyPatch, zstd: bool
) -> None:
    """The tiles a process holds in memory are keyed by ETag: a write by another process is seen at once."""
    v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    with ZarrTileStore(store.root, worker=True) as other:
        first = other.read(MAP, KEY, zstd=zstd)  # from the chunk, kept
        with monkeypatch.context() as m:
            m.setattr(other, "_read_stored", lambda *a: pytest.fail("a held read touched the chunk"))
            assert other.read(MAP, KEY, zstd=zstd) == first
        v2, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)  # another process's write
        got = other.read(MAP, KEY, zstd=zstd)
        assert got.etag == v2.etag
        assert (other._decode(MAP, got.data) if zstd else got.data) == tile_bytes(2)
    with ZarrTileStore(store.root, worker=True, decoded_cache_bytes=len(v1.data) - 1) as small:
        assert small.get(MAP, KEY).data == tile_bytes(2)
        assert small._held._bytes == 0  # a tile over the budget is not kept
