"""Immutable tile versions and how a client learns which are current (docs/storage.md, "Version objects").

* ``GET /v1/maps/{map_id}/tiles/{tx}/{ty}/versions/{version}[.zst]``: the bytes of one version,
  ``Cache-Control: immutable``.  In the single-machine deployment the front (deploy/nginx-front.conf)
  answers these from the store's version objects without asking the app; the app answers them
  where no front does (the embedded default) and when the front lacks the decoded bytes.
* ``GET /v1/maps/{map_id}/heads?bbox=…`` and ``POST …/heads`` (a tile list): freshness of an area
  in one request — the current ETag and immutable URL of every stored tile asked for.
* ``GET /v1/front/authorize``: the front's ``auth_request``: 204 when the request's token may read.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from functools import partial
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from nmp.contract.api import (
    API_PREFIX,
    MAX_HEADS_TILES,
    TILE_MEDIA_TYPE,
    HeadsRequest,
    TileHeadEntry,
    TileHeads,
    version_path,
)
from nmp.contract.geometry import TileKey
from nmp.server.auth import AUTH_ERRORS, ReadAccess, WriteAccess
from nmp.server.conditional import coded_etag
from nmp.server.deps import MapConfigDep, MapId, MetricsDep, SettingsDep, StoreDep, TileKeyDep, store_metadata
from nmp.server.errors import InvalidRequest, NotFound
from nmp.server.guard import reserve_read, run_read
from nmp.server.httpio import check_media_type, parse_json_body, read_body
from nmp.server.routes.tiles import JSON_MEDIA_TYPE, _errors, _json_request_body, _parse_bbox
from nmp.server.storage import TileRange, TileStore
from nmp.server.storage.base import check_tile_key

router = APIRouter(prefix=f"{API_PREFIX}/maps/{{map_id}}", tags=["versions"], responses=AUTH_ERRORS)
front_router = APIRouter(prefix=f"{API_PREFIX}/front", tags=["ops"], responses=AUTH_ERRORS)

IMMUTABLE = "public, max-age=31536000, immutable"
_VERSION = re.compile(r"([0-9]{1,19}-[0-9a-f]{16})(\.zst)?")


_VERSION_READ = {
    "response_class": Response,
    "dependencies": [ReadAccess],
    "responses": {200: {"content": {TILE_MEDIA_TYPE: {}}, "description": "the version's bytes"}, **_errors(404)},
}


@router.get("/tiles/{tx}/{ty}/versions/{version}", operation_id="get_version", **_VERSION_READ)
@router.head("/tiles/{tx}/{ty}/versions/{version}", operation_id="head_version", **_VERSION_READ)
async def get_version(
    map_id: MapId,
    config: MapConfigDep,
    key: TileKeyDep,
    version: str,
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    if_none_match: Annotated[str | None, Header()] = None,
) -> Response:
    """One version's bytes, for good: ``<version>`` is the ETag without quotes; ``.zst``: its stored zstd bytes."""
    m = _VERSION.fullmatch(version)
    if m is None:
        raise NotFound(f"{version!r} names no version (the ETag without its quotes, optionally + '.zst')")
    etag, zstd = f'"{m.group(1)}"', m.group(2) is not None
    sent_etag = coded_etag(etag, "zstd" if zstd else None)
    headers = {"ETag": sent_etag, "Cache-Control": IMMUTABLE}
    if if_none_match is not None and sent_etag in if_none_match:  # immutable: a tag it holds is current
        return Response(status_code=304, headers=headers)
    await reserve_read(request.scope, config.grid().tile_nbytes, "a version read")
    found = await run_read(partial(store.read_version, map_id, key, etag, zstd=zstd), settings.read_timeout_s)
    if found is None:
        raise NotFound(f"version {etag} of tile {key} of map {map_id!r} is not kept")
    if zstd:
        headers["Content-Encoding"] = "zstd"
    if request.method == "GET":
        metrics.tile_bytes_out.inc(len(found.data))
    return Response(found.data, media_type=TILE_MEDIA_TYPE, headers=headers)


def _entries(store: TileStore, map_id: str, keys: list[TileKey] | None, box: TileRange | None) -> bytes:
    """The heads answer as JSON bytes (blocking: the store's metadata)."""
    if keys is not None:
        box = TileRange(
            min(k.tx for k in keys), min(k.ty for k in keys), max(k.tx for k in keys), max(k.ty for k in keys)
        )
        area = (box.tx1 - box.tx0 + 1) * (box.ty1 - box.ty0 + 1)
        wanted = set(keys)
        if area > 4 * len(keys) + 64:  # scattered tiles: one lookup each rather than a wide listing
            heads = []
            for k in sorted(wanted, key=lambda k: (k.ty, k.tx)):
                heads.extend(store.list_tiles(map_id, TileRange(k.tx, k.ty, k.tx, k.ty)))
        else:
            heads = [h for h in store.list_tiles(map_id, box) if h.key in wanted]
    else:
        heads = store.list_tiles(map_id, box)
    tiles = []
    for h in heads:
        url = store.version_location(map_id, h.key, h.etag, zstd=False) or version_path(map_id, h.key, h.etag)
        url_zstd = store.version_location(map_id, h.key, h.etag, zstd=True) or version_path(
            map_id, h.key, h.etag, zstd=True
        )
        tiles.append(TileHeadEntry(tx=h.key.tx, ty=h.key.ty, etag=h.etag, sha256=h.sha256, url=url, url_zstd=url_zstd))
    return TileHeads(map_id=map_id, tiles=tiles).model_dump_json().encode()


class _Answers:
    """Heads answers by (store, map, tiles asked), reused while :meth:`TileStore.heads_version` says no head
    changed: a fleet polling one area costs one metadata read per poll, not a listing and its JSON."""

    def __init__(self, size: int = 256, max_answer_bytes: int = 32 << 10) -> None:
        self.size, self.max_answer_bytes = size, max_answer_bytes
        self._answers: OrderedDict[tuple, tuple[object, bytes]] = OrderedDict()

    def get(self, store: TileStore, map_id: str, keys: list[TileKey] | None, box: TileRange | None) -> bytes:
        stamp = store.heads_version()
        if stamp is None:
            return _entries(store, map_id, keys, box)
        ask = (id(store), map_id, box, None if keys is None else tuple(keys))
        held = self._answers.get(ask)
        if held is not None and held[0] == stamp:
            self._answers.move_to_end(ask)
            return held[1]
        body = _entries(store, map_id, keys, box)
        if len(body) <= self.max_answer_bytes:  # bounded memory: at most size × max_answer_bytes per process
            self._answers[ask] = (stamp, body)
            if len(self._answers) > self.size:
                self._answers.popitem(last=False)
        return body


_ANSWERS = _Answers()


def _heads_response(body: bytes) -> Response:
    return Response(body, media_type=JSON_MEDIA_TYPE, headers={"Cache-Control": "no-cache"})


@router.get("/heads", response_model=TileHeads, responses=_errors(404, 422), dependencies=[ReadAccess])
async def heads_in_box(
    map_id: MapId,
    config: MapConfigDep,
    store: StoreDep,
    settings: SettingsDep,
    bbox: Annotated[str, Query(description="x0,y0,x1,y1 in metres (map frame): the tiles intersecting the box")],
) -> Response:
    """The current ETag and immutable URL of every stored tile intersecting ``bbox`` (at most 1024 tiles' area)."""
    box = TileRange.from_bbox(config.grid(), *_parse_bbox(bbox))
    area = (box.tx1 - box.tx0 + 1) * (box.ty1 - box.ty0 + 1)
    if area > MAX_HEADS_TILES:
        raise InvalidRequest(f"bbox covers {area} tiles; a heads request may cover at most {MAX_HEADS_TILES}")
    return _heads_response(await store_metadata(store, settings, _ANSWERS.get, store, map_id, None, box))


@router.post(
    "/heads",
    response_model=TileHeads,
    responses=_errors(404, 413, 415, 422),
    dependencies=[ReadAccess],
    openapi_extra=_json_request_body(HeadsRequest),
)
async def heads_of_tiles(
    map_id: MapId,
    _config: MapConfigDep,
    raw: Request,
    store: StoreDep,
    settings: SettingsDep,
    content_type: Annotated[str | None, Header()] = None,
) -> Response:
    """The current ETag and immutable URL of each listed tile that is stored (at most 1024 tiles)."""
    check_media_type(content_type, JSON_MEDIA_TYPE)
    body = await read_body(raw, settings.max_json_body_bytes)
    request = parse_json_body(HeadsRequest, body) if len(body) < 4096 else await _parse_off_loop(body)
    keys = [TileKey(t.tx, t.ty) for t in request.tiles]
    for k in keys:
        check_tile_key(k)
    if not keys:
        return _heads_response(TileHeads(map_id=map_id, tiles=[]).model_dump_json().encode())
    return _heads_response(await store_metadata(store, settings, _ANSWERS.get, store, map_id, keys, None))


async def _parse_off_loop(body: bytes) -> HeadsRequest:
    return await run_in_threadpool(parse_json_body, HeadsRequest, body)  # a big body must not stall the loop


@front_router.get("/authorize", status_code=204, dependencies=[ReadAccess])
async def authorize_read() -> Response:
    """204 when the request's token may read tiles (the front's ``auth_request``; it caches the answer briefly)."""
    return Response(status_code=204)


@front_router.get("/authorize-write", status_code=204, dependencies=[WriteAccess])
async def authorize_write() -> Response:
    """204 when the request's token may write tiles: the front asks before it stores a tile PUT's body (the
    write itself is checked again by its route)."""
    return Response(status_code=204)
