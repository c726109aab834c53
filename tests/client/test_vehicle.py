"""The vehicle loop with its cache and uploader against the real tile service, in-process.

Covers coalescing, rebase-not-resend (acceptance A4), offline tolerance, prefetch, idempotent
retries and the memory bound of the upload queue.
"""

from __future__ import annotations

import numpy as np

from nmp.client.tiles import TileClient
from nmp.client.vehicle import Vehicle
from nmp.contract import wire
from nmp.contract.geometry import Pose, TileKey, footprint_tiles

from .conftest import TINY_GRID, tile_client


async def make_vehicle(http, model, writer: str, **uploader_options) -> Vehicle:
    vehicle = Vehicle(model, tile_client(http, writer), uploader_options=uploader_options or None)
    await vehicle.client.ensure_map()  # the uploader is flushed by hand in these tests
    return vehicle


async def stored(client: TileClient, key: TileKey) -> np.ndarray | None:
    got = await client.get_bytes(key)
    return None if got is None else wire.decode_tile(got[0], TINY_GRID).astype(np.float32)


async def drain(vehicle: Vehicle) -> None:
    for _ in range(10):
        if not vehicle.cache.dirty_tiles():
            return
        assert await vehicle.uploader.flush_once()
    raise AssertionError("uploads did not drain")


async def test_several_frames_to_one_tile_coalesce_into_one_write(service, tiny_model, cameras):
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a")
    for k in range(3):
        await car.step(cameras, Pose(5.0 + 0.5 * k, 5.0, 0.1), timestamp=0.5 * k)
    writes_before = sum(r.url.path.endswith("tiles:write") for r in outage.requests)
    await drain(car)
    writes = sum(r.url.path.endswith("tiles:write") for r in outage.requests) - writes_before
    assert writes == 1 and car.uploader.stats.tiles_committed == 1  # three frames, one PUT of tile (0, 0)
    assert car.uploader.observations == {}, "committed observations must be released"
    tile = await stored(car.client, TileKey(0, 0))
    np.testing.assert_allclose(tile, car.cache.get(TileKey(0, 0)).view, atol=0)


async def test_conflict_rebases_and_keeps_both_vehicles_parts(service, tiny_model, cameras):
    """A4: disjoint footprints in one tile, uploads forced to conflict: both parts survive, each as if alone."""
    pose_a, pose_b = Pose(2.0, 3.0, 0.3), Pose(4.0, 14.0, -0.3)  # footprints inside tile (0, 0), 7 m apart
    key = TileKey(0, 0)

    async def alone(pose: Pose, writer: str) -> np.ndarray:
        _, http = await service()
        car = await make_vehicle(http, tiny_model, writer)
        await car.step(cameras, pose, timestamp=0.0)
        await drain(car)
        return await stored(car.client, key)

    only_a, only_b = await alone(pose_a, "car-a"), await alone(pose_b, "car-b")
    part_a, part_b = (only_a != 0).any(axis=0), (only_b != 0).any(axis=0)
    assert part_a.any() and part_b.any() and not (part_a & part_b).any()

    _, http = await service()
    car_a, car_b = await make_vehicle(http, tiny_model, "car-a"), await make_vehicle(http, tiny_model, "car-b")
    await car_a.step(cameras, pose_a, timestamp=0.0)
    await car_b.step(cameras, pose_b, timestamp=0.0)  # both built on the empty tile
    await drain(car_a)
    await drain(car_b)  # 412 → fetch A's version → re-apply B's observation → commit
    assert car_b.uploader.stats.conflicts == 1 and car_b.uploader.stats.rebases == 1
    assert car_a.uploader.stats.conflicts == 0

    final = await stored(car_a.client, key)
    np.testing.assert_allclose(final[:, part_a], only_a[:, part_a], atol=2e-3)
    np.testing.assert_allclose(final[:, part_b], only_b[:, part_b], atol=2e-3)
    assert not final[:, ~(part_a | part_b)].any()
    log = await car_a.client.commits(key)
    assert [c.writer for c in log] == ["car-a", "car-b"] and log[1].base_etag == log[0].etag


async def test_offline_frames_go_on_and_uploads_flush_when_the_service_returns(service, tiny_model, cameras):
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a")
    outage.down = True
    for k in range(3):
        result = await car.step(cameras, Pose(40.0 + 2 * k, 5.0, 0.0), timestamp=0.5 * k)
        assert np.isfinite(result.probabilities).all()
    assert car.cache.offline_misses > 0
    assert not await car.uploader.flush_once() and car.uploader.stats.offline_errors == 1
    assert car.uploader.pending_tiles > 0  # nothing was thrown away
    outage.down = False
    await drain(car)
    assert car.uploader.stats.committed_after_outage > 0 and car.uploader.pending_tiles == 0
    assert await stored(car.client, TileKey(2, 0)) is not None


async def test_prefetch_fetches_the_tiles_ahead(service, tiny_model, cameras):
    _, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a")
    await car.step(cameras, Pose(3.0, 5.0, 0.0), timestamp=0.0)
    await car.step(cameras, Pose(4.0, 5.0, 0.0), timestamp=0.2)  # 5 m/s east: footprint at x = 20–23 m in 2 s
    await car.cache.drain_prefetch()
    assert TileKey(1, 0) not in footprint_tiles(Pose(4.0, 5.0, 0.0), car.bev, car.grid)
    ahead = car.cache.get(TileKey(1, 0))
    assert ahead is not None and ahead.confirmed and not ahead.dirty


async def test_a_lost_response_is_retried_idempotently_not_as_a_conflict(service, tiny_model, cameras):
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a")
    await car.step(cameras, Pose(5.0, 5.0, 0.0), timestamp=0.0)
    outage.lose_responses = 1  # the server commits, the reply never arrives
    assert not await car.uploader.flush_once()
    await drain(car)
    assert car.uploader.stats.conflicts == 0 and car.uploader.stats.rebases == 0
    assert len(await car.client.commits(TileKey(0, 0))) == 1


async def test_upload_queue_is_bounded_while_offline(service, tiny_model, cameras):
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a", max_pending=2)
    outage.down = True
    for k in range(5):
        await car.step(cameras, Pose(5.0 + k, 5.0, 0.0), timestamp=0.5 * k)
    assert len(car.uploader.observations) == 2 and car.uploader.stats.squashed == 3
    outage.down = False
    await drain(car)
    np.testing.assert_array_equal(await stored(car.client, TileKey(0, 0)), car.cache.get(TileKey(0, 0)).view)
    # The squashed frames are in the tile's bytes, so the commit names them too (exactly once).
    log = await car.client.commits(TileKey(0, 0))
    assert [c.observations for c in log] == [f"{car.uploader.run}:1-5"]


async def test_a_vehicle_started_while_the_service_is_down_creates_the_map_later(service, tiny_model, cameras):
    outage, http = await service()
    outage.down = True
    car = Vehicle(tiny_model, tile_client(http, "car-a"))
    await car.start()  # no exception: the car drives offline
    await car.step(cameras, Pose(5.0, 5.0, 0.0), timestamp=0.0)
    outage.down = False
    assert await car.close(drain_timeout_s=10.0)
    assert car.uploader.stats.tiles_committed == 1
    assert (await car.client.map_info()).tiles == 1
