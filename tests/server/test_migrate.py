"""``nmp-server migrate``: a local store copied into the scale-out backend (S3 + PostgreSQL), verified.

The target must end up holding what the source holds, as it was: heads with their ETags and version
numbers, kept versions, the commit log with every field (idempotency keys, observations, delta
sizes) and its seqs, chunks that plain zarr-python reads from the bucket, and a chain of If-Match
that continues from the migrated ETags.  Runs against the session's PostgreSQL and SeaweedFS
(tests/scaleout_fixtures.py), a fresh database and bucket per test.
"""

from __future__ import annotations

import socket
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zstandard

from nmp.contract.api import MapConfig
from nmp.contract.geometry import TileKey
from nmp.contract.wire import encode_tile
from nmp.server import cli
from nmp.server.storage import ZarrTileStore
from nmp.server.storage.s3_postgres import S3PostgresTileStore, open_bucket, read_tile_from_bucket
from nmp.server.storage.zarr_store import META_FILENAME
from tests.support.store_suite import tile_bytes

pytestmark = pytest.mark.scaleout
if not (Path(__file__).parents[1] / "scaleout_fixtures.py").is_file():  # the servers' fixtures land separately
    pytest.skip("needs the postgres_server / s3_server fixtures of tests/scaleout_fixtures.py", allow_module_level=True)

ROADS = MapConfig(resolution_m=0.5, tile_cells=16, channels=4)
LANES = MapConfig(resolution_m=0.25, tile_cells=8, channels=2)
HOT = TileKey(-2, 3)  # written five times: history, observations, a delta commit


def _fill(config: MapConfig, value: float) -> bytes:
    return encode_tile(np.full(config.grid().tile_shape, value, dtype=np.float16))


@pytest.fixture
def source(tmp_path: Path) -> Path:
    """A local store with 2 maps, several tiles, a tile with history, and commits that carry idempotency
    keys, observations and a delta size; closed (its lock released), as after a server stopped."""
    root = tmp_path / "store"
    with ZarrTileStore(root, history_versions=3) as store:
        store.create_map("roads", ROADS)
        store.create_map("lanes", LANES)
        etag = store.put("roads", HOT, tile_bytes(0, ROADS), if_none_match=True, writer="vehicle-1")[0].etag
        for i in range(1, 5):
            etag = store.put(
                "roads",
                HOT,
                tile_bytes(i, ROADS),
                if_match=etag,
                writer=f"vehicle-{i % 2}",
                idempotency_key=f"key-{i}",
                observations=f"3f9a0c2be4d1:{i}-{i + 2}",
                delta_bytes=100 + i if i == 3 else None,
            )[0].etag
        for k in (TileKey(0, 0), TileKey(5, -7), TileKey(-4096, 4095)):
            store.put("roads", k, _fill(ROADS, k.tx + 0.5), if_none_match=True, writer="mapper")
        for k in (TileKey(1, 1), TileKey(2, 1)):
            store.put("lanes", k, _fill(LANES, k.tx), if_none_match=True, writer="vehicle-2", observations="ab12:1")
    return root


@pytest.fixture
def run(s3_server, bucket: str, database_url: str, monkeypatch: pytest.MonkeyPatch) -> Callable[..., int]:
    """``nmp-server migrate --from SOURCE --to s3://BUCKET …`` in this process; its exit status."""
    monkeypatch.setenv("NMP_SERVER_S3_ACCESS_KEY", s3_server.access_key)
    monkeypatch.setenv("NMP_SERVER_S3_SECRET_KEY", s3_server.secret_key)
    monkeypatch.setenv("NMP_SERVER_S3_REGION", s3_server.region)
    monkeypatch.setenv("NMP_SERVER_STORAGE_TIMEOUT_S", "3")

    def run_(source: Path, *extra: str, database: str = database_url) -> int:
        argv = ["migrate", "--from", str(source), "--to", f"s3://{bucket}", "--s3-url", s3_server.url]
        return cli.main([*argv, "--database-url", database, "--no-progress", *extra])

    return run_


@pytest.fixture
def target(s3_server, bucket: str, database_url: str) -> Iterator[Callable[[], S3PostgresTileStore]]:
    opened: list[S3PostgresTileStore] = []

    def open_() -> S3PostgresTileStore:
        store = S3PostgresTileStore(
            s3_url=s3_server.url,
            bucket=bucket,
            database_url=database_url,
            region=s3_server.region,
            access_key=s3_server.access_key,
            secret_key=s3_server.secret_key,
            timeout_s=3.0,
        )
        opened.append(store)
        return store

    yield open_
    for store in opened:
        store.close()


def _source_log(root: Path, map_id: str) -> list[tuple]:
    """The source's commit rows with every field, read straight from its SQLite (not through our code)."""
    with sqlite3.connect(f"file:{root / META_FILENAME}?mode=ro", uri=True) as db:
        return db.execute(
            "SELECT seq, tx, ty, base_etag, etag, writer, time, sha256, idempotency_key, observations, delta_bytes"
            " FROM commits WHERE map_id = ? ORDER BY seq",
            (map_id,),
        ).fetchall()


def _target_log(store: S3PostgresTileStore, map_id: str) -> list[tuple]:
    return [
        (
            c.seq,
            c.tx,
            c.ty,
            c.base_etag,
            c.etag,
            c.writer,
            c.time.timestamp(),
            c.sha256,
            k,
            c.observations,
            c.delta_bytes,
        )
        for c, k in store.commit_log(map_id)
    ]


def _source_versions(root: Path, map_id: str) -> list[tuple]:
    with sqlite3.connect(f"file:{root / META_FILENAME}?mode=ro", uri=True) as db:
        return db.execute(
            "SELECT tx, ty, version, etag, sha256 FROM versions WHERE map_id = ? ORDER BY tx, ty, version", (map_id,)
        ).fetchall()


def _snapshot(store: S3PostgresTileStore | ZarrTileStore) -> dict:
    """What a client can see: maps and configs, every tile's ETag and bytes."""
    return {
        m: (store.map_config(m), {(h.key, h.etag, store.get(m, h.key).data) for h in store.list_tiles(m)})
        for m in store.map_ids()
    }


def test_migrate_copies_maps_tiles_versions_and_commits_as_they_are(
    source: Path, run, target, s3_server, bucket
) -> None:
    with ZarrTileStore(source) as local:
        expected = _snapshot(local)
    assert run(source) == 0
    store = target()
    assert _snapshot(store) == expected
    for map_id in ("roads", "lanes"):
        assert _target_log(store, map_id) == _source_log(source, map_id)  # seqs, times, keys, observations, deltas
        assert [tuple(v) for v in store.kept_versions(map_id)] == _source_versions(source, map_id)
    assert store.version("roads", HOT, store.commit_log("roads")[2][0].etag).data == tile_bytes(2, ROADS)  # history
    assert [c.delta_bytes for c, _ in store.commit_log("roads")][:5] == [None, None, None, 103, None]

    # Plain zarr-python from the bucket, with its own S3 client, reads every tile as the source has it.
    s3 = open_bucket(
        s3_server.url,
        bucket,
        region=s3_server.region,
        access_key=s3_server.access_key,
        secret_key=s3_server.secret_key,
        timeout_s=3.0,
    )
    from zarr.storage import ObjectStore

    reader = ObjectStore(s3, read_only=True)
    for map_id, (_, tiles) in expected.items():
        for key, _, data in tiles:
            assert read_tile_from_bucket(reader, map_id, key).tobytes() == data

    # The chain continues: a conditional write on the migrated ETag succeeds, with the next version and seq.
    migrated = store.head("roads", HOT)
    replayed, _ = store.put(
        "roads", HOT, tile_bytes(4, ROADS), if_match=migrated, idempotency_key="key-4", writer="vehicle-0"
    )
    assert replayed.etag == migrated  # the key's commit came along: a retry (by its writer) there replays it
    new, created = store.put("roads", HOT, tile_bytes(9, ROADS), if_match=migrated, writer="vehicle-1")
    assert not created and new.etag.startswith('"6-')
    last = store.commit_log("roads")[-1][0]
    assert last.base_etag == migrated and last.seq > max(
        r[0] for m in ("roads", "lanes") for r in _source_log(source, m)
    )


def test_second_run_refuses_and_resume_is_a_no_op(source: Path, run, target, capsys) -> None:
    assert run(source) == 0
    store = target()
    before = {m: _target_log(store, m) for m in ("roads", "lanes")}
    capsys.readouterr()
    assert run(source) == 2
    err = capsys.readouterr().err
    assert "map 'lanes' holds a finished import from this source (pass --resume)" in err and "'roads'" in err
    assert run(source, "--resume") == 0
    out = capsys.readouterr().out
    assert "0 copied" in out and "verified" in out
    assert {m: _target_log(store, m) for m in ("roads", "lanes")} == before


def test_a_map_written_in_the_target_refuses_even_with_resume(source: Path, run, target, capsys) -> None:
    target().create_map("lanes", LANES)
    assert run(source, "--resume") == 2
    err = capsys.readouterr().err
    assert "'lanes' already exists in the target" in err
    assert target().map_ids() == ["lanes"]  # nothing claimed: the maps are claimed all together or not at all


def test_an_interrupted_migration_resumes(source: Path, run, target, monkeypatch, capsys) -> None:
    real = S3PostgresTileStore.import_tile
    calls = {"n": 0}

    def failing(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        calls["n"] += 1
        if calls["n"] == 3:
            from nmp.server.errors import StorageUnavailable

            raise StorageUnavailable("connection refused (injected)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(S3PostgresTileStore, "import_tile", failing)
    assert run(source) == 2
    err = capsys.readouterr().err
    assert "unreachable" in err and "--resume" in err
    monkeypatch.setattr(S3PostgresTileStore, "import_tile", real)
    assert run(source) == 2  # claimed by the interrupted run: refused without --resume
    assert run(source, "--resume") == 0
    assert "4 copied" in capsys.readouterr().out  # 6 tiles, 2 landed before the failure
    store = target()
    with ZarrTileStore(source) as local:
        assert _snapshot(store) == _snapshot(local)
    for map_id in ("roads", "lanes"):
        assert _target_log(store, map_id) == _source_log(source, map_id)


def test_a_corrupt_source_chunk_is_reported_not_copied(source: Path, run, target, capsys) -> None:
    chunk = source / "roads" / "prior" / "c" / "0" / str(-7 + 4096) / str(5 + 4096)  # tile (5, -7)
    assert chunk.is_file()
    chunk.write_bytes(zstandard.ZstdCompressor().compress(tile_bytes(42, ROADS)))  # valid zstd, other bytes
    assert run(source) == 1
    err = capsys.readouterr().err
    assert "tile (5, -7)" in err and "corrupt" in err
    store = target()
    assert store.head("roads", TileKey(5, -7)) is None
    assert store.head("roads", HOT) is not None  # the others are copied and verified
    assert [c.tx for c, _ in store.commit_log("roads")].count(5) == 0


def test_refuses_a_store_a_server_holds_and_what_is_not_a_store(source: Path, run, tmp_path: Path, capsys) -> None:
    with ZarrTileStore(source):  # a running server holds the store's lock
        assert run(source) == 2
        assert "in use by a server" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert run(tmp_path / "empty") == 2
    assert "not a local store" in capsys.readouterr().err


def test_an_unreachable_target_is_exit_2_and_claims_nothing(source: Path, run, target, capsys) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there
    assert run(source, database=f"postgresql://postgres@127.0.0.1:{port}/nmp") == 2
    err = capsys.readouterr().err
    assert "unreachable" in err and "nothing was claimed" in err
    assert run(source) == 0  # a plain run afterwards: nothing is half-claimed


def test_seqs_move_past_a_target_log_that_uses_them_in_order(source: Path, run, target) -> None:
    other = target()
    other.create_map("elsewhere", ROADS)  # another store's map, its commits at seq 1, 2
    etag = other.put("elsewhere", HOT, tile_bytes(1, ROADS), if_none_match=True)[0].etag
    other.put("elsewhere", HOT, tile_bytes(2, ROADS), if_match=etag)
    assert run(source) == 0
    store = target()
    for map_id in ("roads", "lanes"):
        want, got = _source_log(source, map_id), _target_log(store, map_id)
        assert [r[1:] for r in got] == [r[1:] for r in want]  # every field but the seq
        assert [r[0] - 2 for r in got] == [r[0] for r in want]  # after the target's log, order and gaps kept
    assert [c.seq for c, _ in store.commit_log("elsewhere")] == [1, 2]
