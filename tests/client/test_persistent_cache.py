"""The tile cache kept on disk between drives: a second drive revalidates (304s) instead of downloading.

Against the real tile service in-process (conftest ``service``); the hostile-file and other-grid
cases work on the files alone.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np
import pytest

from nmp.client.cache import CachedTile, TileCache, encode_tile_file, tile_file_name
from nmp.client.tiles import TileClient, TileWrite
from nmp.client.vehicle import Vehicle
from nmp.contract.geometry import GridSpec, Pose, TileKey, read_prior

from .conftest import TINY_GRID, tile_client
from .test_vehicle import stored

A, B = TileKey(0, 0), TileKey(1, 0)
DRIVE = [(Pose(5.0, 5.0, 0.0), 0.0), (Pose(25.0, 5.0, 0.0), 10.0)]  # footprint in A, then in B (2 m/s)


async def drive(http, model, cameras, writer: str, cache_dir: Path | None, poses=DRIVE) -> Vehicle:
    """One whole drive: start (loads the disk cache), the frames, close (drains, then saves)."""
    car = Vehicle(model, tile_client(http, writer), cache_dir=cache_dir)
    await car.start()
    for pose, t in poses:
        await car.step(cameras, pose, timestamp=t)
    assert await car.close(drain_timeout_s=10.0)
    return car


async def seed(http, keys=(A, B)) -> None:
    """Dense random tiles on the server: a download of one costs about its whole size even zstd-coded."""
    surveyor = tile_client(http, "surveyor")
    await surveyor.ensure_map()
    rng = np.random.default_rng(0)
    tiles = [TileWrite(k, (0.1 * rng.standard_normal(TINY_GRID.tile_shape)).astype(np.float16), None) for k in keys]
    assert all(r.status == 201 for r in (await surveyor.write(tiles)).values())


def read_down(client: TileClient) -> int:
    kind = client.traffic.by_kind.get("read")
    return 0 if kind is None else kind.down


async def test_a_second_drive_with_the_cache_dir_costs_304s_not_tile_bytes(service, tiny_model, cameras, tmp_path):
    _, http = await service()
    await seed(http)
    cache_dir = tmp_path / "cache"
    first = await drive(http, tiny_model, cameras, "car-a", cache_dir)
    assert first.client.traffic.tiles_read == 2 and first.cache.disk_saved == 2
    folder = first.cache.folder(cache_dir)
    assert sorted(p.name for p in folder.iterdir()) == sorted(map(tile_file_name, (A, B)))

    # Nobody changes A or B in between (car-a's own commits are what it saved).
    second = await drive(http, tiny_model, cameras, "car-a", cache_dir)
    traffic = second.client.traffic
    assert second.cache.disk_loaded == 2
    assert traffic.tiles_not_modified == 2, "every held tile is revalidated (If-None-Match), not trusted blindly"
    assert traffic.tiles_read == 0, "no tile came with bytes"
    assert read_down(second.client) < TINY_GRID.tile_nbytes // 4  # item headers only
    # The control: the same drive without the disk cache downloads both tiles again.
    cold = await drive(http, tiny_model, cameras, "car-c", None)
    assert cold.client.traffic.tiles_read == 2 and cold.client.traffic.tiles_not_modified == 0
    assert read_down(cold.client) > TINY_GRID.tile_nbytes  # the dense seeds hardly compress
    assert second.cache.disk_saved == 2 and len(list(folder.iterdir())) == 2


async def test_a_tile_another_writer_changed_comes_back_200_with_the_new_bytes(service, tiny_model, cameras, tmp_path):
    _, http = await service()
    await seed(http)
    cache_dir = tmp_path / "cache"
    await drive(http, tiny_model, cameras, "car-a", cache_dir)
    held = (await stored(tile_client(http, "reader"), A)).copy()
    await drive(http, tiny_model, cameras, "car-b", None, poses=[(Pose(5.0, 12.0, 0.0), 0.0)])  # changes A only
    now = await stored(tile_client(http, "reader"), A)
    assert not np.array_equal(now, held), "car-b's commit changed tile A on the server"

    car = Vehicle(tiny_model, tile_client(http, "car-a"), cache_dir=cache_dir)
    await car.start()
    assert car.cache.disk_loaded == 2 and np.array_equal(car.cache.get(A).view.astype(np.float32), held)
    pose = DRIVE[0][0]
    result = await car.step(cameras, pose, timestamp=0.0)
    assert car.client.traffic.tiles_read == 1 and car.client.traffic.tiles_not_modified == 0  # B not needed yet
    # The prior is the server's version of A as car-b left it, never the one on disk.
    server_tiles = {k: await stored(car.client, k) for k in result.tiles}
    np.testing.assert_array_equal(result.prior, read_prior(server_tiles, pose, car.bev, car.grid))
    assert car.cache.get(A).etag == (await car.client.commits(A))[-1].etag
    await car.step(cameras, DRIVE[1][0], timestamp=DRIVE[1][1])
    assert car.client.traffic.tiles_not_modified == 1  # B: nobody changed it
    assert await car.close(drain_timeout_s=10.0)


def offline_cache(grid: GridSpec = TINY_GRID, model_id: str | None = None, **kw) -> TileCache:
    """A cache whose client only names the layer: loading and saving never touch the network."""
    return TileCache(TileClient(None, "test-map", grid, model_id=model_id), **kw)  # type: ignore[arg-type]


def tile(value: float, grid: GridSpec = TINY_GRID) -> np.ndarray:
    return np.full(grid.tile_shape, value, np.float16)


def write_files(folder: Path, files: dict[str, bytes]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)


def test_corrupt_truncated_and_wrong_shape_files_are_skipped_and_removed(tmp_path, caplog):
    cache = offline_cache()
    folder = cache.folder(tmp_path)
    good = encode_tile_file(A, '"1-a"', tile(1))
    keys = [TileKey(i, 5) for i in range(8)]
    nan = tile(1)
    nan[0, 0, 0] = np.nan
    other_grid = GridSpec(0.3, 32, 8)
    flipped = bytearray(encode_tile_file(keys[5], '"1-f"', tile(1)))
    flipped[-1] ^= 0x01
    hostile = {
        tile_file_name(keys[0]): encode_tile_file(keys[0], '"1-t"', tile(1))[:-100],  # truncated
        tile_file_name(keys[1]): encode_tile_file(keys[1], '"1-w"', tile(1, other_grid)),  # wrong size
        tile_file_name(keys[2]): encode_tile_file(keys[2], '"1-n"', nan),  # non-finite, digest intact
        tile_file_name(keys[3]): b"NMPC" + struct.pack("<I", 9) + b"{not json" + bytes(TINY_GRID.tile_nbytes),
        tile_file_name(keys[4]): b"\x89PNG....",  # not ours at all
        tile_file_name(keys[5]): bytes(flipped),  # one bit flipped in the payload
        tile_file_name(keys[6]): good,  # another tile's file under this name
        tile_file_name(keys[7]): b"NMPC" + struct.pack("<I", 2**31) + b"{}",  # a header longer than the file
    }
    write_files(folder, {tile_file_name(A): good, **hostile, f".{tile_file_name(B)}.123.tmp": good[:50]})
    with caplog.at_level(logging.WARNING, logger="nmp.client.cache"):
        assert cache.load(tmp_path) == 1
    assert list(cache.tiles) == [A] and not cache.get(A).confirmed and (cache.get(A).view == 1).all()
    assert cache.disk_rejected == len(hostile)
    assert sorted(p.name for p in folder.iterdir()) == [tile_file_name(A)], "bad files and half writes are removed"
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == len(hostile)  # one each
    assert all(any(name in r.getMessage() for r in warnings) for name in hostile)


def test_a_different_grid_or_model_never_reads_another_layers_files(tmp_path):
    ours = offline_cache()
    write_files(ours.folder(tmp_path), {tile_file_name(k): encode_tile_file(k, '"1-a"', tile(1)) for k in (A, B)})
    before = sorted(p.name for p in ours.folder(tmp_path).iterdir())
    # Same tile shape and bytes, other meaning: a size check alone would take these files as priors.
    for other in (offline_cache(GridSpec(0.25, 64, 8)), offline_cache(model_id="nmp-other")):
        assert other.folder(tmp_path) != ours.folder(tmp_path)
        assert other.load(tmp_path) == 0 and other.tiles == {} and other.disk_rejected == 0
        other.save(tmp_path)  # nothing held: its own folder is emptied, ours is untouched
    assert sorted(p.name for p in ours.folder(tmp_path).iterdir()) == before
    assert ours.load(tmp_path) == 2


def test_save_keeps_only_clean_server_tiles_and_load_respects_the_memory_bound(tmp_path):
    cache = offline_cache()
    keys = [TileKey(i, 0) for i in range(5)]
    for i, k in enumerate(keys):  # as fetched, oldest first
        cache.tiles[k] = CachedTile(k, base=tile(i), etag=f'"1-{i}"', confirmed=True)
    cache.add_observation(1, {keys[4]: tile(9).astype(np.float32)})  # dirty: not the server's bytes
    cache.tiles[TileKey(9, 9)] = CachedTile(TileKey(9, 9), confirmed=True)  # the empty prior: no ETag to keep
    assert cache.save(tmp_path) == 4
    names = {p.name for p in cache.folder(tmp_path).iterdir()}
    assert names == {tile_file_name(k) for k in keys[:4]}

    small = offline_cache(capacity=2)
    assert small.load(tmp_path) == 2
    assert list(small.tiles) == keys[2:4], "the most recently used, in LRU order"
    assert all(not t.confirmed and t.etag == f'"1-{i + 2}"' for i, t in enumerate(small.tiles.values()))


@pytest.mark.parametrize("missing", ["folder", "root"])
def test_loading_from_nothing_is_an_empty_cache(tmp_path, missing):
    root = tmp_path / "nowhere" if missing == "root" else tmp_path
    assert offline_cache().load(root) == 0
