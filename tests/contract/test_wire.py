import numpy as np
import pytest

from nmp.contract.geometry import GridSpec
from nmp.contract.wire import (
    WireError,
    apply_delta,
    changed_cells,
    compress,
    decode_batch,
    decode_delta,
    decode_tile,
    decompress,
    encode_batch,
    encode_delta,
    encode_tile,
)

GRID = GridSpec(0.3, 8, 3)


def test_tile_roundtrip_is_little_endian_float16():
    tile = np.arange(3 * 8 * 8, dtype=np.float32).reshape(3, 8, 8) / 7
    data = encode_tile(tile)
    assert len(data) == GRID.tile_nbytes == 3 * 8 * 8 * 2
    assert data[:2] == np.float16(tile[0, 0, 0]).astype("<f2").tobytes()
    np.testing.assert_array_equal(decode_tile(data, GRID), tile.astype(np.float16))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_payload_is_rejected(bad):
    tile = np.zeros((3, 8, 8), np.float16)
    tile[1, 2, 3] = bad
    with pytest.raises(WireError, match="NaN/Inf"):
        decode_tile(encode_tile(tile), GRID)


def test_wrong_size_is_rejected_with_the_expected_size():
    with pytest.raises(WireError, match="exactly 384 bytes"):
        decode_tile(b"\0" * 10, GRID)


def test_batch_roundtrip_and_framing_errors():
    items = [{"tx": 1, "ty": -2}, {"tx": 0, "ty": 0}]
    body = encode_batch(items, [b"abc", b""])
    got, payloads = decode_batch(body)
    assert [(i["tx"], i["ty"], i["length"]) for i in got] == [(1, -2, 3), (0, 0, 0)]
    assert payloads == [b"abc", b""]
    with pytest.raises(WireError, match="NMPB"):
        decode_batch(b"XXXX" + body[4:])
    with pytest.raises(WireError, match="add up"):
        decode_batch(body + b"extra")
    with pytest.raises(WireError):
        decode_batch(body[:9])


def test_zstd_roundtrip_and_bomb_limit():
    data = bytes(100_000)
    assert decompress(compress(data), max_size=100_000) == data
    with pytest.raises(WireError, match="exceeds"):
        decompress(compress(data), max_size=1000)
    with pytest.raises(WireError, match="zstd"):
        decompress(b"not zstd", max_size=10)


ODD = GridSpec(0.3, 6, 3)  # 36 cells: the mask's last byte has 4 padding bits


@pytest.mark.parametrize("quantise", [False, True])
def test_delta_roundtrip_sets_only_the_changed_cells(quantise):
    rng = np.random.default_rng(1)
    base = rng.normal(size=ODD.tile_shape).astype(np.float16)
    tile = base.copy()
    tile[:, 1:3, 2:6] = rng.normal(size=(3, 2, 4))
    mask = changed_cells(tile, base)
    assert mask.sum() == 8 and not changed_cells(tile, tile).any()
    data = encode_delta(tile, mask, quantise=quantise)
    assert len(data) == 12 + 5 + (24 if quantise else 0) + 3 * 8 * (1 if quantise else 2)
    out = apply_delta(base, decode_delta(data, ODD), ODD)
    np.testing.assert_array_equal(out[:, ~mask], base[:, ~mask])
    v = tile[:, mask].astype(np.float32)
    bound = (v.max(axis=1) - v.min(axis=1)) / 255 / 2 + np.abs(v).max(axis=1) * 2**-11 if quantise else 0
    assert (np.abs(out[:, mask].astype(np.float32) - v).max(axis=1) <= bound + 1e-7).all()
    empty = apply_delta(None, decode_delta(encode_delta(tile, mask), ODD), ODD)
    assert not empty[:, ~mask].any()


def test_delta_padding_bits_must_be_zero():
    tile = np.ones(ODD.tile_shape, np.float16)
    data = bytearray(encode_delta(tile, np.ones((6, 6), bool)))
    data[12 + 4] |= 0x80  # bit 39: past the 36 cells
    with pytest.raises(WireError, match="padding"):
        decode_delta(bytes(data), ODD)
