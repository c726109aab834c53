"""Tile payloads and the multi-tile batch framing, shared by server and client.

A tile payload is ``C × T × T`` float16, C-order, little-endian: exactly ``C·T·T·2`` bytes.

Batch body (``application/x-nmp-tile-batch``), used for multi-tile reads and writes::

    b"NMPB" | uint32 LE header length N | N bytes of UTF-8 JSON header | payload 0 | payload 1 | ...

The header is ``{"tiles": [ {...item, "length": L}, ... ]}``; payloads follow in the order of the
items, each exactly ``length`` bytes (``length`` 0 for an item without a payload).
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
import zstandard

from contract.geometry import GridSpec

__all__ = [
    "BATCH_MAGIC",
    "WireError",
    "WireTooLarge",
    "compress",
    "decode_batch",
    "decode_tile",
    "decompress",
    "encode_batch",
    "encode_tile",
]

BATCH_MAGIC = b"NMPB"
_TILE_DTYPE = np.dtype("<f2")


class WireError(ValueError):
    """A payload or batch body that does not follow the wire format."""


class WireTooLarge(WireError):
    """A compressed body that decodes to more than the allowed size (HTTP 413 rather than 400)."""


def encode_tile(tile: np.ndarray) -> bytes:
    """``C × T × T`` array → payload bytes (float16 little-endian, C-order)."""
    return np.ascontiguousarray(tile, dtype=_TILE_DTYPE).tobytes()


def decode_tile(data: bytes, grid: GridSpec, *, check_finite: bool = True) -> np.ndarray:
    """Payload bytes → read-only ``C × T × T`` float16 array, validating size and values."""
    if len(data) != grid.tile_nbytes:
        c, t = grid.channels, grid.tile_cells
        raise WireError(f"tile payload must be exactly {grid.tile_nbytes} bytes ({c}×{t}×{t} float16), got {len(data)}")
    tile = np.frombuffer(data, dtype=_TILE_DTYPE).reshape(grid.tile_shape)
    if check_finite and not np.isfinite(tile).all():
        bad = int((~np.isfinite(tile)).sum())
        raise WireError(f"tile payload contains {bad} NaN/Inf values")
    return tile


def encode_batch(items: list[dict[str, Any]], payloads: list[bytes]) -> bytes:
    """Frame ``items`` (JSON-able dicts) and their payloads into one batch body."""
    if len(items) != len(payloads):
        raise ValueError("one payload per item (use b'' for none)")
    header = json.dumps({"tiles": [{**item, "length": len(p)} for item, p in zip(items, payloads)]}).encode()
    return b"".join([BATCH_MAGIC, struct.pack("<I", len(header)), header, *payloads])


def decode_batch(body: bytes) -> tuple[list[dict[str, Any]], list[bytes]]:
    """Inverse of :func:`encode_batch`; raises :class:`WireError` on any framing fault."""
    if len(body) < 8 or body[:4] != BATCH_MAGIC:
        raise WireError("batch body must start with b'NMPB' and a 4-byte header length")
    (n,) = struct.unpack_from("<I", body, 4)
    if 8 + n > len(body):
        raise WireError(f"batch header length {n} runs past the end of the body")
    shape = "{'tiles': [{..., 'length': n}, ...]}"
    try:
        header = json.loads(body[8 : 8 + n])
    except (ValueError, RecursionError) as exc:  # RecursionError: a header nested thousands deep
        raise WireError(f"batch header is not valid JSON of the form {shape}: {str(exc)[:200]}") from None
    items = header.get("tiles") if isinstance(header, dict) else None
    if not isinstance(items, list) or not all(isinstance(item, dict) for item in items):
        raise WireError(f"batch header must be a JSON object of the form {shape}")
    lengths = [item.get("length") for item in items]
    for i, length in enumerate(lengths):
        # Exactly an integer: 1e400 parses as inf, 2.0 or "2" would be silently coerced.
        if type(length) is not int or length < 0:
            raise WireError(f"batch item {i}: 'length' must be a non-negative integer, got {length!r}"[:300])
    carried = len(body) - 8 - n
    if sum(lengths) != carried:
        raise WireError(f"batch payloads add up to {sum(lengths)} bytes but the body carries {carried}")
    offset, payloads = 8 + n, []
    for length in lengths:
        payloads.append(body[offset : offset + length])
        offset += length
    return items, payloads


_ZSTD_LEVEL = 3


def compress(data: bytes) -> bytes:
    return zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(data)


def decompress(data: bytes, max_size: int) -> bytes:
    """zstd-decode, refusing output over ``max_size`` bytes (a compressed body must not bypass the size limit)."""
    try:
        with zstandard.ZstdDecompressor().stream_reader(data) as reader:
            out = reader.read(max_size + 1)
    except zstandard.ZstdError as exc:
        raise WireError(f"body is not valid zstd: {exc}") from exc
    if len(out) > max_size:
        raise WireTooLarge(f"decompressed body exceeds the limit of {max_size} bytes")
    return out
