"""Tile deltas: conditional writes of only the changed cells, committed as full versions.

Through the ASGI app over a real Zarr store (fixtures of ``test_hostile``): batch-write items with
``"payload": "delta"``.  Semantics are the single-tile PUT's: 412 on a stale base, 428 without a
condition, idempotent replays; a malformed delta is a 400 that says what is wrong and changes nothing.
"""

from __future__ import annotations

import struct

import httpx
import numpy as np
import pytest
import zarr

from nmp.contract.api import (
    BatchWriteResponse,
    BatchWriteResult,
    batch_write_path,
    commits_path,
    tile_path,
)
from nmp.contract.wire import DELTA_U8, apply_delta, decode_delta, decode_tile, encode_batch, encode_delta, encode_tile
from nmp.server.storage import ZarrTileStore
from tests.support.store_suite import CONFIG, MAP

from . import test_hostile as hostile
from .test_hostile import BATCH, KEY, OCTETS, created_tile, refused, snapshot

# The hostile-input suite's app over a real Zarr store, and its short drain of refused bodies.
zarr_store, client, short_drain = hostile.zarr_store, hostile.client, hostile.short_drain

GRID = CONFIG.grid()


async def write_delta(client: httpx.AsyncClient, delta: bytes, **condition: str) -> BatchWriteResult:
    """One delta item of a batch write to ``KEY``; its per-tile result."""
    item = {"tx": KEY.tx, "ty": KEY.ty, "payload": "delta", **condition}
    r = await client.post(batch_write_path(MAP), content=encode_batch([item], [delta]), headers=BATCH)
    assert r.status_code == 200, r.text
    return BatchWriteResponse.model_validate_json(r.content).tiles[0]


def changed(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A tile with a block of new values, and the mask of that block."""
    rng = np.random.default_rng(seed)
    tile = np.ones(GRID.tile_shape, np.float16)  # created_tile() stores ones
    mask = np.zeros(GRID.tile_shape[1:], bool)
    mask[2:7, 3:12] = True
    tile[:, mask] = rng.normal(size=(GRID.channels, int(mask.sum()))).astype(np.float16)
    return tile, mask


async def stored(client: httpx.AsyncClient) -> tuple[np.ndarray, str]:
    r = await client.get(tile_path(MAP, KEY), headers={"Accept-Encoding": "identity"})
    assert r.status_code == 200, r.text
    return decode_tile(r.content, GRID), r.headers["ETag"]


@pytest.mark.parametrize("quantise", [False, True])
async def test_a_delta_commits_the_base_with_the_changed_cells(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, quantise: bool
) -> None:
    base = await created_tile(client)
    tile, mask = changed()
    body = encode_delta(tile, mask, quantise=quantise)
    result = await write_delta(client, body, if_match=base)
    assert result.status == 200, result
    got, etag = await stored(client)
    assert etag == result.etag != base
    expected = apply_delta(np.ones(GRID.tile_shape, np.float16), decode_delta(body, GRID), GRID)
    np.testing.assert_array_equal(got, expected)  # what the sender computes is exactly what is stored
    if quantise:  # 8 bits per channel: within half a step of the true value
        step = (tile[:, mask].max(axis=1) - tile[:, mask].min(axis=1)).astype(np.float32) / 255
        err = np.abs(got[:, mask].astype(np.float32) - tile[:, mask].astype(np.float32)).max(axis=1)
        assert (err <= step / 2 + 2e-3).all(), (err, step)
    else:
        np.testing.assert_array_equal(got, tile)
    np.testing.assert_array_equal(got[:, ~mask], 1.0)
    log = (await client.get(commits_path(MAP), params={"tx": KEY.tx, "ty": KEY.ty})).json()["commits"]
    assert [c["base_etag"] for c in log] == [None, base] and log[1]["etag"] == etag
    assert [c["delta_bytes"] for c in log] == [None, len(body)]  # the create was a full tile
    # The stored chunk is the full float16 tile that plain zarr reads.
    array = zarr.open(str(zarr_store.root), mode="r")[f"{MAP}/prior"]
    t, off = array.attrs["nmp"]["tile_cells"], array.attrs["nmp"]["tile_origin_offset"]
    i0, j0 = (KEY.ty + off) * t, (KEY.tx + off) * t
    assert array.dtype == np.float16
    np.testing.assert_array_equal(array[:, i0 : i0 + t, j0 : j0 + t], got)


async def test_a_delta_creates_against_the_empty_prior(client: httpx.AsyncClient) -> None:
    tile, mask = changed()
    tile[:, ~mask] = 0
    result = await write_delta(client, encode_delta(tile, mask), if_none_match="*")
    assert result.status == 201, result
    np.testing.assert_array_equal((await stored(client))[0], tile)


async def test_a_delta_on_a_stale_base_is_412_and_changes_nothing(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore
) -> None:
    base = await created_tile(client)
    tile, mask = changed()
    current = (await write_delta(client, encode_delta(tile, mask), if_match=base)).etag
    before = snapshot(zarr_store)
    stale = await write_delta(client, encode_delta(tile, mask), if_match=base)
    assert stale.status == 412 and stale.etag == current, stale
    never = await write_delta(client, encode_delta(tile, mask), if_match='"99-0123456789abcdef"')
    assert never.status == 412 and never.etag == current, never  # a base the store never had
    exists = await write_delta(client, encode_delta(tile, mask), if_none_match="*")
    assert exists.status == 412, exists  # a create of a tile that exists
    assert snapshot(zarr_store) == before


@pytest.mark.parametrize(
    "condition, status, code",
    [
        ({}, 428, "precondition_required"),
        ({"if_match": "*"}, 400, "invalid_precondition"),
        ({"if_match": '"1-a", "2-b"'}, 400, "invalid_precondition"),
        ({"if_match": 'W/"1-a"'}, 400, "invalid_precondition"),
        ({"if_match": "no quotes"}, 400, "invalid_precondition"),
    ],
)
async def test_a_delta_must_name_one_base(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, condition: dict, status: int, code: str
) -> None:
    await created_tile(client)
    before = snapshot(zarr_store)
    result = await write_delta(client, encode_delta(*changed()), **condition)
    assert result.status == status and result.error and result.error.startswith(code), result
    assert snapshot(zarr_store) == before


async def test_a_delta_retried_with_its_idempotency_key_gets_its_commit(client: httpx.AsyncClient) -> None:
    base = await created_tile(client)
    body = encode_delta(*changed())
    first = await write_delta(client, body, if_match=base, idempotency_key="car-7/1")
    assert first.status == 200, first
    # Another car writes on top; the retry's base is history now, and applies to that, not to the head.
    other = encode_tile(np.full(GRID.tile_shape, 3.0, np.float16))
    r = await client.put(tile_path(MAP, KEY), content=other, headers={"If-Match": first.etag, **OCTETS})
    assert r.status_code == 200, r.text
    again = await write_delta(client, body, if_match=base, idempotency_key="car-7/1")
    assert again.status == 200 and again.etag == first.etag, again
    log = (await client.get(commits_path(MAP), params={"tx": KEY.tx, "ty": KEY.ty})).json()["commits"]
    assert len(log) == 3


async def test_batch_delta_items_and_full_tiles_mix(client: httpx.AsyncClient) -> None:
    base = await created_tile(client)
    tile, mask = changed()
    other = np.full(GRID.tile_shape, 2.0, np.float16)
    items = [
        {"tx": KEY.tx, "ty": KEY.ty, "if_match": base, "payload": "delta", "observations": "r1:3"},
        {"tx": 0, "ty": 0, "if_none_match": "*"},
        {"tx": 1, "ty": 0, "if_match": base, "payload": "delta"},  # another tile's ETag: stale here
    ]
    body = encode_batch(items, [encode_delta(tile, mask), encode_tile(other), encode_delta(tile, mask)])
    r = await client.post(batch_write_path(MAP), content=body, headers=BATCH)
    assert r.status_code == 200, r.text
    assert [t.status for t in BatchWriteResponse.model_validate_json(r.content).tiles] == [200, 201, 412]
    np.testing.assert_array_equal((await stored(client))[0], tile)
    log = (await client.get(commits_path(MAP), params={"tx": KEY.tx, "ty": KEY.ty})).json()["commits"]
    assert log[-1]["observations"] == "r1:3"


def _hostile_deltas() -> dict[str, bytes]:
    tile, mask = changed()
    good = encode_delta(tile, mask)
    u8 = encode_delta(tile, mask, quantise=True)
    n = int(mask.sum())
    head = 12
    mask_len = (GRID.tile_cells**2 + 7) // 8
    c = GRID.channels
    nan_scale = bytearray(u8)
    nan_scale[head + mask_len : head + mask_len + 4] = struct.pack("<f", float("nan"))
    neg_scale = bytearray(u8)
    neg_scale[head + mask_len : head + mask_len + 4] = struct.pack("<f", -1.0)
    huge = bytearray(u8)  # offset 1e30: every value overflows float16
    huge[head + mask_len + 4 * c : head + mask_len + 8 * c] = struct.pack(f"<{c}f", *([1e30] * c))
    nan_value = bytearray(good)
    nan_value[head + mask_len : head + mask_len + 2] = np.float16(np.nan).tobytes()
    wrong_count = bytearray(good)
    wrong_count[8:12] = struct.pack("<I", n - 1)
    flipped = bytearray(good)  # one more mask bit than the count (and than the values)
    flipped[head] ^= 1 if not (flipped[head] & 1) else 2
    reserved = bytearray(good)
    reserved[6] = 1
    too_many = bytearray(good)
    too_many[8:12] = struct.pack("<I", 2**32 - 1)
    return {
        "empty": b"",
        "bad magic": b"XXXX" + good[4:],
        "unknown format": good[:4] + bytes([7]) + good[5:],
        "reserved bytes": bytes(reserved),
        "truncated": good[:-1],
        "trailing bytes": good + b"\0",
        "count says fewer": bytes(wrong_count),
        "mask has another bit": bytes(flipped),
        "count past the tile": bytes(too_many),
        "NaN value": bytes(nan_value),
        "NaN scale": bytes(nan_scale),
        "negative scale": bytes(neg_scale),
        "float16 overflow": bytes(huge),
        "a full tile": encode_tile(tile),
        "u8 format byte on f16 values": good[:4] + bytes([DELTA_U8]) + good[5:],
    }


HOSTILE = _hostile_deltas()


@pytest.mark.parametrize("name", list(HOSTILE))
async def test_a_malformed_delta_is_400_and_changes_nothing(
    client: httpx.AsyncClient, zarr_store: ZarrTileStore, name: str
) -> None:
    base = await created_tile(client)
    before = snapshot(zarr_store)
    result = await write_delta(client, HOSTILE[name], if_match=base)
    assert result.status == 400 and result.error and result.error.startswith("invalid_tile"), result
    assert "delta" in result.error
    assert snapshot(zarr_store) == before


async def test_an_unknown_payload_kind_fails_the_batch(client: httpx.AsyncClient, zarr_store: ZarrTileStore) -> None:
    base = await created_tile(client)
    before = snapshot(zarr_store)
    item = {"tx": KEY.tx, "ty": KEY.ty, "if_match": base, "payload": "patch"}
    r = await client.post(
        batch_write_path(MAP), content=encode_batch([item], [encode_delta(*changed())]), headers=BATCH
    )
    refused(r, 400, "invalid_batch")
    assert snapshot(zarr_store) == before
