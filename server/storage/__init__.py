"""Tile storage behind one interface: :class:`TileStore`; one module per backend.

* :class:`ZarrTileStore` (``zarr_store.py``) — the default: Zarr v3 on local disk + SQLite versions.
* :class:`MemoryTileStore` (``memory.py``) — dicts; for tests.
* :class:`~server.storage.s3_postgres.S3PostgresTileStore` (``s3_postgres.py``) — the scale-out
  backend: chunks in an S3 bucket, metadata in PostgreSQL (the ``scaleout`` extra; imported on use).
"""

from __future__ import annotations

from nmp.server.errors import InvalidRequest
from nmp.server.settings import ServerSettings
from nmp.server.storage.base import TILE_COORD_LIMIT, TileHead, TileRange, TileStore, TileVersion
from nmp.server.storage.memory import MemoryTileStore
from nmp.server.storage.zarr_store import RecoveryReport, ZarrTileStore, read_tile_with_zarr

__all__ = [
    "TILE_COORD_LIMIT",
    "MemoryTileStore",
    "RecoveryReport",
    "TileHead",
    "TileRange",
    "TileStore",
    "TileVersion",
    "ZarrTileStore",
    "open_store",
    "read_tile_with_zarr",
]


def open_store(settings: ServerSettings, *, worker: bool = False) -> TileStore:
    """The backend the settings name, opened (the Zarr store recovers from any crash here).

    ``worker``: for a worker process of ``nmp-server --workers N``, whose parent holds the store's
    lock and has recovered it (s3: whose parent swept the bucket).  A missing setting of the s3
    backend is a :class:`~server.errors.InvalidRequest` naming it.
    """
    if settings.backend == "memory":
        return MemoryTileStore(history_versions=settings.history_versions)
    if settings.backend == "s3":
        return _open_s3_store(settings, worker=worker)
    return ZarrTileStore(
        settings.store,
        history_versions=settings.history_versions,
        worker=worker,
        decoded_cache_bytes=settings.decoded_cache_mb << 20,
        front=settings.front,
    )


def _open_s3_store(settings: ServerSettings, *, worker: bool) -> TileStore:
    if missing := settings.missing_for_backend():
        raise InvalidRequest(f"backend s3 needs {', '.join(missing)}")
    try:
        from nmp.server.storage.s3_postgres import S3PostgresTileStore
    except ImportError as exc:
        raise InvalidRequest(f"backend s3 needs the scaleout extra (pip install '.[scaleout]'): {exc}") from exc
    access_key, secret_key = settings.s3_credentials()
    return S3PostgresTileStore(
        s3_url=settings.s3_url,
        bucket=settings.s3_bucket,
        database_url=settings.database_url,
        region=settings.s3_region,
        access_key=access_key,
        secret_key=secret_key,
        history_versions=settings.history_versions,
        worker=worker,
        decoded_cache_bytes=settings.decoded_cache_mb << 20,
        timeout_s=settings.storage_timeout_s,
        presign_reads=settings.s3_presign_reads,
        public_s3_url=settings.s3_public_url,
    )
