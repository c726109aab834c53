"""What the SQL metadata backends share: the local store's SQLite and the scale-out PostgreSQL hold
the same ``heads`` and ``commits`` columns and answer the same queries; only the placeholder
differs (``?`` and ``%s``).
"""

from __future__ import annotations

from datetime import UTC, datetime

from nmp.contract.api import Commit
from nmp.contract.geometry import TileKey
from nmp.server.storage.base import TileHead, TileRange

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
