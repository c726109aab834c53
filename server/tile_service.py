"""What the tile routes do, below HTTP: conditional reads, metered writes, the two batch requests.

Everything here blocks (store calls, zstd); routes run it in a worker thread.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from pydantic import ValidationError

from nmp.contract.api import (
    BatchReadItem,
    BatchReadRequest,
    BatchWriteItem,
    BatchWriteResponse,
    BatchWriteResult,
    MapConfig,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import WireError, batch_header_limit, decode_batch
from nmp.server.conditional import Preconditions, coded_etag
from nmp.server.delta import materialise
from nmp.server.errors import (
    InsufficientStorage,
    InvalidBatch,
    InvalidRequest,
    NmpServerError,
    OutcomeUnknown,
    PreconditionFailed,
    StorageUnavailable,
    TileNotFound,
    TileOutOfRange,
    Unauthorized,
    UnprocessableRequest,
)
from nmp.server.httpio import check_identifier
from nmp.server.metrics import Metrics
from nmp.server.settings import ServerSettings
from nmp.server.storage import TileStore, TileVersion
from nmp.server.storage.base import WriteAuthority, check_tile_key

# Room for a one-tile batch header (item JSON, magic, length) beside the payload.
_BATCH_HEADER_ROOM = 4096


def check_tiles_fit(config: MapConfig, settings: ServerSettings) -> None:
    """422 for a map whose every tile write would be a 413, or whose tile is over ``max_tile_bytes``."""
    nbytes = config.grid().tile_nbytes
    limit = min(settings.max_body_bytes, settings.batch_body_limit - _BATCH_HEADER_ROOM, settings.max_tile_bytes)
    if nbytes > limit:
        c, t = config.channels, config.tile_cells
        raise UnprocessableRequest(
            f"a tile of this map would be {nbytes} bytes ({c}×{t}×{t} float16), more than the server accepts in one "
            f"write ({limit} bytes): use fewer channels or smaller tiles"
        )


@dataclass(frozen=True)
class TileRead:
    """The outcome of a conditional GET/HEAD: 200 with ``body``, or 304."""

    status: int
    etag: str  # of the selected representation (content coding included)
    coding: str | None
    body: bytes = field(default=b"", repr=False)


def read_from_metadata(
    store: TileStore,
    map_id: str,
    key: TileKey,
    *,
    if_match: str | None,
    if_none_match: str | None,
    zstd: bool,
) -> TileRead | None:
    """The outcome of a read decided from the head row and what the store holds in memory; no disk read.

    304 (or a raised 404/412) from the head's ETag alone, a 200 when the store keeps that version
    decoded; None when the bytes must be read (:func:`read_tile`, in a worker thread).
    """
    conditions = Preconditions.parse(if_match, if_none_match)
    coding = "zstd" if zstd else None
    current = store.head(map_id, key)
    if (early := _conditional_read(conditions, current, coding, map_id, key)) is not None:
        return early
    assert current is not None
    cached = store.read_cached(map_id, key, current, zstd=zstd)
    return None if cached is None else TileRead(200, coded_etag(cached.etag, coding), coding, cached.data)


def read_tile(
    store: TileStore,
    map_id: str,
    key: TileKey,
    *,
    if_match: str | None,
    if_none_match: str | None,
    zstd: bool,
) -> TileRead:
    """Preconditions are decided on the head's ETag (metadata) before any chunk is read: a 304 reads none.

    The bytes are the store's own representation (for zstd, the stored chunk as it is); if the tile
    moved between the check and the read, the conditions are decided again on what was read.
    """
    conditions = {"if_match": if_match, "if_none_match": if_none_match, "zstd": zstd}
    if (known := read_from_metadata(store, map_id, key, **conditions)) is not None:
        return known
    coding = "zstd" if zstd else None
    version = store.read(map_id, key, zstd=zstd)
    again = Preconditions.parse(if_match, if_none_match)
    if (late := _conditional_read(again, version and version.etag, coding, map_id, key)) is not None:
        return late
    assert version is not None
    return TileRead(200, coded_etag(version.etag, coding), coding, version.data)


def _conditional_read(
    conditions: Preconditions, current: str | None, coding: str | None, map_id: str, key: TileKey
) -> TileRead | None:
    """404/412 (raised) or 304 for a read of version ``current``; None: send it (200)."""
    if current is None:
        if conditions.check_read(None) == 412:
            raise PreconditionFailed(None)
        raise TileNotFound(f"tile {key} of map {map_id!r} was never written: it is the empty prior (all zeros)")
    outcome = conditions.check_read(current)
    if outcome == 412:
        raise PreconditionFailed(coded_etag(current, coding))
    if outcome == 304:
        return TileRead(304, coded_etag(current, coding), coding)
    return None


def write_tile(
    store: TileStore,
    metrics: Metrics,
    map_id: str,
    key: TileKey,
    data: bytes,
    *,
    if_match: str | None,
    if_none_match: str | None,
    writer: str,
    idempotency_key: str | None,
    observations: str | None = None,
    delta: bool = False,
    authority: WriteAuthority | None = None,
) -> tuple[TileVersion, bool]:
    """``store.put`` with its metrics; ``observations`` (``"<run>:<ranges>"``) goes into the commit.

    ``delta``: ``data`` is a tile delta against the version ``if_match`` names (server/delta.py).
    ``authority``: the write's token, checked again where the store commits (a revocation meanwhile: 401).
    """
    start = time.perf_counter()
    wire_bytes = len(data)
    try:
        if delta:
            data = materialise(store, map_id, key, data, if_match=if_match, if_none_match=if_none_match)
        version, created = store.put(
            map_id,
            key,
            data,
            if_match=if_match,
            if_none_match=if_none_match,
            writer=writer,
            idempotency_key=idempotency_key,
            observations=observations,
            delta_bytes=wire_bytes if delta else None,
            authority=authority,
        )
    except PreconditionFailed:
        metrics.conflicts.inc()
        raise
    metrics.write_seconds.observe(time.perf_counter() - start)
    metrics.tile_writes.labels("created" if created else "replaced").inc()
    metrics.tile_bytes_in.inc(wire_bytes)
    return version, created


def read_batch(store: TileStore, map_id: str, request: BatchReadRequest) -> tuple[list[dict], list[bytes]]:
    """Items (:class:`BatchReadItem` dicts) and payloads of a batch read, in request order."""
    store.require_config(map_id)
    conditions = [Preconditions.parse(None, t.if_none_match) for t in request.tiles]  # 400 before any work
    items: list[dict] = []
    payloads: list[bytes] = []
    for tile, cond in zip(request.tiles, conditions):
        key = TileKey(tile.tx, tile.ty)
        try:
            check_tile_key(key)
            current = store.head(map_id, key)  # a 304 needs no chunk
        except TileOutOfRange:
            current = None  # cannot exist
        version = None
        if current is not None and cond.check_read(current) != 304:
            version = store.get(map_id, key)
            current = None if version is None else version.etag
        if current is None:
            item, payload = BatchReadItem(tx=key.tx, ty=key.ty, status=404), b""
        elif version is None or cond.check_read(current) == 304:
            item, payload = BatchReadItem(tx=key.tx, ty=key.ty, status=304, etag=current), b""
        else:
            item, payload = BatchReadItem(tx=key.tx, ty=key.ty, status=200, etag=current), version.data
        items.append(item.model_dump())
        payloads.append(payload)
    return items, payloads


def parse_batch_write(
    body: bytes | tuple[list[dict], list[bytes]], max_tiles: int
) -> list[tuple[BatchWriteItem, bytes]]:
    """Decode a batch-write body (or its already decoded items and payloads) into items and their payloads.

    :class:`InvalidBatch` on any framing fault; the header is parsed within the ``max_tiles`` budget.
    """
    try:
        raw_items, payloads = (
            body
            if isinstance(body, tuple)
            else decode_batch(body, max_items=max_tiles, max_header_bytes=batch_header_limit(max_tiles))
        )
    except WireError as exc:
        raise InvalidBatch(str(exc)) from None
    if len(raw_items) > max_tiles:
        raise InvalidBatch(f"a batch may carry at most {max_tiles} tiles, got {len(raw_items)}")
    items = []
    for i, raw in enumerate(raw_items):
        try:
            item = BatchWriteItem.model_validate(raw)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"])
            raise InvalidBatch(f"batch item {i}: {where}: {first['msg']}") from None
        if item.idempotency_key is not None:  # the rules of the Idempotency-Key header
            try:
                check_identifier(item.idempotency_key, "idempotency_key")
            except InvalidRequest as exc:
                raise InvalidBatch(f"batch item {i}: {exc.detail}") from None
        items.append(item)
    return list(zip(items, payloads))


_RETRY_AFTER = {e.status_code: e.retry_after for e in (StorageUnavailable, OutcomeUnknown, InsufficientStorage)}


def retry_after(response: BatchWriteResponse) -> int | None:
    """The ``Retry-After`` of a batch whose tiles failed for now (503, 507), or None."""
    waits = [_RETRY_AFTER[r.status] for r in response.tiles if r.status in _RETRY_AFTER]
    return max(waits, default=None)  # type: ignore[type-var]


def write_batch(
    store: TileStore,
    metrics: Metrics,
    map_id: str,
    entries: list[tuple[BatchWriteItem, bytes]],
    *,
    writer: str,
    authority: WriteAuthority | None = None,
) -> BatchWriteResponse:
    """Each tile is written (or refused) on its own, with the single-tile rules, in request order.

    A token revoked while the batch runs (401 where a tile commits) refuses that tile and every later
    one; when no tile has committed yet, the whole request is that 401.
    """
    store.require_config(map_id)
    results: list[BatchWriteResult] = []
    revoked: Unauthorized | None = None
    for item, data in entries:
        key = TileKey(item.tx, item.ty)
        if revoked is not None:
            results.append(_failed(key, revoked))
            continue
        try:
            version, created = write_tile(
                store,
                metrics,
                map_id,
                key,
                data,
                if_match=item.if_match,
                if_none_match=item.if_none_match,
                writer=writer,
                idempotency_key=item.idempotency_key,
                observations=item.observations,
                delta=item.payload == "delta",
                authority=authority,
            )
            results.append(BatchWriteResult(tx=key.tx, ty=key.ty, status=201 if created else 200, etag=version.etag))
        except Unauthorized as exc:
            if not any(r.status in (200, 201) for r in results):
                raise
            revoked = exc
            results.append(_failed(key, exc))
        except NmpServerError as exc:
            results.append(_failed(key, exc))
    return BatchWriteResponse(tiles=results)


def _failed(key: TileKey, exc: NmpServerError) -> BatchWriteResult:
    return BatchWriteResult(
        tx=key.tx, ty=key.ty, status=exc.status_code, etag=exc.etag, error=f"{exc.code}: {exc.detail}"
    )
