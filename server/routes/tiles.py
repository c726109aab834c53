"""Tiles of a map layer: single-tile GET/HEAD/PUT, the batch read and write, the listing.

The literal paths (``/tiles``, ``/tiles:read``, ``/tiles:write``) never collide with
``/tiles/{tx}/{ty}``: a path parameter matches one segment, and ``tiles:read`` is not ``tiles``.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from nmp.contract.api import (
    API_PREFIX,
    BATCH_MEDIA_TYPE,
    IDEMPOTENCY_HEADER,
    OBSERVATIONS_HEADER,
    TILE_MEDIA_TYPE,
    WRITER_HEADER,
    BatchReadRequest,
    BatchWriteResponse,
    BatchWriteResult,
    ErrorBody,
    TileEntry,
    TileListing,
    tile_path,
)
from nmp.contract.geometry import TileKey
from nmp.contract.wire import (
    WireError,
    WireTooLarge,
    batch_header_limit,
    compress,
    decompress_batch,
    encode_batch,
)
from nmp.server import tile_service
from nmp.server.auth import AUTH_ERRORS, ReadAccess, WriteAccess, WritePrincipalDep
from nmp.server.conditional import coded_etag
from nmp.server.deps import (
    MapConfigDep,
    MapId,
    MetricsDep,
    SettingsDep,
    StoreDep,
    TileKeyDep,
    TileX,
    TileY,
    WriteAuthorityDep,
    WriterDep,
    authority_of,
    existing_map,
    observations_of,
    store_metadata,
    writer_of,
)
from nmp.server.errors import InvalidBatch, InvalidRequest, PayloadTooLarge, ResponseTooLarge
from nmp.server.guard import reserve_read, run_read, run_write
from nmp.server.httpio import (
    accepts_zstd,
    check_coding,
    check_media_type,
    coded,
    decode_content,
    header_id,
    parse_json_body,
    read_body,
)
from nmp.server.metrics import Metrics
from nmp.server.settings import ServerSettings
from nmp.server.storage import TileRange, TileStore
from nmp.server.storage.base import check_tile_key

router = APIRouter(prefix=f"{API_PREFIX}/maps/{{map_id}}", tags=["tiles"], responses=AUTH_ERRORS)

_CACHE_HEADERS = {"Vary": "Accept-Encoding", "Cache-Control": "no-cache"}
_BINARY = {"schema": {"type": "string", "format": "binary"}}
JSON_MEDIA_TYPE = "application/json"


def _json_request_body(model: type[BaseModel]) -> dict:
    """OpenAPI ``requestBody`` of a JSON body that a route parses itself (off the event loop)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def inline(node: object) -> object:  # the schema stands alone inside the operation: no $defs refs
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return inline(defs[ref.removeprefix("#/$defs/")])
            return {k: inline(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    return {"requestBody": {"required": True, "content": {JSON_MEDIA_TYPE: {"schema": inline(schema)}}}}


def _errors(*codes: int) -> dict:
    return {code: {"model": ErrorBody} for code in codes}


@router.get("/tiles", responses=_errors(400, 404, 422), dependencies=[ReadAccess])
async def list_tiles(
    map_id: MapId,
    config: MapConfigDep,
    store: StoreDep,
    settings: SettingsDep,
    bbox: Annotated[
        str | None, Query(description="x0,y0,x1,y1 in metres (map frame): tiles intersecting the box")
    ] = None,
) -> TileListing:
    """Which tiles are stored (all, or those intersecting ``bbox``), with their ETags."""
    box = None if bbox is None else TileRange.from_bbox(config.grid(), *_parse_bbox(bbox))
    heads = await run_read(partial(store.list_tiles, map_id, box), settings.read_timeout_s)
    return TileListing(map_id=map_id, tiles=[TileEntry(tx=h.key.tx, ty=h.key.ty, etag=h.etag) for h in heads])


async def _decoded_body(request: Request, content_encoding: str | None, limit: int) -> bytes:
    raw = await read_body(request, limit)
    if content_encoding is None:
        return raw
    return await run_in_threadpool(decode_content, raw, content_encoding, limit)  # zstd is CPU work


def _decode_batch_zstd(raw: bytes, content_encoding: str, limit: int, max_tiles: int) -> tuple[list, list]:
    check_coding(content_encoding)
    try:
        return decompress_batch(raw, limit, max_items=max_tiles, max_header_bytes=batch_header_limit(max_tiles))
    except WireTooLarge as exc:
        raise PayloadTooLarge(str(exc)) from None
    except WireError as exc:
        raise InvalidBatch(str(exc)) from None


def _parse_bbox(text: str) -> tuple[float, float, float, float]:
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise InvalidRequest(f"bbox must be four numbers x0,y0,x1,y1 (metres), got {text!r}") from None
    if not all(map(math.isfinite, (x0, y0, x1, y1))) or x0 > x1 or y0 > y1:
        raise InvalidRequest(f"bbox must be finite with x0 <= x1 and y0 <= y1, got {text!r}")
    return x0, y0, x1, y1


@router.post(
    "/tiles:read",
    response_class=Response,
    dependencies=[ReadAccess],
    responses={
        200: {"content": {BATCH_MEDIA_TYPE: _BINARY}, "description": "batch body"},
        **_errors(400, 404, 413, 415, 422, 503),
    },
    openapi_extra=_json_request_body(BatchReadRequest),
)
async def read_tiles(
    map_id: MapId,
    raw: Request,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    accept_encoding: Annotated[str | None, Header()] = None,
    content_type: Annotated[str | None, Header()] = None,
) -> Response:
    """Many tiles in one round trip: JSON request → batch body (docs/api.md)."""
    check_media_type(content_type, JSON_MEDIA_TYPE)
    # Read within the JSON limit, then parse in a worker thread: a big body must not stall the loop.
    body = await read_body(raw, settings.max_json_body_bytes)
    request = await run_in_threadpool(parse_json_body, BatchReadRequest, body)
    if len(request.tiles) > settings.max_batch_tiles:
        raise InvalidRequest(f"a batch may carry at most {settings.max_batch_tiles} tiles, got {len(request.tiles)}")
    request = _distinct_tiles(request)
    config = await store_metadata(store, settings, store.require_config, map_id)
    zstd = accepts_zstd(accept_encoding)
    # What the answer can hold at most: every tile named, once, at full size (a 304 or 404 holds less).
    bound = len(request.tiles) * (config.grid().tile_nbytes + _ITEM_HEADER_BYTES) + 8
    if bound > settings.max_batch_read_bytes:
        raise ResponseTooLarge(
            f"{len(request.tiles)} tiles of {config.grid().tile_nbytes} bytes could make an answer of {bound} bytes, "
            f"more than the limit of {settings.max_batch_read_bytes} bytes: ask for fewer tiles at once"
        )
    await reserve_read(raw.scope, bound * (2 if zstd else 1), "a batch read")  # zstd: the body and its coding
    return await run_read(
        partial(_read_tiles, map_id, request, store, settings, metrics, zstd), settings.read_timeout_s
    )


# A batch-read item's share of the answer's header (tx, ty, status, an ETag, length).
_ITEM_HEADER_BYTES = 160


def _distinct_tiles(request: BatchReadRequest) -> BatchReadRequest:
    """The request with each tile once (its first mention): a tile named 256 times is read and sent once."""
    seen: set[tuple[int, int]] = set()
    tiles = []
    for tile in request.tiles:
        if (tile.tx, tile.ty) not in seen:
            seen.add((tile.tx, tile.ty))
            tiles.append(tile)
    return request if len(tiles) == len(request.tiles) else BatchReadRequest(tiles=tiles)


def _read_tiles(
    map_id: str,
    request: BatchReadRequest,
    store: TileStore,
    settings: ServerSettings,
    metrics: Metrics,
    zstd: bool,
) -> Response:
    items, payloads = tile_service.read_batch(store, map_id, request)
    body = encode_batch(items, payloads)
    del payloads
    headers = dict(_CACHE_HEADERS)
    if zstd:
        body = compress(body)
        headers["Content-Encoding"] = "zstd"
    metrics.tile_bytes_out.inc(len(body))
    return Response(body, media_type=BATCH_MEDIA_TYPE, headers=headers)


@router.post(
    "/tiles:write",
    dependencies=[WriteAccess],
    responses=_errors(400, 404, 413, 415, 422),
    openapi_extra={"requestBody": {"required": True, "content": {BATCH_MEDIA_TYPE: _BINARY}}},
)
async def write_tiles(
    map_id: MapId,
    _config: MapConfigDep,
    request: Request,
    response: Response,  # for Retry-After
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    writer: WriterDep,
    authority: WriteAuthorityDep,
    content_type: Annotated[str | None, Header()] = None,
    content_encoding: Annotated[str | None, Header()] = None,
) -> BatchWriteResponse:
    """Many tile writes in one round trip; each tile succeeds or fails on its own (per-tile status)."""
    check_media_type(content_type, BATCH_MEDIA_TYPE, TILE_MEDIA_TYPE)
    limit, max_tiles = settings.batch_body_limit, settings.max_batch_tiles
    raw = await read_body(request, limit)
    if coded(content_encoding):  # decoded as a stream: header and item count checked before any payload
        decoded = await run_in_threadpool(_decode_batch_zstd, raw, content_encoding, limit, max_tiles)
        del raw
        entries = await run_in_threadpool(tile_service.parse_batch_write, decoded, max_tiles)
        del decoded
    else:
        entries = await run_in_threadpool(tile_service.parse_batch_write, raw, max_tiles)
        del raw
    done = await run_write(
        partial(tile_service.write_batch, store, metrics, map_id, entries, writer=writer, authority=authority),
        settings.write_timeout_s,
    )
    if (retry := tile_service.retry_after(done)) is not None:  # a tile's write failed for now (503, 507)
        response.headers["Retry-After"] = str(retry)
    return done


_TILE_READ_RESPONSES = {
    200: {"content": {TILE_MEDIA_TYPE: _BINARY}, "description": "the tile's C×T×T float16 payload"},
    304: {"description": "If-None-Match matched: the tile is unchanged"},
    **_errors(400, 404, 412, 422),
}


_TILE_READ = {"response_class": Response, "responses": _TILE_READ_RESPONSES, "dependencies": [ReadAccess]}


@router.get("/tiles/{tx}/{ty}", operation_id="get_tile", **_TILE_READ)
@router.head("/tiles/{tx}/{ty}", operation_id="head_tile", **_TILE_READ)
async def get_tile(
    map_id: MapId,
    _config: MapConfigDep,
    key: TileKeyDep,
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    if_match: Annotated[str | None, Header()] = None,
    if_none_match: Annotated[str | None, Header()] = None,
    accept_encoding: Annotated[str | None, Header()] = None,
) -> Response:
    """The tile's bytes and strong ETag; 404 if never written; conditional per RFC 9110."""
    conditions = {"if_match": if_match, "if_none_match": if_none_match, "zstd": accepts_zstd(accept_encoding)}
    # A 304, or a tile kept in memory, costs one metadata lookup: on the event loop (no thread hop)
    # where the store's metadata is local, in a worker thread under the read deadline where it is not.
    read = await store_metadata(store, settings, tile_service.read_from_metadata, store, map_id, key, **conditions)
    if read is None or read.status == 200:  # where a front or a bucket serves the version itself: 307 there
        located = await store_metadata(store, settings, _located, store, map_id, key, read, conditions["zstd"])
        if located is not None:
            return located
    if read is None:
        await reserve_read(request.scope, _config.grid().tile_nbytes, "a tile read")
        reading = partial(tile_service.read_tile, store, map_id, key, **conditions)
        read = await run_read(reading, settings.read_timeout_s)
    headers = {"ETag": read.etag, **_CACHE_HEADERS}
    if read.status == 304:
        return Response(status_code=304, headers=headers)
    if read.coding:
        headers["Content-Encoding"] = read.coding
    if request.method == "GET":
        metrics.tile_bytes_out.inc(len(read.body))
    return Response(read.body, media_type=TILE_MEDIA_TYPE, headers=headers)


def _located(
    store: TileStore, map_id: str, key: TileKey, read: tile_service.TileRead | None, zstd: bool
) -> Response | None:
    """A 307 to the version's immutable location when the store names one (:meth:`TileStore.version_location`)."""
    if read is not None:  # the 200 decided from metadata: its ETag, without the coding's suffix
        etag = read.etag.removesuffix('-zstd"') + '"' if read.coding == "zstd" else read.etag
    elif (etag := store.head(map_id, key)) is None:
        return None  # 404: the read says so
    location = store.version_location(map_id, key, etag, zstd=zstd)
    if location is None:
        return None
    headers = {"Location": location, "ETag": coded_etag(etag, "zstd" if zstd else None), **_CACHE_HEADERS}
    return Response(status_code=307, headers=headers)


@router.put(
    "/tiles/{tx}/{ty}",
    status_code=200,
    responses={
        201: {"model": BatchWriteResult, "description": "created"},
        **_errors(400, 404, 412, 413, 415, 422, 428),
    },
    openapi_extra={"requestBody": {"required": True, "content": {TILE_MEDIA_TYPE: _BINARY}}},
)
async def put_tile(
    map_id: MapId,
    tx: TileX,
    ty: TileY,
    request: Request,
    principal: WritePrincipalDep,
    if_match: Annotated[str | None, Header()] = None,
    if_none_match: Annotated[str | None, Header()] = None,
    content_type: Annotated[str | None, Header()] = None,
    content_encoding: Annotated[str | None, Header()] = None,
    writer_claim: Annotated[str | None, Header(alias=WRITER_HEADER)] = None,
    idempotency_value: Annotated[str | None, Header(alias=IDEMPOTENCY_HEADER)] = None,
    observations_value: Annotated[str | None, Header(alias=OBSERVATIONS_HEADER)] = None,
) -> JSONResponse:
    """Replace (``If-Match``) or create (``If-None-Match: *``) the tile; 412 with the current ETag when stale.

    The hottest write path has one dependency, its access, and reads its other parts itself, in the order
    the other writes' dependencies check them (map, tile key, writer, idempotency key, observations): a
    graph of a dozen dependencies cost FastAPI about 0.6 ms of CPU per PUT to solve (8.6 → 8.0 ms a commit
    under 16 writers, interleaved runs; benchmarks/serving.py prints a PUT's server CPU).
    """
    state = request.app.state
    store: TileStore = state.store
    settings: ServerSettings = state.settings
    await existing_map(map_id, store, settings)
    key = TileKey(tx, ty)
    check_tile_key(key)
    writer = writer_of(principal, writer_claim)
    idempotency_key = header_id(idempotency_value, IDEMPOTENCY_HEADER, None)
    observations = observations_of(observations_value)
    check_media_type(content_type, TILE_MEDIA_TYPE)
    data = await _decoded_body(request, content_encoding, settings.max_body_bytes)
    version, created = await run_write(
        partial(
            tile_service.write_tile,
            store,
            state.metrics,
            map_id,
            key,
            data,
            if_match=if_match,
            if_none_match=if_none_match,
            writer=writer,
            idempotency_key=idempotency_key,
            observations=observations,
            authority=authority_of(principal, state.auth),
        ),
        settings.write_timeout_s,
    )
    result = BatchWriteResult(tx=key.tx, ty=key.ty, status=201 if created else 200, etag=version.etag)
    headers = {"ETag": version.etag}
    if created:
        headers["Location"] = tile_path(map_id, key)
    return JSONResponse(result.model_dump(), status_code=result.status, headers=headers)
