import numpy as np
import pytest

from contract.geometry import GridSpec
from contract.wire import WireError, compress, decode_batch, decode_tile, decompress, encode_batch, encode_tile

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
