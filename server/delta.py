"""Tile deltas on the write path: a delta against a base version becomes the full tile that is committed.

Applied above the store: the base's bytes come from :meth:`TileStore.version` (the current version
or one the store still keeps), the delta is applied with the contract's own
:func:`contract.wire.apply_delta` (the client computes the same bytes), and the result goes through
the ordinary conditional :meth:`TileStore.put` with ``If-Match: <base>``.  So a delta is a
conditional write like any other: 412 when the base is no longer current (a base the store no longer
keeps is not current either), 428 without a condition, idempotent replays by key, and the stored tile
stays the full float16 chunk.
"""

from __future__ import annotations

import numpy as np

from nmp.contract.geometry import TileKey
from nmp.contract.wire import WireError, apply_delta, decode_delta, encode_tile
from nmp.server.conditional import Preconditions
from nmp.server.errors import InvalidPrecondition, InvalidTile, PreconditionFailed, PreconditionRequired
from nmp.server.storage import TileStore
from nmp.server.storage.base import check_tile_key


def base_etag(if_match: str | None, if_none_match: str | None) -> str | None:
    """The one version a delta applies to (None: the empty prior, with ``If-None-Match: *``).

    A delta needs exactly one strong ETag in ``If-Match`` (``*`` or a list do not say which cells the
    changes are against), or ``If-None-Match: *`` alone (a create, against zeros).
    """
    conditions = Preconditions.parse(if_match, if_none_match)  # 400 on bad syntax
    if not conditions.present:
        raise PreconditionRequired("a tile delta must name its base: If-Match: <etag> (or If-None-Match: * to create)")
    if conditions.if_match is None:
        if conditions.if_none_match != "*":
            raise InvalidPrecondition("a tile delta that creates a tile takes If-None-Match: * (no other condition)")
        return None
    tags = conditions.if_match
    if tags == "*" or len(tags) != 1 or tags[0].weak or conditions.if_none_match is not None:
        raise InvalidPrecondition("a tile delta takes If-Match with exactly one strong ETag: the version it changes")
    return f'"{tags[0].version_tag}"'


def materialise(
    store: TileStore, map_id: str, key: TileKey, delta: bytes, *, if_match: str | None, if_none_match: str | None
) -> bytes:
    """The full payload ``delta`` makes of its base; raises what a write of that payload would, first."""
    grid = store.require_config(map_id).grid()
    check_tile_key(key)
    base = base_etag(if_match, if_none_match)
    try:
        changes = decode_delta(delta, grid)
    except WireError as exc:
        raise InvalidTile(str(exc)) from None
    tile: np.ndarray | None = None
    if base is not None:
        version = store.version(map_id, key, base)
        if version is None:  # not current, and not kept: nothing can commit on it
            raise PreconditionFailed(store.head(map_id, key))
        tile = np.frombuffer(version.data, dtype="<f2").reshape(grid.tile_shape)
    return encode_tile(apply_delta(tile, changes, grid))
