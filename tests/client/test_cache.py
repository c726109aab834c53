"""TileCache as the one owner of tile state: what each operation does to base, local, pending, unanswered."""

from __future__ import annotations

import numpy as np

from nmp.client.cache import PendingObservation, TileCache
from nmp.contract.geometry import TileKey

from .conftest import TINY_GRID

A, B = TileKey(0, 0), TileKey(1, 0)


def tile(value: float) -> np.ndarray:
    return np.full(TINY_GRID.tile_shape, value, np.float32)


def cache_with(*observations: tuple[int, dict]) -> TileCache:
    cache = TileCache(client=None)  # these operations never touch the network
    for seq, written in observations:
        cache.add_observation(seq, written)
    return cache


def test_observations_make_tiles_dirty_and_a_commit_releases_only_what_it_sent():
    cache = cache_with((1, {A: tile(1), B: tile(1)}))
    (up_a, up_b) = sorted(cache.uploads(16), key=lambda u: u.key.tx)
    assert up_a.seqs == [1] and up_a.base_etag is None and (up_a.tile == 1).all()
    cache.add_observation(2, {A: tile(2)})  # arrives while the write is in flight
    assert cache.committed(up_a, '"1-a"') == [1]
    a = cache.get(A)
    assert a.etag == '"1-a"' and (a.base == 1).all() and a.pending == [PendingObservation(2)]
    assert (a.view == 2).all(), "local still holds the frame that was not sent"
    cache.committed(up_b, '"1-b"')
    assert not cache.get(B).dirty and cache.get(B).local is None and (cache.get(B).view == 1).all()


def test_a_squashed_observation_is_a_typed_marker_that_a_rebase_drops():
    cache = cache_with((1, {A: tile(1)}), (2, {A: tile(2)}))
    cache.squash(1, [A])
    a = cache.get(A)
    assert a.pending == [PendingObservation(1, squashed=True), PendingObservation(2)]
    assert a.seqs == [1, 2] and a.reapplicable == [2], "still named in the next write, never re-applied"
    assert cache.uploads(16)[0].seqs == [1, 2]
    revision = a.revision
    assert cache.rebased(A, tile(5), '"7-x"', local=tile(6)) == 1
    assert a.pending == [PendingObservation(2)] and (a.base == 5).all() and (a.view == 6).all()
    assert a.etag == '"7-x"' and a.revision == revision + 1


def test_settled_takes_out_what_the_log_holds_and_keeps_the_base_for_the_rebase():
    cache = cache_with((1, {A: tile(1)}), (2, {A: tile(2)}), (3, {A: tile(3)}))
    cache.unanswered(cache.uploads(16)[0])
    a = cache.get(A)
    assert len(a.unanswered) == 1
    assert cache.settled(A, {1, 2, 99}) == [1, 2]
    assert a.seqs == [3] and a.unanswered == [] and a.base is None and a.etag is None


def test_a_commit_settles_unanswered_writes_on_its_base_and_drop_forgets_everything():
    cache = cache_with((1, {A: tile(1)}))
    first = cache.uploads(16)[0]
    cache.unanswered(first)
    cache.add_observation(2, {A: tile(2)})
    cache.committed(cache.uploads(16)[0], '"1-a"')  # one commit on base None: the first never committed
    assert cache.get(A).unanswered == [] and not cache.get(A).dirty
    cache.add_observation(3, {A: tile(3)})
    assert cache.drop_pending(A) == [3]
    assert not cache.get(A).dirty and (cache.get(A).view == 2).all()


class _Revalidating:
    """A TileClient stand-in: every tile exists at ETag ``"1-a"``; a read naming that ETag gets a 304."""

    def __init__(self) -> None:
        self.reads: list[dict] = []

    async def read(self, keys, known=None):
        from nmp.client.tiles import FetchedTile

        self.reads.append(dict(known or {}))
        return {
            k: FetchedTile(k, '"1-a"', None, not_modified=True)
            if (known or {}).get(k) == '"1-a"'
            else FetchedTile(k, '"1-a"', tile(1))
            for k in keys
        }


async def test_a_second_drive_revalidates_held_tiles_and_costs_304s():
    client = _Revalidating()
    cache = TileCache(client)
    await cache.ensure([A, B])
    assert client.reads == [{}] and (cache.get(A).view == 1).all()
    revision = cache.get(A).revision
    await cache.ensure([A, B])
    assert len(client.reads) == 1, "held tiles are not fetched again by themselves"
    assert cache.revalidate() == 2
    await cache.ensure([A, B])
    assert client.reads[-1] == {A: '"1-a"', B: '"1-a"'}  # if_none_match for every held tile
    a = cache.get(A)
    assert a.confirmed and (a.view == 1).all() and a.revision == revision  # a 304 keeps the view
