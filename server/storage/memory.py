"""In-memory :class:`TileStore`: everything in dicts, nothing survives the process (tests, demos)."""

from __future__ import annotations

import threading
from collections import deque

from nmp.contract.api import Commit, MapConfig, MapInfo
from nmp.contract.geometry import TileKey
from nmp.server.errors import MapConfigConflict
from nmp.server.storage.base import (
    HeadRecord,
    PendingWrite,
    TileHead,
    TileRange,
    TileStore,
    TileVersion,
    check_map_id,
)


class _Tile:
    __slots__ = ("record", "data")

    def __init__(self, record: HeadRecord, data: bytes) -> None:
        self.record, self.data = record, data


class MemoryTileStore(TileStore):
    blocking_metadata = False  # dicts in process memory

    def __init__(self, *, history_versions: int = 8) -> None:
        super().__init__(history_versions=history_versions)
        self._lock = threading.Lock()  # guards the dicts; tile writes are serialised by the base's tile locks
        self._configs: dict[str, MapConfig] = {}
        self._tiles: dict[str, dict[TileKey, _Tile]] = {}
        self._log: dict[str, list[Commit]] = {}
        self._by_key: dict[tuple[str, TileKey, str], Commit] = {}
        self._history: dict[tuple[str, TileKey], deque[_Tile]] = {}  # replaced versions, newest last
        self._seq = 0

    @property
    def durable(self) -> bool:
        return False

    def create_map(self, map_id: str, config: MapConfig) -> bool:
        check_map_id(map_id)  # the same ids as the Zarr backend, so that a map can move between them
        with self._lock:
            existing = self._configs.get(map_id)
            if existing is not None:
                if existing != config:
                    raise MapConfigConflict(
                        f"map {map_id!r} exists with {existing.model_dump()}, not {config.model_dump()}"
                    )
                return False
            self._configs[map_id] = config
            self._tiles[map_id] = {}
            self._log[map_id] = []
            return True

    def map_config(self, map_id: str) -> MapConfig | None:
        return self._configs.get(map_id)

    def get_map(self, map_id: str) -> MapInfo | None:
        with self._lock:
            config = self._configs.get(map_id)
            if config is None:
                return None
            tiles = self._tiles[map_id]
            return MapInfo(
                map_id=map_id,
                config=config,
                tiles=len(tiles),
                bytes=sum(len(t.data) for t in tiles.values()),
                commits=len(self._log[map_id]),
            )

    def map_ids(self) -> list[str]:
        return sorted(self._configs)

    def get(self, map_id: str, key: TileKey) -> TileVersion | None:
        self.require_config(map_id)
        tile = self._tiles[map_id].get(key)
        return None if tile is None else TileVersion(tile.data, tile.record.etag, tile.record.sha256)

    def head(self, map_id: str, key: TileKey) -> str | None:
        self.require_config(map_id)
        tile = self._tiles[map_id].get(key)
        return None if tile is None else tile.record.etag

    def version(self, map_id: str, key: TileKey, etag: str) -> TileVersion | None:
        self.require_config(map_id)
        with self._lock:
            current = self._tiles[map_id].get(key)
            kept = [current, *self._history.get((map_id, key), ())] if current is not None else []
        for tile in kept:
            if tile.record.etag == etag:
                return TileVersion(tile.data, tile.record.etag, tile.record.sha256)
        return None

    def list_tiles(self, map_id: str, bbox: TileRange | None = None) -> list[TileHead]:
        self.require_config(map_id)
        with self._lock:
            items = list(self._tiles[map_id].items())
        return [
            TileHead(k, t.record.etag, t.record.sha256, len(t.data))
            for k, t in sorted(items, key=lambda kv: (kv[0].ty, kv[0].tx))
            if bbox is None or k in bbox
        ]

    def commits(
        self,
        map_id: str,
        *,
        tile: TileKey | None = None,
        writer: str | None = None,
        run: str | None = None,
        after: int = 0,
        limit: int = 100,
    ) -> list[Commit]:
        self.require_config(map_id)
        with self._lock:
            log = list(self._log[map_id])
        out = []
        for c in log:
            if c.seq <= after or (tile is not None and (c.tx, c.ty) != (tile.tx, tile.ty)):
                continue
            if writer is not None and c.writer != writer:
                continue
            if run is not None and not (c.observations or "").startswith(f"{run}:"):
                continue
            out.append(c)
            if len(out) >= limit:
                break
        return out

    def _head_record(self, map_id: str, key: TileKey) -> HeadRecord | None:
        tile = self._tiles[map_id].get(key)
        return None if tile is None else tile.record

    def _commit_by_idempotency_key(self, map_id: str, key: TileKey, idempotency_key: str) -> Commit | None:
        return self._by_key.get((map_id, key, idempotency_key))

    def _apply(self, write: PendingWrite) -> None:
        with self._lock:
            self._seq += 1
            commit = Commit(
                seq=self._seq,
                map_id=write.map_id,
                tx=write.key.tx,
                ty=write.key.ty,
                base_etag=write.base_etag,
                etag=write.etag,
                writer=write.writer,
                time=write.time,
                sha256=write.sha256,
                observations=write.observations,
                delta_bytes=write.delta_bytes,
            )
            record = HeadRecord(write.version, write.etag, write.sha256)
            replaced = self._tiles[write.map_id].get(write.key)
            if replaced is not None and self.history_versions:
                key = (write.map_id, write.key)
                self._history.setdefault(key, deque(maxlen=self.history_versions)).append(replaced)
            self._tiles[write.map_id][write.key] = _Tile(record, write.data)
            self._log[write.map_id].append(commit)
            if write.idempotency_key is not None:
                self._by_key[(write.map_id, write.key, write.idempotency_key)] = commit
