"""Dependencies of the routes: the store, settings and metrics of the app, and validated request parts.

They are ``async def`` on purpose: none of them blocks, and FastAPI would run a plain ``def``
dependency in a worker thread (one thread hop each, per request).  A cheap store call goes
through :func:`store_metadata`: on the event loop where the store's metadata is local, else in
a worker thread under ``read_timeout_s`` (a hung database must never stall the loop).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Annotated, TypeVar

from fastapi import Depends, Header, Path, Request

from nmp.contract.api import MAP_ID_PATTERN, OBSERVATIONS_HEADER, WRITER_HEADER, MapConfig
from nmp.contract.geometry import TileKey
from nmp.contract.observations import canonical_observations
from nmp.server.auth import Authenticator, AuthenticatorDep, Principal, WritePrincipalDep
from nmp.server.errors import InvalidRequest
from nmp.server.guard import run_read
from nmp.server.httpio import header_id
from nmp.server.metrics import Metrics
from nmp.server.settings import ServerSettings
from nmp.server.storage import TileStore
from nmp.server.storage.base import WriteAuthority, check_tile_key

T = TypeVar("T")


async def get_store(request: Request) -> TileStore:
    return request.app.state.store


async def get_app_settings(request: Request) -> ServerSettings:
    return request.app.state.settings


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


StoreDep = Annotated[TileStore, Depends(get_store)]
SettingsDep = Annotated[ServerSettings, Depends(get_app_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]

MapId = Annotated[str, Path(pattern=MAP_ID_PATTERN, description="map id, e.g. 'berlin-se'", examples=["berlin-se"])]


async def store_metadata(store: TileStore, settings: ServerSettings, fn: Callable[..., T], *args, **kwargs) -> T:
    """``fn(*args, **kwargs)``, a cheap metadata call of ``store``: inline when the store's metadata
    never waits on a service (:attr:`~server.storage.base.TileStore.blocking_metadata`), else in a
    worker thread, 503 ``storage_unavailable`` after ``read_timeout_s``."""
    if not store.blocking_metadata:
        return fn(*args, **kwargs)
    return await run_read(partial(fn, *args, **kwargs), settings.read_timeout_s)


async def existing_map(map_id: MapId, store: StoreDep, settings: SettingsDep) -> MapConfig:
    """The map's config; 404 if there is no such map."""
    return await store_metadata(store, settings, store.require_config, map_id)


TileX = Annotated[int, Path(description="tile column (x east), may be negative")]
TileY = Annotated[int, Path(description="tile row (y north), may be negative")]


async def tile_key(tx: TileX, ty: TileY) -> TileKey:
    key = TileKey(tx, ty)
    check_tile_key(key)
    return key


# The parts of a write, as plain functions: the dependencies below call them, and so does the single-tile
# PUT, which reads its headers itself (no dependency graph to solve on the hottest write path).


def writer_of(principal: Principal | None, claimed: str | None) -> str:
    """Who the commit log records: the token's subject; the client's claim only when auth is off."""
    claim = header_id(claimed, WRITER_HEADER, "anonymous") or "anonymous"  # checked either way
    return principal.subject if principal is not None else claim


def authority_of(principal: Principal | None, auth: Authenticator) -> WriteAuthority | None:
    """The write's token, for the store to check again where the write commits (None with auth off)."""
    return None if principal is None or not auth.enabled else auth.authority(principal)


def observations_of(value: str | None) -> str | None:
    """The write's observation ids, ``"<run>:<ranges>"``, canonical; 400 when malformed."""
    if value is None:
        return None
    try:
        return canonical_observations(value.strip())
    except ValueError as exc:
        raise InvalidRequest(f"{OBSERVATIONS_HEADER}: {exc}") from None


async def writer_id(
    principal: WritePrincipalDep, value: Annotated[str | None, Header(alias=WRITER_HEADER)] = None
) -> str:
    return writer_of(principal, value)


async def write_authority(principal: WritePrincipalDep, auth: AuthenticatorDep) -> WriteAuthority | None:
    return authority_of(principal, auth)


MapConfigDep = Annotated[MapConfig, Depends(existing_map)]
TileKeyDep = Annotated[TileKey, Depends(tile_key)]
WriterDep = Annotated[str, Depends(writer_id)]
WriteAuthorityDep = Annotated[WriteAuthority | None, Depends(write_authority)]
