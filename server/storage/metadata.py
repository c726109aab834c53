"""What the SQL metadata backends share: the local store's SQLite and the scale-out PostgreSQL hold
the same ``maps``, ``heads``, ``commits`` and ``versions`` columns and answer the same queries; only
the placeholder differs (``?`` and ``%s``).  :class:`SqlTileStore` is their read path, written once.
"""

from __future__ import annotations

from abc import abstractmethod
from datetime import UTC, datetime
from typing import ClassVar

from nmp.contract.api import Commit, MapInfo
from nmp.contract.geometry import TileKey
from nmp.server.storage.base import TileHead, TileRange, TileStore, TileVersion

COMMIT_COLUMNS = "seq, map_id, tx, ty, base_etag, etag, writer, time, sha256, observations, delta_bytes"


def commit_from_row(row: tuple) -> Commit:
    """A :class:`Commit` from a row of :data:`COMMIT_COLUMNS` (``time`` in seconds since the epoch)."""
    seq, map_id, tx, ty, base_etag, etag, writer, when, sha256, observations, delta_bytes = row
    return Commit(
        seq=seq,
        map_id=map_id,
        tx=tx,
        ty=ty,
        base_etag=base_etag,
        etag=etag,
        writer=writer,
        time=datetime.fromtimestamp(when, UTC),
        sha256=sha256,
        observations=observations,
        delta_bytes=delta_bytes,
    )


def tiles_query(map_id: str, bbox: TileRange | None, p: str) -> tuple[str, tuple]:
    """``list_tiles``: the map's heads (within ``bbox``), row by row; ``p`` is the placeholder."""
    sql = f"SELECT tx, ty, etag, sha256, nbytes FROM heads WHERE map_id = {p}"
    args: tuple = (map_id,)
    if bbox is not None:
        sql += f" AND ty BETWEEN {p} AND {p} AND tx BETWEEN {p} AND {p}"
        args += (bbox.ty0, bbox.ty1, bbox.tx0, bbox.tx1)
    return sql + " ORDER BY ty, tx", args


def tile_heads(rows: list[tuple]) -> list[TileHead]:
    return [TileHead(TileKey(tx, ty), etag, sha, n) for tx, ty, etag, sha, n in rows]


def commits_query(
    map_id: str, *, tile: TileKey | None, writer: str | None, run: str | None, after: int, limit: int, p: str
) -> tuple[str, tuple]:
    """``commits``: the map's log after ``after``, filtered, oldest first; ``p`` is the placeholder."""
    sql = f"SELECT {COMMIT_COLUMNS} FROM commits WHERE map_id = {p} AND seq > {p}"
    args: tuple = (map_id, after)
    if tile is not None:
        sql += f" AND tx = {p} AND ty = {p}"
        args += (tile.tx, tile.ty)
    if writer is not None:
        sql += f" AND writer = {p}"
        args += (writer,)
    if run is not None:  # "<run>:" is a prefix of the canonical text; substr is exact (LIKE ignores case)
        sql += f" AND substr(observations, 1, {p}) = {p}"
        args += (len(run) + 1, f"{run}:")
    return sql + f" ORDER BY seq LIMIT {p}", (*args, limit)


def commit_by_key_sql(p: str) -> str:
    """The tile's commit that carried an idempotency key: args (map_id, tx, ty, key)."""
    return (
        f"SELECT {COMMIT_COLUMNS} FROM commits WHERE map_id = {p} AND tx = {p} AND ty = {p} AND idempotency_key = {p}"
    )


class SqlTileStore(TileStore):
    """The reads of a store whose metadata is in SQL (SQLite or PostgreSQL), answered the same way.

    A backend names its driver's placeholder once (:attr:`PARAM`) and says how it runs a read-only
    query (:meth:`_read`); every query below is built for that placeholder.
    """

    PARAM: ClassVar[str]  # the driver's placeholder: "?" (sqlite3), "%s" (psycopg)

    @abstractmethod
    def _read(self, sql: str, args: tuple = ()) -> list[tuple]:
        """The rows of a read-only query; a failure raised as a :class:`~server.errors.StorageError`."""

    def get_map(self, map_id: str) -> MapInfo | None:
        config = self.map_config(map_id)
        if config is None:
            return None
        p = self.PARAM
        # One statement: the three counts come from one snapshot.
        ((tiles, nbytes, commits),) = self._read(
            f"SELECT (SELECT count(*) FROM heads WHERE map_id = {p}),"
            f" (SELECT coalesce(sum(nbytes), 0) FROM heads WHERE map_id = {p}),"
            f" (SELECT count(*) FROM commits WHERE map_id = {p})",
            (map_id, map_id, map_id),
        )
        return MapInfo(map_id=map_id, config=config, tiles=tiles, bytes=int(nbytes), commits=commits)

    def version(self, map_id: str, key: TileKey, etag: str) -> TileVersion | None:
        self.require_config(map_id)
        p = self.PARAM
        rows = self._read(
            f"SELECT payload, sha256 FROM versions WHERE map_id = {p} AND tx = {p} AND ty = {p} AND etag = {p}",
            (map_id, key.tx, key.ty, etag),
        )
        if rows:
            return TileVersion(bytes(rows[0][0]), etag, rows[0][1])
        # Not kept (history_versions = 0, or written before the store kept history): only the current one.
        return super().version(map_id, key, etag)

    def _commit_with_key(self, map_id: str, key: TileKey, idempotency_key: str) -> Commit | None:
        """The tile's commit that carried ``idempotency_key``, as a read (no lock, nothing settled first)."""
        rows = self._read(commit_by_key_sql(self.PARAM), (map_id, key.tx, key.ty, idempotency_key))
        return commit_from_row(rows[0]) if rows else None

    def list_tiles(self, map_id: str, bbox: TileRange | None = None) -> list[TileHead]:
        self.require_config(map_id)
        return tile_heads(self._read(*tiles_query(map_id, bbox, self.PARAM)))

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
        query = commits_query(map_id, tile=tile, writer=writer, run=run, after=after, limit=limit, p=self.PARAM)
        return [commit_from_row(r) for r in self._read(*query)]
