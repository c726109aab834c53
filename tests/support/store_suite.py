"""The shared test suite of the :class:`~server.storage.TileStore` interface.

Every backend passes the same tests; a backend's test module only supplies the ``store`` fixture::

    class TestMyStore(TileStoreSuite):
        @pytest.fixture
        def store(self, tmp_path):
            with MyStore(tmp_path) as s:
                yield s
"""

from __future__ import annotations

import hashlib
import threading

import numpy as np
import pytest

from nmp.contract.api import MapConfig
from nmp.contract.geometry import TileKey
from nmp.contract.wire import decode_tile, encode_tile
from nmp.server.errors import (
    IdempotencyKeyReused,
    InvalidPrecondition,
    InvalidRequest,
    InvalidTile,
    MapConfigConflict,
    MapNotFound,
    PreconditionFailed,
    PreconditionRequired,
    TileOutOfRange,
)
from nmp.server.storage import TILE_COORD_LIMIT, TileRange, TileStore

CONFIG = MapConfig(resolution_m=0.5, tile_cells=16, channels=4)
MAP = "test-map"
KEY = TileKey(-2, 3)


def tile_bytes(value: float, config: MapConfig = CONFIG) -> bytes:
    return encode_tile(np.full(config.grid().tile_shape, value, dtype=np.float16))


class TileStoreSuite:
    """Subclass and provide a ``store`` fixture yielding an empty, open store."""

    @pytest.fixture
    def store(self) -> TileStore:
        raise NotImplementedError("a backend's test class provides the store fixture")

    @pytest.fixture
    def map_store(self, store: TileStore) -> TileStore:
        store.create_map(MAP, CONFIG)
        return store

    # -- maps ----------------------------------------------------------------------------------

    def test_create_map_then_same_config_is_noop(self, store: TileStore) -> None:
        assert store.create_map(MAP, CONFIG) is True
        assert store.create_map(MAP, CONFIG) is False
        assert store.map_config(MAP) == CONFIG
        assert store.map_ids() == [MAP]

    def test_create_map_with_other_config_conflicts(self, store: TileStore) -> None:
        store.create_map(MAP, CONFIG)
        with pytest.raises(MapConfigConflict):
            store.create_map(MAP, CONFIG.model_copy(update={"channels": 8}))
        assert store.map_config(MAP) == CONFIG

    def test_a_layer_of_another_model_conflicts(self, store: TileStore) -> None:
        # A neural prior only means something to the model that wrote it: same grid, other model = conflict.
        written_by_a = CONFIG.model_copy(update={"model": "nmp-aaaa"})
        store.create_map(MAP, written_by_a)
        assert store.create_map(MAP, written_by_a) is False
        for other in ("nmp-bbbb", None):
            with pytest.raises(MapConfigConflict):
                store.create_map(MAP, CONFIG.model_copy(update={"model": other}))
        assert store.map_config(MAP) == written_by_a

    def test_unknown_map(self, store: TileStore) -> None:
        assert store.get_map("nope") is None
        assert store.map_config("nope") is None
        for call in (
            lambda: store.get("nope", KEY),
            lambda: store.head("nope", KEY),
            lambda: store.list_tiles("nope"),
            lambda: store.commits("nope"),
            lambda: store.put("nope", KEY, tile_bytes(1), if_none_match=True),
        ):
            with pytest.raises(MapNotFound):
                call()

    def test_map_stats(self, map_store: TileStore) -> None:
        map_store.create_map("other", CONFIG)
        v, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        map_store.put(MAP, KEY, tile_bytes(2), if_match=v.etag)
        map_store.put(MAP, TileKey(0, 0), tile_bytes(3), if_none_match=True)
        info = map_store.get_map(MAP)
        assert info is not None
        assert (info.tiles, info.bytes, info.commits) == (2, 2 * CONFIG.grid().tile_nbytes, 3)
        assert [m.map_id for m in map_store.list_maps()] == ["other", MAP]
        assert map_store.list_maps()[0].tiles == 0

    # -- reads and conditional writes ----------------------------------------------------------

    def test_never_written_tile_is_none(self, map_store: TileStore) -> None:
        assert map_store.get(MAP, KEY) is None
        assert map_store.head(MAP, KEY) is None
        assert map_store.list_tiles(MAP) == []

    def test_create_then_read(self, map_store: TileStore) -> None:
        data = tile_bytes(1.5)
        version, created = map_store.put(MAP, KEY, data, if_none_match=True, writer="car-1")
        assert created
        assert version.sha256 == hashlib.sha256(data).hexdigest()
        assert version.etag.startswith('"') and version.etag.endswith('"')
        got = map_store.get(MAP, KEY)
        assert got is not None and got.data == data and got.etag == version.etag and got.sha256 == version.sha256
        assert map_store.head(MAP, KEY) == version.etag

    def test_create_only_refuses_existing(self, map_store: TileStore) -> None:
        v, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match="*")
        with pytest.raises(PreconditionFailed) as info:
            map_store.put(MAP, KEY, tile_bytes(2), if_none_match=True)
        assert info.value.current_etag == v.etag
        assert map_store.get(MAP, KEY).data == tile_bytes(1)

    def test_if_match_replaces_current_only(self, map_store: TileStore) -> None:
        v1, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        v2, created = map_store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)
        assert not created and v2.etag != v1.etag
        with pytest.raises(PreconditionFailed) as info:
            map_store.put(MAP, KEY, tile_bytes(3), if_match=v1.etag)  # stale
        assert info.value.current_etag == v2.etag
        assert map_store.get(MAP, KEY).data == tile_bytes(2)

    def test_if_match_on_missing_tile_fails(self, map_store: TileStore) -> None:
        with pytest.raises(PreconditionFailed) as info:
            map_store.put(MAP, KEY, tile_bytes(1), if_match='"1-0000000000000000"')
        assert info.value.current_etag is None
        with pytest.raises(PreconditionFailed):
            map_store.put(MAP, KEY, tile_bytes(1), if_match="*")
        assert map_store.get(MAP, KEY) is None

    def test_if_match_star_and_lists(self, map_store: TileStore) -> None:
        v1, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        v2, _ = map_store.put(MAP, KEY, tile_bytes(2), if_match="*")
        v3, _ = map_store.put(MAP, KEY, tile_bytes(3), if_match=f'"x-1", {v2.etag}')
        with pytest.raises(PreconditionFailed):  # If-Match uses the strong comparison
            map_store.put(MAP, KEY, tile_bytes(4), if_match=f"W/{v3.etag}")
        assert map_store.head(MAP, KEY) == v3.etag != v1.etag

    def test_unconditional_write_is_refused(self, map_store: TileStore) -> None:
        with pytest.raises(PreconditionRequired):
            map_store.put(MAP, KEY, tile_bytes(1))
        assert map_store.get(MAP, KEY) is None

    def test_malformed_condition(self, map_store: TileStore) -> None:
        with pytest.raises(InvalidPrecondition):
            map_store.put(MAP, KEY, tile_bytes(1), if_match="unquoted")

    def test_etag_changes_on_every_write_even_for_identical_bytes(self, map_store: TileStore) -> None:
        data = tile_bytes(7)
        v1, _ = map_store.put(MAP, KEY, data, if_none_match=True)
        v2, _ = map_store.put(MAP, KEY, data, if_match=v1.etag)
        assert v2.etag != v1.etag and v2.sha256 == v1.sha256

    def test_empty_prior_written_explicitly_is_stored(self, map_store: TileStore) -> None:
        v, _ = map_store.put(MAP, KEY, tile_bytes(0), if_none_match=True)
        got = map_store.get(MAP, KEY)
        assert got is not None and got.etag == v.etag and got.data == tile_bytes(0)
        assert [h.key for h in map_store.list_tiles(MAP)] == [KEY]

    @pytest.mark.parametrize("bad", ["short", "long", "nan", "inf"])
    def test_invalid_payload_leaves_tile_untouched(self, map_store: TileStore, bad: str) -> None:
        v, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True)
        good = tile_bytes(1)
        if bad == "short":
            data = good[:-2]
        elif bad == "long":
            data = good + b"\0\0"
        else:
            arr = np.frombuffer(good, dtype="<f2").copy()
            arr[5] = np.nan if bad == "nan" else np.inf
            data = arr.tobytes()
        with pytest.raises(InvalidTile):
            map_store.put(MAP, KEY, data, if_match=v.etag)
        got = map_store.get(MAP, KEY)
        assert got is not None and got.etag == v.etag and got.data == good
        assert len(map_store.commits(MAP)) == 1

    def test_coordinates_out_of_range(self, map_store: TileStore) -> None:
        for key in (TileKey(TILE_COORD_LIMIT, 0), TileKey(0, -TILE_COORD_LIMIT - 1)):
            with pytest.raises(TileOutOfRange):
                map_store.put(MAP, key, tile_bytes(1), if_none_match=True)
        corner = TileKey(-TILE_COORD_LIMIT, TILE_COORD_LIMIT - 1)
        map_store.put(MAP, corner, tile_bytes(2), if_none_match=True)
        assert map_store.get(MAP, corner).data == tile_bytes(2)

    # -- idempotency ---------------------------------------------------------------------------

    def test_idempotency_key_replays_the_commit(self, map_store: TileStore) -> None:
        data = tile_bytes(1)
        v1, created = map_store.put(MAP, KEY, data, if_none_match=True, idempotency_key="k1")
        again, created_again = map_store.put(MAP, KEY, data, if_none_match=True, idempotency_key="k1")
        assert created and created_again and again.etag == v1.etag
        v2, _ = map_store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
        replay, created = map_store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag, idempotency_key="k2")
        assert replay.etag == v2.etag and not created
        assert len(map_store.commits(MAP)) == 2
        # The key is per tile: the same key on another tile is a new write.
        other, created = map_store.put(MAP, TileKey(9, 9), data, if_none_match=True, idempotency_key="k1")
        assert created and map_store.head(MAP, TileKey(9, 9)) == other.etag
        assert len(map_store.commits(MAP)) == 3

    def test_idempotency_key_with_other_bytes_is_refused(self, map_store: TileStore) -> None:
        v1, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True, idempotency_key="k1")
        with pytest.raises(IdempotencyKeyReused) as info:
            map_store.put(MAP, KEY, tile_bytes(5), if_match=v1.etag, idempotency_key="k1")
        assert info.value.etag == v1.etag
        assert map_store.get(MAP, KEY).data == tile_bytes(1)

    # -- listing and the commit log ------------------------------------------------------------

    def test_list_tiles_in_range(self, map_store: TileStore) -> None:
        keys = [TileKey(tx, ty) for tx in (-1, 0, 1, 2) for ty in (-1, 0, 1)]
        for k in keys:
            map_store.put(MAP, k, tile_bytes(1), if_none_match=True)
        everything = map_store.list_tiles(MAP)
        assert [h.key for h in everything] == sorted(keys, key=lambda k: (k.ty, k.tx))
        assert all(h.etag == map_store.head(MAP, h.key) for h in everything)
        inside = map_store.list_tiles(MAP, TileRange(0, -1, 1, 0))
        assert {h.key for h in inside} == {TileKey(0, -1), TileKey(1, -1), TileKey(0, 0), TileKey(1, 0)}
        assert all(h.nbytes == CONFIG.grid().tile_nbytes for h in inside)

    def test_bbox_in_metres(self) -> None:
        grid = CONFIG.grid()  # 16 cells × 0.5 m = 8 m tiles
        assert TileRange.from_bbox(grid, -0.1, 0.0, 8.0, 7.9) == TileRange(-1, 0, 1, 0)

    def test_commit_log_is_a_chain_with_filters(self, map_store: TileStore) -> None:
        v, _ = map_store.put(MAP, KEY, tile_bytes(0), if_none_match=True, writer="a")
        for i in range(1, 5):
            v, _ = map_store.put(MAP, KEY, tile_bytes(i), if_match=v.etag, writer="ab"[i % 2])
        map_store.put(MAP, TileKey(5, 5), tile_bytes(9), if_none_match=True, writer="c")
        log = map_store.commits(MAP, tile=KEY)
        assert len(log) == 5 and log[0].base_etag is None
        assert all(later.base_etag == earlier.etag for earlier, later in zip(log, log[1:]))
        assert log[-1].etag == map_store.head(MAP, KEY)
        assert log[-1].sha256 == hashlib.sha256(tile_bytes(4)).hexdigest()
        assert [c.seq for c in log] == sorted(c.seq for c in log)
        assert {c.writer for c in map_store.commits(MAP, writer="b")} == {"b"}
        assert len(map_store.commits(MAP)) == 6
        page = map_store.commits(MAP, limit=2)
        rest = map_store.commits(MAP, after=page[-1].seq)
        assert [c.seq for c in page + rest] == [c.seq for c in map_store.commits(MAP)]
        assert all((c.tx, c.ty, c.map_id) == (KEY.tx, KEY.ty, MAP) for c in log)

    def test_version_history_keeps_the_last_versions_bytes(self, map_store: TileStore) -> None:
        kept = map_store.history_versions
        assert kept >= 1  # quarantine restores from it (server/quarantine.py)
        v, _ = map_store.put(MAP, KEY, tile_bytes(0), if_none_match=True)
        versions = [v]
        for i in range(1, kept + 3):
            v, _ = map_store.put(MAP, KEY, tile_bytes(i), if_match=v.etag)
            versions.append(v)
        for i, old in enumerate(versions):
            got = map_store.version(MAP, KEY, old.etag)
            if i >= len(versions) - 1 - kept:  # the current one and `kept` before it
                assert got is not None and got.data == tile_bytes(i) and got.sha256 == old.sha256
            else:
                assert got is None
        assert map_store.version(MAP, TileKey(9, 9), versions[-1].etag) is None

    # -- observation ids (exactly-once bookkeeping) ---------------------------------------------

    def test_commits_record_the_observations_of_the_write(self, map_store: TileStore) -> None:
        v1, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True, observations="run1:3,1-2,7")
        map_store.put(MAP, KEY, tile_bytes(2), if_match=v1.etag)  # a write naming none
        log = map_store.commits(MAP, tile=KEY)
        assert [c.observations for c in log] == ["run1:1-3,7", None]  # canonical: sorted, merged

    def test_commits_of_one_run(self, map_store: TileStore) -> None:
        v, _ = map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True, observations="r1:1")
        v, _ = map_store.put(MAP, KEY, tile_bytes(2), if_match=v.etag, observations="r10:1")
        map_store.put(MAP, KEY, tile_bytes(3), if_match=v.etag)
        map_store.put(MAP, TileKey(5, 5), tile_bytes(4), if_none_match=True, observations="r1:2")
        assert [c.observations for c in map_store.commits(MAP, run="r1")] == ["r1:1", "r1:2"]
        assert [c.observations for c in map_store.commits(MAP, run="r1", tile=KEY)] == ["r1:1"]
        assert map_store.commits(MAP, run="r") == [] and map_store.commits(MAP, run="R1") == []  # exact

    @pytest.mark.parametrize("bad", ["", "1-3", "run:", "run:3-1", "run:a", "bad run:1", "r:1,,2"])
    def test_malformed_observations_are_refused(self, map_store: TileStore, bad: str) -> None:
        with pytest.raises(InvalidRequest):
            map_store.put(MAP, KEY, tile_bytes(1), if_none_match=True, observations=bad)
        assert map_store.get(MAP, KEY) is None and map_store.commits(MAP) == []

    # -- concurrency ---------------------------------------------------------------------------

    def test_concurrent_read_modify_write_loses_nothing(self, map_store: TileStore) -> None:
        threads, increments = 6, 15
        map_store.put(MAP, KEY, tile_bytes(0), if_none_match=True)
        grid = CONFIG.grid()

        def worker() -> None:
            done = 0
            while done < increments:
                current = map_store.get(MAP, KEY)
                value = decode_tile(current.data, grid) + np.float16(1)
                try:
                    map_store.put(MAP, KEY, encode_tile(value), if_match=current.etag)
                    done += 1
                except PreconditionFailed:
                    pass  # rebase: read again and re-apply

        pool = [threading.Thread(target=worker) for _ in range(threads)]
        for t in pool:
            t.start()
        for t in pool:
            t.join()
        final = decode_tile(map_store.get(MAP, KEY).data, grid)
        assert (final == threads * increments).all()
        log = map_store.commits(MAP, tile=KEY, limit=1000)
        assert len(log) == threads * increments + 1
        assert all(later.base_etag == earlier.etag for earlier, later in zip(log, log[1:]))
