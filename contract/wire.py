"""Tile payloads and the multi-tile batch framing, shared by server and client.

A tile payload is ``C × T × T`` float16, C-order, little-endian: exactly ``C·T·T·2`` bytes.

Batch body (``application/x-nmp-tile-batch``), used for multi-tile reads and writes::

    b"NMPB" | uint32 LE header length N | N bytes of UTF-8 JSON header | payload 0 | payload 1 | ...

The header is ``{"tiles": [ {...item, "length": L}, ... ]}``; payloads follow in the order of the
items, each exactly ``length`` bytes (``length`` 0 for an item without a payload).

Tile delta (the payload of a batch-write item with ``"payload": "delta"``): the cells of a tile that
changed against a base version, with their new values::

    b"NMPD" | uint8 format | 3 zero bytes | uint32 LE n | mask | [scale | offset] | values

``mask`` is ``ceil(T·T/8)`` bytes, one bit per cell in row-major order (cell ``(i, j)`` is bit
``i·T + j``, least significant bit first, as ``np.packbits(bitorder="little")``; padding bits
zero) and ``n`` is the number of set bits.  ``values`` are ``C × n``, channel-major, the cells in
mask order.  Format 1 (``DELTA_F16``): float16 LE, lossless.  Format 2 (``DELTA_U8``): uint8 ``q``
after ``C`` float32 LE ``scale`` and ``C`` float32 LE ``offset`` values; the value is
``float16(offset[c] + q · scale[c])`` computed in float32, so a reader recovers every value within
``scale[c] / 2`` plus float16 rounding.  Applying a delta (:func:`apply_delta`) copies the base
(zeros for the empty prior) and replaces the masked cells: the result is a full tile, and the
sender computes the very same bytes with the same function.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import zstandard

from nmp.contract.geometry import GridSpec

__all__ = [
    "UPLINK_BUDGET_MB_PER_KM",
    "BATCH_MAGIC",
    "DELTA_F16",
    "DELTA_MAGIC",
    "DELTA_U8",
    "TileDelta",
    "apply_delta",
    "changed_cells",
    "decode_delta",
    "encode_delta",
    "WireError",
    "WireTooLarge",
    "compress",
    "MAX_ITEM_HEADER_BYTES",
    "batch_header_limit",
    "decode_batch",
    "decode_tile",
    "decompress",
    "decompress_batch",
    "encode_batch",
    "encode_tile",
]

# What a fleet can afford to send per km driven: the bandwidth benchmark holds the client's default upload
# policy to it, and the resolution table marks the prior resolutions that fit it.
UPLINK_BUDGET_MB_PER_KM = 8.0

BATCH_MAGIC = b"NMPB"
DELTA_MAGIC = b"NMPD"
DELTA_F16, DELTA_U8 = 1, 2
_TILE_DTYPE = np.dtype("<f2")
_DELTA_HEAD = struct.Struct("<4sB3xI")  # magic, format, reserved, n


class WireError(ValueError):
    """A payload or batch body that does not follow the wire format."""


class WireTooLarge(WireError):
    """A compressed body that decodes to more than the allowed size (HTTP 413 rather than 400)."""


_F16_EXPONENT = 0x7C00  # the exponent bits of an IEEE 754 half float


def encode_tile(tile: np.ndarray) -> bytes:
    """``C × T × T`` array → payload bytes (float16 little-endian, C-order)."""
    return np.ascontiguousarray(tile, dtype=_TILE_DTYPE).tobytes()


def decode_tile(data: bytes, grid: GridSpec, *, check_finite: bool = True) -> np.ndarray:
    """Payload bytes → read-only ``C × T × T`` float16 array, validating size and values."""
    if len(data) != grid.tile_nbytes:
        c, t = grid.channels, grid.tile_cells
        raise WireError(f"tile payload must be exactly {grid.tile_nbytes} bytes ({c}×{t}×{t} float16), got {len(data)}")
    tile = np.frombuffer(data, dtype=_TILE_DTYPE).reshape(grid.tile_shape)
    if check_finite:
        # NaN and Inf are the float16s whose exponent bits are all ones: an integer test, ~15x np.isfinite's speed
        # on half floats (every PUT pays it)
        not_finite = (np.frombuffer(data, dtype="<u2") & _F16_EXPONENT) == _F16_EXPONENT
        if not_finite.any():
            raise WireError(f"tile payload contains {int(not_finite.sum())} NaN/Inf values")
    return tile


def encode_batch(items: list[dict[str, Any]], payloads: list[bytes]) -> bytes:
    """Frame ``items`` (JSON-able dicts) and their payloads into one batch body."""
    if len(items) != len(payloads):
        raise ValueError("one payload per item (use b'' for none)")
    header = json.dumps({"tiles": [{**item, "length": len(p)} for item, p in zip(items, payloads)]}).encode()
    return b"".join([BATCH_MAGIC, struct.pack("<I", len(header)), header, *payloads])


# What one batch item's header entry may take (ETags, an idempotency key, 4096 characters of observations).
MAX_ITEM_HEADER_BYTES = 8 * 1024
_BATCH_SHAPE = "{'tiles': [{..., 'length': n}, ...]}"


def batch_header_limit(max_items: int) -> int:
    """The largest batch header (bytes) a batch of at most ``max_items`` items needs."""
    return 64 + max_items * MAX_ITEM_HEADER_BYTES


class _TooManyObjects(Exception):
    pass


def _parse_header(data: bytes, max_items: int | None) -> list[dict[str, Any]]:
    """The items of a batch header; with ``max_items`` the parse stops at the first object past it.

    Every JSON object of the header (each item, and the header itself) is counted as it is built,
    so a header of millions of ``{}`` costs what ``max_items`` of them do, not millions of dicts.
    """
    count = [0]

    def hook(obj: dict[str, Any]) -> dict[str, Any]:
        count[0] += 1
        if count[0] > max_items + 1:  # type: ignore[operator]
            raise _TooManyObjects
        return obj

    try:
        header = json.loads(data, object_hook=hook if max_items is not None else None)
    except _TooManyObjects:
        raise WireError(f"a batch may carry at most {max_items} tiles") from None
    except (ValueError, RecursionError) as exc:  # RecursionError: a header nested thousands deep
        raise WireError(f"batch header is not valid JSON of the form {_BATCH_SHAPE}: {str(exc)[:200]}") from None
    items = header.get("tiles") if isinstance(header, dict) else None
    if not isinstance(items, list) or not all(isinstance(item, dict) for item in items):
        raise WireError(f"batch header must be a JSON object of the form {_BATCH_SHAPE}")
    if max_items is not None and len(items) > max_items:
        raise WireError(f"a batch may carry at most {max_items} tiles, got {len(items)}")
    return items


def _lengths(items: list[dict[str, Any]]) -> list[int]:
    lengths = [item.get("length") for item in items]
    for i, length in enumerate(lengths):
        # Exactly an integer: 1e400 parses as inf, 2.0 or "2" would be silently coerced.
        if type(length) is not int or length < 0:
            raise WireError(f"batch item {i}: 'length' must be a non-negative integer, got {length!r}"[:300])
    return lengths  # type: ignore[return-value]


def _header_length(head: bytes, max_header_bytes: int | None) -> int:
    if len(head) < 8 or head[:4] != BATCH_MAGIC:
        raise WireError("batch body must start with b'NMPB' and a 4-byte header length")
    (n,) = struct.unpack_from("<I", head, 4)
    if max_header_bytes is not None and n > max_header_bytes:
        raise WireError(f"batch header of {n} bytes exceeds the limit of {max_header_bytes} bytes")
    return n


def decode_batch(
    body: bytes, *, max_items: int | None = None, max_header_bytes: int | None = None
) -> tuple[list[dict[str, Any]], list[bytes]]:
    """Inverse of :func:`encode_batch`; raises :class:`WireError` on any framing fault.

    ``max_items`` and ``max_header_bytes`` (a server's budgets) are checked before the header is
    parsed past them: a header over the size is refused unparsed, and parsing stops at the first
    item over the count.
    """
    n = _header_length(body[:8], max_header_bytes)
    if 8 + n > len(body):
        raise WireError(f"batch header length {n} runs past the end of the body")
    items = _parse_header(body[8 : 8 + n], max_items)
    lengths = _lengths(items)
    carried = len(body) - 8 - n
    if sum(lengths) != carried:
        raise WireError(f"batch payloads add up to {sum(lengths)} bytes but the body carries {carried}")
    offset, payloads = 8 + n, []
    for length in lengths:
        payloads.append(body[offset : offset + length])
        offset += length
    return items, payloads


def _read_exact(reader: Any, size: int) -> bytes:
    parts, got = [], 0
    while got < size:
        part = reader.read(size - got)
        if not part:
            break
        parts.append(part)
        got += len(part)
    return parts[0] if len(parts) == 1 else b"".join(parts)


def decompress_batch(
    data: bytes, max_size: int, *, max_items: int | None = None, max_header_bytes: int | None = None
) -> tuple[list[dict[str, Any]], list[bytes]]:
    """:func:`decode_batch` of a zstd-coded body, decoded as a stream within the budgets.

    The 8-byte prefix and the header are decoded first and checked (header size, item count, the
    declared payload lengths against ``max_size``) before a payload byte is decoded; then each
    payload is decoded into its own buffer, so the decoded body is never held twice.  Every
    frame is read (a body of several frames is one stream); :class:`WireTooLarge` past ``max_size``.
    """
    try:
        with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as reader:
            head = _read_exact(reader, 8)
            n = _header_length(head, max_header_bytes)
            if 8 + n > max_size:
                raise WireTooLarge(f"decompressed body exceeds the limit of {max_size} bytes")
            header = _read_exact(reader, n)
            if len(header) < n:
                raise WireError(f"batch header length {n} runs past the end of the body")
            items = _parse_header(header, max_items)
            lengths = _lengths(items)
            if 8 + n + sum(lengths) > max_size:
                raise WireTooLarge(
                    f"decompressed body exceeds the limit of {max_size} bytes: its items declare {sum(lengths)} "
                    "bytes of payloads"
                )
            payloads = []
            for length in lengths:
                payload = _read_exact(reader, length)
                if len(payload) < length:
                    carried = sum(map(len, payloads)) + len(payload)
                    raise WireError(f"batch payloads add up to {sum(lengths)} bytes but the body carries {carried}")
                payloads.append(payload)
            if reader.read(1):
                raise WireError(f"the body carries more than its payloads add up to ({sum(lengths)} bytes)")
    except zstandard.ZstdError as exc:
        raise WireError(f"body is not valid zstd: {exc}") from exc
    return items, payloads


_ZSTD_LEVEL = 3


def compress(data: bytes) -> bytes:
    return zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(data)


def decompress(data: bytes, max_size: int) -> bytes:
    """zstd-decode every frame, refusing output over ``max_size`` bytes (a compressed body must not bypass the limit).

    A stream reader with a bounded read: nothing past ``max_size + 1`` bytes is ever decoded.
    """
    try:
        with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as reader:
            out = _read_exact(reader, max_size + 1)
    except zstandard.ZstdError as exc:
        raise WireError(f"body is not valid zstd: {exc}") from exc
    if len(out) > max_size:
        raise WireTooLarge(f"decompressed body exceeds the limit of {max_size} bytes")
    return out


# -- tile deltas -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TileDelta:
    """Changed cells of one tile: ``mask`` (T × T bool) and their new values (C × n float16)."""

    mask: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        if self.values.shape[1] != int(self.mask.sum()):
            raise ValueError("one column of values per changed cell")


def changed_cells(tile: np.ndarray, base: np.ndarray | None) -> np.ndarray:
    """T × T mask of the cells where ``tile`` differs from ``base`` (None: the empty prior) in any channel."""
    if base is None:
        return (tile != 0).any(axis=0)
    return (tile != base).any(axis=0)


def encode_delta(tile: np.ndarray, mask: np.ndarray, *, quantise: bool = False) -> bytes:
    """The delta that sets the ``mask`` cells to their values in ``tile`` (C × T × T); ``quantise``: 8 bits."""
    mask = np.asarray(mask, dtype=bool)
    values = np.asarray(tile)[:, mask]  # C × n, cells in row-major order
    bits = np.packbits(mask.reshape(-1), bitorder="little").tobytes()
    if not quantise:
        fmt, body = DELTA_F16, [np.ascontiguousarray(values, dtype=_TILE_DTYPE).tobytes()]
    else:
        v = values.astype(np.float32)
        lo = v.min(axis=1) if v.shape[1] else np.zeros(v.shape[0], np.float32)
        hi = v.max(axis=1) if v.shape[1] else lo
        scale = ((hi - lo) / 255.0).astype(np.float32)
        safe = np.where(scale > 0, scale, np.float32(1.0))
        q = np.clip(np.rint((v - lo[:, None]) / safe[:, None]), 0, 255).astype(np.uint8)
        fmt, body = DELTA_U8, [scale.astype("<f4").tobytes(), lo.astype("<f4").tobytes(), q.tobytes()]
    return b"".join([_DELTA_HEAD.pack(DELTA_MAGIC, fmt, values.shape[1]), bits, *body])


def decode_delta(data: bytes, grid: GridSpec) -> TileDelta:
    """Delta bytes → :class:`TileDelta` (values dequantised), validating every field; :class:`WireError` if not."""
    c, t = grid.channels, grid.tile_cells
    if len(data) < _DELTA_HEAD.size or data[:4] != DELTA_MAGIC:
        raise WireError("a tile delta must start with b'NMPD', a format byte, 3 zero bytes and a uint32 cell count")
    magic, fmt, n = _DELTA_HEAD.unpack_from(data)
    if data[5:8] != b"\0\0\0":
        raise WireError("tile delta: the 3 reserved bytes after the format must be zero")
    if fmt not in (DELTA_F16, DELTA_U8):
        raise WireError(f"tile delta: unknown format {fmt} (1: float16 values, 2: uint8 with scale and offset)")
    mask_len = (t * t + 7) // 8
    tables = 8 * c if fmt == DELTA_U8 else 0
    if n > t * t:
        raise WireError(f"tile delta: {n} changed cells, but a tile has {t * t}")
    expected = _DELTA_HEAD.size + mask_len + tables + c * n * (2 if fmt == DELTA_F16 else 1)
    if len(data) != expected:
        raise WireError(
            f"tile delta of {n} cells ({c} channels, {t}×{t} cells, format {fmt}) must be exactly {expected} bytes,"
            f" got {len(data)}"
        )
    pos = _DELTA_HEAD.size
    bits = np.frombuffer(data, np.uint8, mask_len, pos)
    flat = np.unpackbits(bits, bitorder="little")
    if flat[t * t :].any():
        raise WireError("tile delta: the mask's padding bits must be zero")
    mask = flat[: t * t].astype(bool).reshape(t, t)
    if int(mask.sum()) != n:
        raise WireError(f"tile delta: the mask has {int(mask.sum())} cells set but the count says {n}")
    pos += mask_len
    if fmt == DELTA_F16:
        values = np.frombuffer(data, _TILE_DTYPE, c * n, pos).reshape(c, n)
    else:
        scale = np.frombuffer(data, "<f4", c, pos)
        offset = np.frombuffer(data, "<f4", c, pos + 4 * c)
        if not (np.isfinite(scale).all() and np.isfinite(offset).all()) or (scale < 0).any():
            raise WireError("tile delta: scale and offset must be finite, and scale >= 0")
        q = np.frombuffer(data, np.uint8, c * n, pos + tables).reshape(c, n)
        with np.errstate(over="ignore"):
            values = (offset[:, None] + q.astype(np.float32) * scale[:, None]).astype(_TILE_DTYPE)
    if not np.isfinite(values).all():
        raise WireError(f"tile delta contains {int((~np.isfinite(values)).sum())} NaN/Inf values (or float16 overflow)")
    return TileDelta(mask, values)


def apply_delta(base: np.ndarray | None, delta: TileDelta, grid: GridSpec) -> np.ndarray:
    """The full tile (C × T × T float16): ``base`` (None: the empty prior) with the delta's cells replaced."""
    tile = np.zeros(grid.tile_shape, _TILE_DTYPE) if base is None else np.array(base, dtype=_TILE_DTYPE)
    tile[:, delta.mask] = delta.values
    return tile
