"""Map layers and their commit logs: ``/v1/maps``."""

from __future__ import annotations

from functools import partial
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Response

from nmp.contract.api import (
    API_PREFIX,
    OBSERVATION_RUN_PATTERN,
    WRITER_HEADER,
    CommitLog,
    ErrorBody,
    MapConfig,
    MapInfo,
    MapList,
    map_path,
)
from nmp.contract.geometry import TileKey
from nmp.server import tile_service
from nmp.server.auth import AUTH_ERRORS, AuthenticatorDep, Principal, ReadAccess, WriteAccess, read_access
from nmp.server.deps import MapConfigDep, MapId, SettingsDep, StoreDep
from nmp.server.errors import InvalidRequest, MapNotFound
from nmp.server.guard import run_read, run_write
from nmp.server.httpio import header_id
from nmp.server.storage.base import check_tile_key

router = APIRouter(prefix=f"{API_PREFIX}/maps", tags=["maps"], responses=AUTH_ERRORS)

_MAX_SEQ = (1 << 63) - 1  # SQLite's largest INTEGER; commit sequence numbers are below it

_ERRORS = {
    404: {"model": ErrorBody, "description": "no such map"},
    422: {"model": ErrorBody, "description": "invalid map id or parameters"},
}


@router.put(
    "/{map_id}",
    status_code=200,
    dependencies=[WriteAccess],
    responses={201: {"model": MapInfo, "description": "created"}, 409: {"model": ErrorBody}, **_ERRORS},
)
async def put_map(
    map_id: MapId, config: MapConfig, store: StoreDep, settings: SettingsDep, response: Response
) -> MapInfo:
    """Create a map layer; the same config again is a no-op (200), a different one is 409."""
    tile_service.check_tiles_fit(config, settings)
    created = await run_write(partial(store.create_map, map_id, config), settings.write_timeout_s)
    if created:
        response.status_code = 201
        response.headers["Location"] = map_path(map_id)
    info = await run_read(partial(store.get_map, map_id), settings.read_timeout_s)
    assert info is not None
    return info


@router.get("", dependencies=[ReadAccess])
async def list_maps(store: StoreDep, settings: SettingsDep) -> MapList:
    return MapList(maps=await run_read(store.list_maps, settings.read_timeout_s))


@router.get("/{map_id}", responses=_ERRORS, dependencies=[ReadAccess])
async def get_map(map_id: MapId, store: StoreDep, settings: SettingsDep) -> MapInfo:
    info = await run_read(partial(store.get_map, map_id), settings.read_timeout_s)
    if info is None:
        raise MapNotFound(map_id)
    return info


@router.get("/{map_id}/commits", responses=_ERRORS, dependencies=[ReadAccess])
async def list_commits(
    map_id: MapId,
    _config: MapConfigDep,
    store: StoreDep,
    settings: SettingsDep,
    auth: AuthenticatorDep,
    principal: Annotated[Principal | None, Depends(read_access)],
    tx: Annotated[int | None, Query(description="only this tile (with ty)")] = None,
    ty: Annotated[int | None, Query(description="only this tile (with tx)")] = None,
    writer: Annotated[str | None, Query(description="only this writer id")] = None,
    run: Annotated[
        str | None,
        Query(
            pattern=OBSERVATION_RUN_PATTERN,
            description="only commits of observations of this vehicle run: the writer's own (that of `writer`,"
            " else the caller's token subject)",
        ),
    ] = None,
    after: Annotated[int, Query(ge=0, le=_MAX_SEQ, description="only commits with seq > after")] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    claimed_writer: Annotated[str | None, Header(alias=WRITER_HEADER)] = None,
) -> CommitLog:
    """The commit log, oldest first; page with ``after=next_after``.

    A run belongs to its writer: ``run`` selects the commits of (``writer``, ``run``), and without
    ``writer`` of the caller's own subject (the ``X-NMP-Writer`` header when authentication is off),
    so another subject's commits naming the same run are never taken for the caller's.
    """
    if run is not None and writer is None:
        if principal is not None:
            writer = principal.subject
        elif not auth.enabled:
            writer = header_id(claimed_writer, WRITER_HEADER, "anonymous") or "anonymous"
    if (tx is None) != (ty is None):
        raise InvalidRequest("give both tx and ty to select one tile, or neither")
    tile = None if tx is None or ty is None else TileKey(tx, ty)
    if tile is not None:
        check_tile_key(tile)  # 400 for 2**63 too, before SQLite sees an integer it cannot hold
    commits = await run_read(
        partial(store.commits, map_id, tile=tile, writer=writer, run=run, after=after, limit=limit),
        settings.read_timeout_s,
    )
    return CommitLog(map_id=map_id, commits=commits, next_after=commits[-1].seq if len(commits) == limit else None)
