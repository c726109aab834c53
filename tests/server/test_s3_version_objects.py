"""The scale-out backend's data plane: tile versions as immutable objects in the bucket, PostgreSQL
holding only references, two transactions and a few kB of WAL per commit, reads of a version by
presigned URL (no replica on the path), one commit sequence per map, and the in-place upgrade of a
database of the first layout (payloads as bytea, one global sequence), verified tile by tile.

Runs against the session's PostgreSQL and SeaweedFS servers (tests/scaleout_fixtures.py).
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
import time
from collections.abc import Callable, Iterator

import httpx
import numpy as np
import obstore
import psycopg
import pytest
import zarr
from numcodecs.zstd import Zstd
from zarr.storage import ObjectStore

from nmp.client.tiles import TileClient
from nmp.contract.api import MapConfig, heads_path, map_path, tile_path
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile
from nmp.server.errors import StorageError
from nmp.server.storage import s3_postgres
from nmp.server.storage.s3_postgres import PENDING_DIR, VERSIONS_DIR, S3PostgresTileStore, read_tile_from_bucket
from nmp.server.storage.zarr_store import create_map_nodes
from tests.support import LiveServer
from tests.support.store_suite import CONFIG, KEY, MAP, tile_bytes

pytestmark = pytest.mark.scaleout

BIG = MapConfig(resolution_m=1.2, tile_cells=128, channels=32)  # 1 MiB tiles, as in production


@pytest.fixture
def open_replica(s3_server, bucket: str, database_url: str) -> Iterator[Callable[..., S3PostgresTileStore]]:
    opened: list[S3PostgresTileStore] = []

    def open_(**kwargs: object) -> S3PostgresTileStore:
        store = S3PostgresTileStore(
            **{  # type: ignore[arg-type]
                "s3_url": s3_server.url,
                "bucket": bucket,
                "database_url": database_url,
                "region": s3_server.region,
                "access_key": s3_server.access_key,
                "secret_key": s3_server.secret_key,
                "timeout_s": 3.0,
                **kwargs,
            }
        )
        opened.append(store)
        return store

    yield open_
    for store in opened:
        store.close()


def _database_counters(database_url: str) -> tuple[int, str]:
    """``(committed transactions of the database, WAL position)``, from a session of its own.

    Closed sessions publish their statistics as they exit, a moment later on a busy machine: read until
    two readings 0.3 s apart agree (at most 5 s).
    """
    with psycopg.connect(database_url, autocommit=True) as conn:
        sql = "SELECT xact_commit, pg_current_wal_lsn()::text FROM pg_stat_database WHERE datname = current_database()"
        last, deadline = None, time.monotonic() + 5.0
        while True:
            time.sleep(0.3)
            conn.execute("SELECT pg_stat_clear_snapshot()")  # a fresh look at the statistics, not this session's cache
            now = conn.execute(sql).fetchone()
            if (last is not None and now[0] == last[0]) or time.monotonic() > deadline:
                return now
            last = now


def _wal_bytes(database_url: str, later: str, earlier: str) -> int:
    with psycopg.connect(database_url, autocommit=True) as conn:
        return int(conn.execute("SELECT pg_wal_lsn_diff(%s, %s)", (later, earlier)).fetchone()[0])


def _settled(store: S3PostgresTileStore) -> None:
    """Wait for the identity objects the store is leaving in its background thread (FIFO, one thread)."""
    store._leaver.submit(lambda: None).result(timeout=30)


def _tiles(count: int) -> list[bytes]:
    rng = np.random.default_rng(0)
    return [encode_tile(rng.standard_normal(BIG.grid().tile_shape).astype(np.float16)) for _ in range(count)]


def test_a_commit_is_two_transactions_and_no_payload_in_the_wal(
    open_replica, database_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    setup = open_replica()
    setup.create_map(MAP, BIG)
    etag = setup.put(MAP, KEY, _tiles(1)[0], if_none_match=True)[0].etag
    setup.close()
    payloads = _tiles(21)

    def batch(count: int) -> tuple[int, int]:
        """Transactions and WAL bytes of ``count`` commits on a freshly opened replica, closed before counting."""
        nonlocal etag
        before = _database_counters(database_url)
        store = open_replica(worker=True)  # no sweep at open
        for data in payloads[:count]:
            etag = store.put(MAP, KEY, data, if_match=etag, idempotency_key=f"k-{etag}")[0].etag
        store.close()
        after = _database_counters(database_url)
        return after[0] - before[0], _wal_bytes(database_url, after[1], before[1])

    # A replica's first write also loads the map's config: one commit's batch is subtracted with it.
    # PostgreSQL's count: an autovacuum worker visiting the database adds a transaction now and then, so the
    # least of three tries (what another session adds is never negative) ...
    one_xacts, one_wal = batch(1)
    tries = [batch(21) for _ in range(3)]
    per_commit_xacts = min((xacts - one_xacts) / 20 for xacts, _ in tries)
    per_commit_wal = min((wal - one_wal) / 20 for _, wal in tries)
    assert per_commit_xacts <= 2.1, [(xacts - one_xacts) / 20 for xacts, _ in tries]
    # ... and exactly, as the replica opens them: every pooled connection use is one statement or one block.
    used: list[str] = []
    connection = S3PostgresTileStore._connection
    monkeypatch.setattr(
        S3PostgresTileStore, "_connection", lambda self, doing: used.append(doing) or connection(self, doing)
    )
    store = open_replica(worker=True)
    store.map_config(MAP)  # a replica's first write loads the config
    del used[:]
    store.put(MAP, KEY, payloads[0], if_match=etag, idempotency_key="exact")
    assert used == ["staging the write failed", f"committing tile {KEY} of map {MAP!r} failed"]
    assert per_commit_wal <= 16_000, per_commit_wal  # references only: the 1 MiB payload is in the bucket
    assert not open_replica(worker=True)._has_payload_column_now()


def test_reads_of_any_version_need_no_replica(open_replica, monkeypatch: pytest.MonkeyPatch) -> None:
    store = open_replica(presign_reads=True)
    store.create_map(MAP, CONFIG)
    v1, _ = store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
    v2, _ = store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
    gets: list[str] = []
    real_get = obstore.get
    monkeypatch.setattr(s3_postgres.obstore, "get", lambda s3, key, **kw: gets.append(key) or real_get(s3, key, **kw))
    urls = {v.etag: store.version_location(MAP, KEY, v.etag, zstd=True) for v in (v1, v2)}
    assert gets == []  # the replica asked the bucket for nothing
    for v, value in ((v1, 1), (v2, 2)):  # the current version and one of the history, straight from the bucket
        with httpx.stream("GET", urls[v.etag], headers={"Accept-Encoding": "zstd"}) as got:
            assert got.status_code == 200 and "immutable" in got.headers["cache-control"]
            assert got.headers["content-encoding"] == "zstd"  # as the app's own zstd version URL answers
            stored = b"".join(got.iter_raw())
        assert stored == store._codecs[MAP].encode(tile_bytes(value))
    assert stored == store.read(MAP, KEY, zstd=True).data
    assert httpx.get(urls[v2.etag]).content == tile_bytes(2)  # a client that decodes zstd gets the payload
    # Identity: the version object holds zstd; each write left its payload beside it, so any replica hands
    # out the bucket's URL for it too, from the first read on, and never asks the bucket for the bytes.
    del gets[:]  # (the read of the head above)
    other = open_replica(worker=True, presign_reads=True)
    for v, value in ((v1, 1), (v2, 2)):
        url = other.version_location(MAP, KEY, v.etag, zstd=False)
        assert httpx.get(url).content == tile_bytes(value) and gets == []
    # A version written without presigned reads (or imported) has none: the app serves its first identity
    # GET and leaves the object in the background, and from then on the bucket serves it.
    plain = open_replica(worker=True)
    v3, _ = plain.put(MAP, KEY, tile_bytes(3), if_match=v2.etag)
    assert other.version_location(MAP, KEY, v3.etag, zstd=False) is None
    assert other.read_version(MAP, KEY, v3.etag, zstd=False).data == tile_bytes(3)
    _settled(other)
    assert httpx.get(store.version_location(MAP, KEY, v3.etag, zstd=False)).content == tile_bytes(3)
    assert store.version_location(MAP, KEY, '"9-0000000000000000"', zstd=True) is None  # not a kept version
    assert open_replica().version_location(MAP, KEY, v2.etag, zstd=True) is None  # off unless the deployment says


def test_each_version_is_an_object_written_once_and_a_corrupted_one_is_never_served(open_replica) -> None:
    store = open_replica(history_versions=2, presign_reads=True)
    store.create_map(MAP, CONFIG)
    v, _ = store.put(MAP, KEY, tile_bytes(0), if_none_match=True)
    for i in range(1, 5):
        v, _ = store.put(MAP, KEY, tile_bytes(i), if_match=v.etag)  # each with its identity object
        assert httpx.get(store.version_location(MAP, KEY, v.etag, zstd=False)).content == tile_bytes(i)
    prefix = f"{VERSIONS_DIR}/{MAP}/{KEY.tx}.{KEY.ty}/"
    objects = {m["path"] for m in obstore.list(store._s3, prefix=prefix).collect()}
    named = {o for (o,) in store._query("SELECT object FROM versions UNION SELECT object FROM heads")}
    assert len(named) == 3  # the head and two before it; older ones deleted with their rows (and identity objects)
    assert objects == named | {f"{o}.identity" for o in named}
    assert store.sweep().orphans_removed == 0
    (current,) = store._query("SELECT object FROM heads")[0]
    stored = bytes(obstore.get(store._s3, current).bytes())
    assert not store._create_version_object(current, b"other bytes", "0" * 64, "test")  # If-None-Match: *
    assert bytes(obstore.get(store._s3, current).bytes()) == stored

    # A hand outside the server rewrites a kept version: reads refuse it rather than serve it.
    (older,) = store._query("SELECT object FROM versions WHERE version = 3")[0]
    etag3 = store._query("SELECT etag FROM versions WHERE version = 3")[0][0]
    obstore.put(store._s3, older, store._codecs[MAP].encode(tile_bytes(9)))
    with pytest.raises(StorageError, match="does not hold"):
        open_replica(worker=True).version(MAP, KEY, etag3)
    obstore.delete(store._s3, store._chunk_key(MAP, KEY))  # and a chunk is never repaired from a corrupt object
    obstore.put(store._s3, current, store._codecs[MAP].encode(tile_bytes(9)))
    with pytest.raises(StorageError, match="does not hold"):
        open_replica(worker=True).get(MAP, KEY)


def test_commits_to_two_maps_never_wait_on_one_lock(open_replica, database_url: str) -> None:
    store = open_replica()
    store.create_map("map-a", CONFIG)
    store.create_map("map-b", CONFIG)
    a1, _ = store.put("map-a", KEY, tile_bytes(1), if_none_match=True)
    store.put("map-b", KEY, tile_bytes(1), if_none_match=True)
    done: list[object] = []
    with psycopg.connect(database_url) as holder:  # a transaction left open on map a's sequence row
        holder.execute("SELECT seq FROM log_seqs WHERE map_id = 'map-a' FOR UPDATE")
        blocked = threading.Thread(target=lambda: done.append(store.put("map-a", KEY, tile_bytes(2), if_match=a1.etag)))
        blocked.start()
        started = time.monotonic()
        b, _ = store.put("map-b", TileKey(5, 5), tile_bytes(3), if_none_match=True)  # commits meanwhile
        assert time.monotonic() - started < 1.5
        assert store.commits("map-b")[-1].etag == b.etag
        time.sleep(0.3)
        assert done == []  # map a's commit waits for its own map's row, and only for it
        holder.rollback()
    blocked.join(timeout=5)
    assert len(done) == 1
    assert [c.seq for c in store.commits("map-a")] == [1, 2] and [c.seq for c in store.commits("map-b")] == [1, 2]


# -- a database of layout 1: payloads as bytea, one global sequence (the server before this layout) ----------

_LAYOUT_1 = """
CREATE TABLE nmp_schema (id integer PRIMARY KEY CHECK (id = 1), version integer NOT NULL);
INSERT INTO nmp_schema VALUES (1, 1);
CREATE TABLE maps (map_id text PRIMARY KEY, config text NOT NULL, created double precision NOT NULL);
CREATE TABLE heads (
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    version bigint NOT NULL, etag text NOT NULL, sha256 text NOT NULL, nbytes integer NOT NULL,
    source text, committed double precision NOT NULL, PRIMARY KEY (map_id, ty, tx)
);
CREATE INDEX heads_by_source ON heads (source) WHERE source IS NOT NULL;
CREATE TABLE commits (
    seq bigint PRIMARY KEY, map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    base_etag text, etag text NOT NULL, writer text NOT NULL, time double precision NOT NULL,
    sha256 text NOT NULL, idempotency_key text, observations text, delta_bytes integer
);
CREATE INDEX commits_by_map ON commits (map_id, seq);
CREATE INDEX commits_by_tile ON commits (map_id, tx, ty, seq);
CREATE INDEX commits_by_writer ON commits (map_id, writer, seq);
CREATE UNIQUE INDEX commits_by_idempotency_key ON commits (map_id, tx, ty, idempotency_key)
    WHERE idempotency_key IS NOT NULL;
CREATE TABLE log_seq (id integer PRIMARY KEY CHECK (id = 1), seq bigint NOT NULL);
CREATE TABLE staged (name text PRIMARY KEY, created timestamptz NOT NULL DEFAULT now());
CREATE TABLE versions (
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    version bigint NOT NULL, etag text NOT NULL, sha256 text NOT NULL, payload bytea NOT NULL,
    PRIMARY KEY (map_id, tx, ty, version)
);
CREATE INDEX versions_by_etag ON versions (map_id, tx, ty, etag);
"""


def _etag(version: int, data: bytes) -> str:
    return f'"{version}-{hashlib.sha256(data).hexdigest()[:16]}"'


class _Layout1:
    """Writes a deployment of the first layout as its server left it: rows, chunks, a staged object."""

    def __init__(self, database_url: str, s3: obstore.store.S3Store) -> None:
        self.conn = psycopg.connect(database_url, autocommit=True)
        self.s3, self.seq = s3, 0
        self.conn.execute(_LAYOUT_1)
        self.root = zarr.open_group(store=ObjectStore(s3), mode="a", zarr_format=3)
        self.root.attrs["nmp"] = {"layout": "nmp-prior-v1"}

    def map(self, map_id: str) -> None:
        create_map_nodes(self.root, map_id, CONFIG, 3)
        self.conn.execute("INSERT INTO maps VALUES (%s, %s, 0)", (map_id, CONFIG.model_dump_json()))

    def tile(self, map_id: str, key: TileKey, values: list[float], *, keep: bool = True, published: bool = True):
        codec = Zstd(level=3)  # the array's codec (create_map_nodes at level 3)
        etag = None
        for version, value in enumerate(values, start=1):
            data = tile_bytes(value)
            base, etag = etag, _etag(version, data)
            self.seq += 1
            self.conn.execute(
                "INSERT INTO commits VALUES (%s, %s, %s, %s, %s, %s, 'old-writer', %s, %s, NULL, NULL, NULL)",
                (self.seq, map_id, key.tx, key.ty, base, etag, float(self.seq), hashlib.sha256(data).hexdigest()),
            )
            if keep:
                self.conn.execute(
                    "INSERT INTO versions VALUES (%s, %s, %s, %s, %s, %s, %s)",
                    (map_id, key.tx, key.ty, version, etag, hashlib.sha256(data).hexdigest(), data),
                )
        chunk_key = f"{map_id}/prior/c/0/{key.ty + 4096}/{key.tx + 4096}"
        last, n = tile_bytes(values[-1]), len(values)
        source = None
        if published:
            obstore.put(self.s3, chunk_key, codec.encode(last), attributes={"nmp-version": str(n)})
        else:  # committed, not yet copied to its chunk: the bytes are in the staged object
            obstore.put(
                self.s3, chunk_key, codec.encode(tile_bytes(values[-2])), attributes={"nmp-version": str(n - 1)}
            )
            source = f"{map_id}.{key.tx}.{key.ty}.0123abcd"
            obstore.put(self.s3, f"{PENDING_DIR}/{source}", codec.encode(last))
        self.conn.execute(
            "INSERT INTO heads VALUES (%s, %s, %s, %s, %s, %s, %s, %s, 0)",
            (map_id, key.tx, key.ty, n, _etag(n, last), hashlib.sha256(last).hexdigest(), len(last), source),
        )
        self.conn.execute("INSERT INTO log_seq VALUES (1, %s) ON CONFLICT (id) DO UPDATE SET seq = %s", (self.seq,) * 2)


def test_a_layout_1_database_is_upgraded_in_place_tile_by_tile(open_replica, s3_server, bucket, database_url) -> None:
    old = _Layout1(database_url, s3_server.obstore_store(bucket))
    old.map("map-a")
    old.map("map-b")
    old.tile("map-a", KEY, [1, 2, 3])
    old.tile("map-a", TileKey(0, 0), [4], keep=False)  # history_versions = 0: the bytes only in the chunk
    old.tile("map-b", KEY, [5, 6], published=False)  # a head its writer never published
    old.tile("map-b", TileKey(1, 1), [7, 8])
    old.conn.execute("UPDATE versions SET payload = %s WHERE map_id = 'map-b' AND tx = 1 AND version = 1", (b"x",))

    store = open_replica()  # opening upgrades: the schema at once, the bytes tile by tile (the sweep)
    assert store.recovery.versions_upgraded == 3  # map-b (1, 1) holds a corrupt payload: left as it is, reported
    assert store._legacy_payloads  # so the payload column stays until every tile is upgraded
    for map_id, key, values in (("map-a", KEY, [1, 2, 3]), ("map-a", TileKey(0, 0), [4]), ("map-b", KEY, [5, 6])):
        assert store.get(map_id, key).data == tile_bytes(values[-1])
        assert store.get(map_id, key).etag == _etag(len(values), tile_bytes(values[-1]))  # clients' ETags stay valid
        for version, value in enumerate(values, start=1):  # the history as it was kept
            assert store.version(map_id, key, _etag(version, tile_bytes(value))).data == tile_bytes(value)
    rows = store._query(
        "SELECT object, sha256 FROM versions WHERE object IS NOT NULL UNION SELECT object, sha256 FROM heads"
        " WHERE object IS NOT NULL"
    )
    for name, sha in rows:  # every reference names an object holding exactly its bytes
        assert hashlib.sha256(store._decode("map-a", bytes(obstore.get(store._s3, name).bytes()))).hexdigest() == sha
    reader = ObjectStore(s3_server.obstore_store(bucket), read_only=True)
    assert encode_tile(read_tile_from_bucket(reader, "map-b", KEY)) == tile_bytes(6)  # published from its object
    assert obstore.list(store._s3, prefix=f"{PENDING_DIR}/").collect() == []  # the layout-1 staged object went
    assert store._query("SELECT to_regclass('log_seq')") == [(None,)]  # a layout-1 server can no longer commit

    # Writes continue each map's log after the old global sequence (every after= cursor stays valid).
    head = store.head("map-a", KEY)
    store.put("map-a", KEY, tile_bytes(10), if_match=head)
    store.put("map-b", TileKey(1, 1), tile_bytes(11), if_match=store.head("map-b", TileKey(1, 1)))
    assert store.commits("map-a")[-1].seq == store.commits("map-b")[-1].seq == old.seq + 1

    # The corrupt payload repaired (by hand, from a backup), the next open finishes: no bytes left in PostgreSQL.
    old.conn.execute(
        "UPDATE versions SET payload = %s WHERE map_id = 'map-b' AND tx = 1 AND version = 1", (tile_bytes(7),)
    )
    again = open_replica()
    assert again.recovery.versions_upgraded == 1 and not again._legacy_payloads
    assert again.version("map-b", TileKey(1, 1), _etag(1, tile_bytes(7))).data == tile_bytes(7)
    assert not again._has_payload_column_now()
    old.conn.close()


@pytest.mark.e2e
def test_a_replica_with_presigned_reads_redirects_every_read_to_the_bucket(
    tmp_path, s3_server, bucket: str, database_url: str
) -> None:
    env = {
        "NMP_SERVER_AUTH": "false",
        "NMP_SERVER_S3_PRESIGN_READS": "true",
        "NMP_SERVER_S3_ACCESS_KEY": s3_server.access_key,
        "NMP_SERVER_S3_SECRET_KEY": s3_server.secret_key,
        "NMP_SERVER_S3_REGION": s3_server.region,
    }
    args = ("--s3-url", s3_server.endpoint_url, "--bucket", bucket, "--database-url", database_url)
    with LiveServer(tmp_path / "replica", backend="s3", extra_args=args, env=env) as replica:  # started
        http = httpx.Client(base_url=replica.url, timeout=30)
        assert http.put(map_path(MAP), json=CONFIG.model_dump()).status_code == 201
        octets = {"Content-Type": "application/octet-stream"}
        put = http.put(tile_path(MAP, KEY), content=tile_bytes(3), headers={**octets, "If-None-Match": "*"})
        assert put.status_code == 201
        identity, zstd = {"Accept-Encoding": "identity"}, {"Accept-Encoding": "zstd"}
        for headers in (identity, zstd):  # every read, the first too, is a 307 to its immutable object
            moved = http.get(tile_path(MAP, KEY), headers=headers)
            assert moved.status_code == 307 and moved.headers["Location"].startswith(s3_server.endpoint_url)
            assert httpx.get(moved.headers["Location"]).content == tile_bytes(3)
        # A client that follows the 307 keeps the tile's ETag (the bucket names its object with its own).
        audit = TileClient(httpx.AsyncClient(base_url=replica.url, timeout=30), MAP, CONFIG.grid())
        assert asyncio.run(audit.get_bytes(KEY)) == (tile_bytes(3), put.headers["ETag"])
        # The area's freshness answer names the bucket's URLs too (one listing, no query per tile).
        heads = http.get(heads_path(MAP), params={"bbox": "-15,25,-9,31"}).json()["tiles"]
        assert [(h["tx"], h["ty"], h["etag"]) for h in heads] == [(KEY.tx, KEY.ty, put.headers["ETag"])]
        for field in ("url", "url_zstd"):
            assert httpx.get(heads[0][field]).content == tile_bytes(3)
        http.close()
