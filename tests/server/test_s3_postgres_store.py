"""The scale-out backend (S3 + PostgreSQL): the shared suite, plus what several replicas on one bucket
and database must get right: contended writes decided in PostgreSQL, a crash between commit and
publish rolled forward by another replica, no stale publish over a newer chunk, outages as 503s.

Runs against the session's PostgreSQL and SeaweedFS servers (tests/scaleout_fixtures.py), with a
fresh database and bucket per test.
"""

from __future__ import annotations

import hashlib
import socket
import threading
import time
from collections.abc import Callable, Iterator
from urllib.parse import urlsplit

import numpy as np
import obstore
import pytest
import zarr
from zarr.storage import ObjectStore

from nmp.contract.geometry import TileKey
from nmp.contract.wire import decode_tile, encode_tile
from nmp.server.conditional import Preconditions
from nmp.server.errors import PreconditionFailed, StorageUnavailable
from nmp.server.storage.base import WriteRequest
from nmp.server.storage.s3_postgres import (
    PENDING_DIR,
    S3PostgresTileStore,
    SweepReport,
    open_bucket,
    read_tile_from_bucket,
)
from tests.support.store_suite import CONFIG, KEY, MAP, TileStoreSuite, tile_bytes

pytestmark = pytest.mark.scaleout


@pytest.fixture
def open_replica(s3_server, bucket: str, database_url: str) -> Iterator[Callable[..., S3PostgresTileStore]]:
    """Opens another replica on the test's bucket and database (each with its own pool and caches)."""
    opened: list[S3PostgresTileStore] = []

    def open_(**kwargs: object) -> S3PostgresTileStore:
        kwargs = {
            "s3_url": s3_server.url,
            "bucket": bucket,
            "database_url": database_url,
            "region": s3_server.region,
            "access_key": s3_server.access_key,
            "secret_key": s3_server.secret_key,
            "timeout_s": 3.0,
            **kwargs,
        }
        store = S3PostgresTileStore(**kwargs)  # type: ignore[arg-type]
        opened.append(store)
        return store

    yield open_
    for store in opened:
        store.close()


class TestS3PostgresStore(TileStoreSuite):
    @pytest.fixture
    def store(self, open_replica: Callable[..., S3PostgresTileStore]) -> S3PostgresTileStore:
        return open_replica()


def _bucket_reader(s3_server, bucket: str) -> ObjectStore:
    """zarr-python's own view of the bucket: nothing of the server's code but the S3 client settings."""
    s3 = open_bucket(
        s3_server.url,
        bucket,
        region=s3_server.region,
        access_key=s3_server.access_key,
        secret_key=s3_server.secret_key,
        timeout_s=3.0,
    )
    return ObjectStore(s3, read_only=True)


def _increment(store: S3PostgresTileStore, times: int) -> None:
    grid, done = CONFIG.grid(), 0
    while done < times:
        current = store.get(MAP, KEY)
        try:
            store.put(MAP, KEY, encode_tile(decode_tile(current.data, grid) + np.float16(1)), if_match=current.etag)
            done += 1
        except PreconditionFailed:
            pass  # another replica won: read again and re-apply


def test_two_replicas_decide_contended_writes_in_postgres(open_replica) -> None:
    a, b = open_replica(), open_replica()
    a.create_map(MAP, CONFIG)
    assert b.map_config(MAP) == CONFIG  # a map another replica made
    a.put(MAP, KEY, tile_bytes(0), if_none_match=True)
    increments = 12
    threads = [threading.Thread(target=_increment, args=(s, increments)) for s in (a, b, a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert (decode_tile(b.get(MAP, KEY).data, CONFIG.grid()) == 4 * increments).all()
    assert (decode_tile(a.get(MAP, KEY).data, CONFIG.grid()) == 4 * increments).all()
    log = a.commits(MAP, tile=KEY, limit=1000)
    assert len(log) == 4 * increments + 1
    assert all(later.base_etag == earlier.etag for earlier, later in zip(log, log[1:]))  # one chain, no fork
    assert [c.seq for c in log] == list(range(log[0].seq, log[0].seq + len(log)))  # commit order, no gaps


def test_replicas_racing_to_create_a_tile_create_it_once(open_replica) -> None:
    a, b = open_replica(), open_replica()
    a.create_map(MAP, CONFIG)
    outcomes: list[object] = []
    start = threading.Barrier(6)

    def create(store: S3PostgresTileStore, value: int) -> None:
        start.wait()
        try:
            outcomes.append(store.put(MAP, KEY, tile_bytes(value), if_none_match=True)[0])
        except PreconditionFailed as exc:
            outcomes.append(exc)

    threads = [threading.Thread(target=create, args=(s, i)) for i, s in enumerate((a, b) * 3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    won = [o for o in outcomes if not isinstance(o, PreconditionFailed)]
    assert len(won) == 1 and len(outcomes) == 6
    assert a.head(MAP, KEY) == b.head(MAP, KEY) == won[0].etag
    assert [c.base_etag for c in a.commits(MAP)] == [None]


def test_a_crash_between_commit_and_publish_is_rolled_forward(
    open_replica, s3_server, bucket: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    a = open_replica()
    a.create_map(MAP, CONFIG)
    v1, _ = a.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    with monkeypatch.context() as patch:  # the replica dies after its COMMIT, before the chunk PUT
        patch.setattr(S3PostgresTileStore, "_publish", lambda *args, **kwargs: False)
        v2, _ = a.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
    reader = _bucket_reader(s3_server, bucket)
    assert encode_tile(read_tile_from_bucket(reader, MAP, KEY)) == tile_bytes(1)  # the chunk is still v1
    # Another replica reads it (no sweep at open: worker=True), from the staged object, and publishes it.
    b = open_replica(worker=True, publish_grace_s=0.0)
    got = b.get(MAP, KEY)
    assert got.etag == v2.etag and got.data == tile_bytes(2)
    head = b.commits(MAP, tile=KEY)[-1]
    assert head.etag == v2.etag
    from_zarr = encode_tile(read_tile_from_bucket(reader, MAP, KEY))
    assert hashlib.sha256(from_zarr).hexdigest() == head.sha256
    assert b._head_now(MAP, KEY).source is None
    assert obstore.list(b._s3, prefix=f"{PENDING_DIR}/").collect() == []


def test_the_sweep_at_open_publishes_committed_heads_and_drops_dead_writes(
    open_replica, s3_server, bucket: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    a = open_replica()
    a.create_map(MAP, CONFIG)
    other = TileKey(7, -7)
    with monkeypatch.context() as patch:
        patch.setattr(S3PostgresTileStore, "_publish", lambda *args, **kwargs: False)
        v1, _ = a.put(MAP, KEY, tile_bytes(3), if_none_match=True)
    # a write staged but never committed (its replica died), and an object no row names at all
    abandoned = a._stage(_request(other), a._codecs[MAP].encode(tile_bytes(4)))
    obstore.put(a._s3, f"{PENDING_DIR}/{MAP}.0.0.deadbeef", b"orphan")
    with monkeypatch.context() as patch:  # a sweep that finds the head row locked (another replica on it)
        patch.setattr(S3PostgresTileStore, "_publish", lambda *args, **kwargs: False)
        assert a.sweep() == SweepReport(heads_published=0, abandoned_removed=0, orphans_removed=1)
    assert a.get(MAP, KEY).data == tile_bytes(3)  # its staged object is still there: a head names it
    b = open_replica(abandoned_grace_s=0.0)
    assert b.recovery == SweepReport(heads_published=1, abandoned_removed=1, orphans_removed=0)
    assert encode_tile(read_tile_from_bucket(_bucket_reader(s3_server, bucket), MAP, KEY)) == tile_bytes(3)
    assert obstore.list(b._s3, prefix=f"{PENDING_DIR}/").collect() == []
    assert b.get(MAP, other) is None and b._query("SELECT name FROM staged") == []
    assert abandoned not in str(b._query("SELECT source FROM heads"))


def _request(key: TileKey) -> WriteRequest:
    """A checked create of ``key`` (what :meth:`TileStore.put` hands to ``_write``)."""
    data = tile_bytes(4)
    return WriteRequest(
        map_id=MAP,
        key=key,
        data=data,
        sha256=hashlib.sha256(data).hexdigest(),
        conditions=Preconditions.parse(None, True),
        writer="w",
        idempotency_key=None,
        observations=None,
    )


def test_a_stale_publisher_cannot_overwrite_a_newer_chunk(
    open_replica, s3_server, bucket: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    a, b = open_replica(), open_replica()
    a.create_map(MAP, CONFIG)
    v1, _ = a.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    late: list[tuple] = []
    with monkeypatch.context() as patch:  # replica a stalls after committing v2, before publishing it
        patch.setattr(S3PostgresTileStore, "_publish", lambda self, *args, **kwargs: late.append(args) or False)
        v2, _ = a.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
    v3, _ = b.put(MAP, KEY, tile_bytes(3), if_match=v2.etag)  # b commits and publishes v3
    ((map_id, key, name, chunk),) = late
    assert a._publish(map_id, key, name, chunk) is False  # a wakes up: its head is no longer the newest
    reader = _bucket_reader(s3_server, bucket)
    assert encode_tile(read_tile_from_bucket(reader, MAP, KEY)) == tile_bytes(3)
    assert a.get(MAP, KEY).etag == v3.etag
    assert obstore.list(a._s3, prefix=f"{PENDING_DIR}/").collect() == []  # v2's staged object went with it


def test_the_bucket_is_the_zarr_layout(open_replica, s3_server, bucket: str) -> None:
    store = open_replica()
    store.create_map(MAP, CONFIG)
    rng = np.random.default_rng(0)
    keys = [KEY, TileKey(0, 0), TileKey(-1, -1)]
    for k in keys:
        store.put(MAP, k, encode_tile(rng.standard_normal(CONFIG.grid().tile_shape)), if_none_match=True)
    group = zarr.open_group(store=_bucket_reader(s3_server, bucket), mode="r")
    assert group.attrs["nmp"]["layout"] == "nmp-prior-v1"
    array = group[f"{MAP}/prior"]
    assert array.dtype == np.float16 and array.chunks == (4, 16, 16)
    assert group[MAP].attrs["nmp"]["config"] == CONFIG.model_dump()
    for k in keys:
        assert encode_tile(read_tile_from_bucket(group.store, MAP, k)) == store.get(MAP, k).data
        assert store.read(MAP, k, zstd=True).data == obstore.get(store._s3, store._chunk_key(MAP, k)).bytes()
    assert not read_tile_from_bucket(group.store, MAP, TileKey(3, 3)).any()


def test_replicas_opening_at_once_create_the_schema_once(open_replica) -> None:
    stores: list[S3PostgresTileStore] = []
    errors: list[BaseException] = []

    def open_() -> None:
        try:
            stores.append(open_replica())
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=open_) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(stores) == 4
    assert stores[0]._query("SELECT version FROM nmp_schema") == [(1,)]


class _Proxy:
    """A TCP relay to ``upstream``; :meth:`cut` drops every connection and refuses new ones (an outage)."""

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._down = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            with self._lock:
                if self._down:  # accepted as the listener closed
                    client.close()
                    return
                server = socket.create_connection(self.upstream)
                self._conns += [client, server]
            for src, dst in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cut(self) -> None:
        with self._lock:
            self._down = True
            try:
                self._listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept (close alone does not)
            except OSError:
                pass
            self._listener.close()
            for s in self._conns:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()


def _host_port(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    return parts.hostname or "127.0.0.1", parts.port or 5432


def test_postgres_down_is_503_within_seconds(open_replica, database_url: str) -> None:
    proxy = _Proxy(_host_port(database_url))
    host, port = _host_port(database_url)
    store = open_replica(database_url=database_url.replace(f"{host}:{port}", f"127.0.0.1:{proxy.port}", 1))
    store.create_map(MAP, CONFIG)
    v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    proxy.cut()
    for call in (
        lambda: store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag),
        lambda: store.head(MAP, KEY),
        lambda: store.commits(MAP),
    ):
        started = time.monotonic()
        with pytest.raises(StorageUnavailable) as info:
            call()
        assert time.monotonic() - started < 10 and info.value.retry_after
    with pytest.raises(StorageUnavailable):
        open_replica(database_url=database_url.replace(f"{host}:{port}", f"127.0.0.1:{proxy.port}", 1))


def test_s3_down_is_503_and_stores_nothing(open_replica, s3_server) -> None:
    proxy = _Proxy(_host_port(s3_server.url))
    host, port = _host_port(s3_server.url)
    store = open_replica(s3_url=s3_server.url.replace(f"{host}:{port}", f"127.0.0.1:{proxy.port}", 1))
    store.create_map(MAP, CONFIG)
    v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    store._held = type(store._held)(0)  # every read goes to the bucket
    proxy.cut()
    for call in (lambda: store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag), lambda: store.get(MAP, KEY)):
        started = time.monotonic()
        with pytest.raises(StorageUnavailable):
            call()
        assert time.monotonic() - started < 15
    assert store.head(MAP, KEY) == v1.etag and len(store.commits(MAP)) == 1  # nothing committed
    assert store._query("SELECT count(*) FROM staged") == [(0,)]


def test_a_write_whose_staged_chunk_was_swept_stores_nothing(open_replica, monkeypatch: pytest.MonkeyPatch) -> None:
    a, sweeper = open_replica(), open_replica(abandoned_grace_s=0.0)
    a.create_map(MAP, CONFIG)
    stage = S3PostgresTileStore._stage

    def stage_then_stall(self: S3PostgresTileStore, request, chunk: bytes) -> str:
        name = stage(self, request, chunk)
        sweeper.sweep()  # the writer stalled past the grace: another replica takes its staged write as dead
        return name

    monkeypatch.setattr(S3PostgresTileStore, "_stage", stage_then_stall)
    with pytest.raises(StorageUnavailable, match="swept"):
        a.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    assert a.head(MAP, KEY) is None and a.commits(MAP) == []


def test_an_older_chunk_put_that_lands_late_is_repaired(open_replica, s3_server, bucket: str) -> None:
    store = open_replica()
    store.create_map(MAP, CONFIG)
    v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    v2, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
    # v1's publish PUT timed out at the client but reached S3 after v2's publish
    chunk_key = store._chunk_key(MAP, KEY)
    obstore.put(store._s3, chunk_key, store._codecs[MAP].encode(tile_bytes(1)), attributes={"nmp-version": "1"})
    reader = open_replica(worker=True)  # nothing held in memory
    got = reader.get(MAP, KEY)
    assert got.etag == v2.etag and got.data == tile_bytes(2)
    assert encode_tile(read_tile_from_bucket(_bucket_reader(s3_server, bucket), MAP, KEY)) == tile_bytes(2)
    obstore.delete(store._s3, chunk_key)  # a lost chunk comes back from the kept payload too
    assert open_replica(worker=True).read(MAP, KEY, zstd=True).data == store._codecs[MAP].encode(tile_bytes(2))
