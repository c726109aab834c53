"""Tile storage behind one interface: :class:`TileStore`; one module per backend.

* :class:`ZarrTileStore` (``zarr_store.py``) — the default: Zarr v3 on local disk + SQLite versions.
* :class:`MemoryTileStore` (``memory.py``) — dicts; for tests.
"""

from __future__ import annotations

from server.settings import ServerSettings
from server.storage.base import TILE_COORD_LIMIT, TileHead, TileRange, TileStore, TileVersion
from server.storage.memory import MemoryTileStore
from server.storage.zarr_store import RecoveryReport, ZarrTileStore, read_tile_with_zarr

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
    lock and has recovered it.
    """
    if settings.backend == "memory":
        return MemoryTileStore(history_versions=settings.history_versions)
    return ZarrTileStore(
        settings.store,
        history_versions=settings.history_versions,
        worker=worker,
        decoded_cache_bytes=settings.decoded_cache_mb << 20,
    )
