"""The upload policy: hold a tile until the car leaves it (or it goes stale), send deltas.

Against the real tile service in-process (``conftest.service``); the background loop runs for real.
"""

from __future__ import annotations

import asyncio

import httpx
import numpy as np

from nmp.client.uploader import FULL_TILES, UploadPolicy
from nmp.contract import wire
from nmp.contract.geometry import Pose, TileKey

from .conftest import TINY_GRID
from .test_vehicle import drain, make_vehicle, stored

INSIDE = (Pose(5.0, 5.0, 0.0), Pose(6.0, 5.0, 0.0))  # footprints inside tile (0, 0)
AWAY = Pose(45.0, 5.0, 0.0)  # inside tile (2, 0)


def written_tiles(outage) -> list[set[TileKey]]:
    """The tiles of every batch write the service received, in order."""
    out = []
    for r in outage.requests:
        if r.url.path.endswith("tiles:write"):
            body = r.content if "content-encoding" not in r.headers else wire.decompress(r.content, 1 << 26)
            items, _ = wire.decode_batch(body)
            out.append({TileKey(i["tx"], i["ty"]) for i in items})
    return out


async def settle() -> None:
    for _ in range(20):  # let the background loop run its flush
        await asyncio.sleep(0.02)


async def test_a_tile_is_held_while_the_car_is_in_it_and_sent_when_it_leaves(service, tiny_model, cameras):
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a", policy=UploadPolicy(max_staleness_s=5.0))
    car.uploader.start()
    for k, pose in enumerate(INSIDE):
        await car.step(cameras, pose, timestamp=0.5 * k)
        await settle()
    assert written_tiles(outage) == [], "the car is still in tile (0, 0): nothing to send yet"
    await car.step(cameras, AWAY, timestamp=1.0)
    await settle()
    assert written_tiles(outage) == [{TileKey(0, 0)}], "left (0, 0): it goes, (2, 0) stays"
    await car.step(cameras, Pose(45.5, 5.0, 0.0), timestamp=6.5)  # (2, 0)'s first change is 5.5 s old
    await settle()
    assert written_tiles(outage)[1:] == [{TileKey(2, 0)}], "stale: sent although the car is still there"
    assert await car.close(drain_timeout_s=5.0)
    assert car.uploader.stats.staleness_s == [1.0, 0.5, 5.5, 0.0] and car.uploader.stats.tiles_committed == 2


async def test_the_full_tile_path_sends_every_dirty_tile_each_interval(service, tiny_model, cameras):
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a", policy=FULL_TILES, flush_interval_s=0.05)
    car.uploader.start()
    await car.step(cameras, INSIDE[0], timestamp=0.0)
    await settle()
    assert written_tiles(outage) == [{TileKey(0, 0)}]
    assert await car.close(drain_timeout_s=5.0)


async def test_a_delta_carries_only_the_changed_cells_and_the_server_holds_what_the_car_holds(
    service, tiny_model, cameras
):
    for quantise in (False, True):
        outage, http = await service()
        car = await make_vehicle(http, tiny_model, "car-a", policy=UploadPolicy(quantise=quantise))
        for k, pose in enumerate(INSIDE):
            await car.step(cameras, pose, timestamp=0.5 * k)
            await drain(car)
        bodies = [wire.decompress(r.content, 1 << 26) for r in outage.requests if r.url.path.endswith("tiles:write")]
        assert len(bodies) == 2
        for body in bodies:
            items, payloads = wire.decode_batch(body)
            assert [i["payload"] for i in items] == ["delta"]
            mask = wire.decode_delta(payloads[0], TINY_GRID).mask
            assert 0 < mask.sum() < mask.size / 4, "a footprint's cells, not the tile"
            assert len(payloads[0]) < TINY_GRID.tile_nbytes / 4
        view = car.cache.get(TileKey(0, 0)).view
        np.testing.assert_array_equal(await stored(car.client, TileKey(0, 0)), view)
        assert car.client.traffic.deltas_written == 2


async def test_a_frame_during_a_quantised_write_sends_only_its_own_cells_next(service, tiny_model, cameras):
    """Committed with a frame pending: the next delta carries that frame's cells, not the last one's rounding."""
    outage, http = await service()
    car = await make_vehicle(http, tiny_model, "car-a", policy=UploadPolicy(quantise=True))
    key = TileKey(0, 0)
    await car.step(cameras, INSIDE[0], timestamp=0.0)
    frames: dict[str, np.ndarray] = {}
    inner = outage.inner

    class FrameDuringWrite(httpx.AsyncBaseTransport):
        async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
            if request.url.path.endswith("tiles:write") and not frames:
                frames["before"] = car.cache.get(key).view.copy()
                await car.step(cameras, INSIDE[1], timestamp=0.5)  # arrives while the write is in flight
                frames["after"] = car.cache.get(key).view.copy()
            return await inner.handle_async_request(request)

    outage.inner = FrameDuringWrite()
    assert await car.uploader.flush_once() and car.cache.get(key).dirty
    assert await car.uploader.flush_once() and not car.cache.get(key).dirty
    last = [r for r in outage.requests if r.url.path.endswith("tiles:write")][-1]
    _, payloads = wire.decode_batch(wire.decompress(last.content, 1 << 26))
    mask = wire.decode_delta(payloads[0], TINY_GRID).mask
    second_frame = wire.changed_cells(frames["after"], frames["before"])
    assert mask.any() and not (mask & ~second_frame).any(), "cells the second frame did not change were resent"
    np.testing.assert_array_equal(await stored(car.client, key), car.cache.get(key).view)
