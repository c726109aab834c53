"""The commit-log audit: every tile's history is one chain, its bytes match its head, and exactly once.

Checks, per map:

* **chains** — each tile's commits form one chain (every commit's base is the commit before it):
  ``forks`` (two commits on one base: one overwrote the other) and ``broken_chains``;
* **bytes** — the stored tile carries its last commit's ETag and hashes to its SHA-256;
* **acknowledged writes** — every ETag a vehicle saw acknowledged is in the log (``lost_updates``);
* **exactly once** — every commit names the observations it adds (``"<run>:<ranges>"``); an
  observation may be in each tile it touched at most once (``duplicated_observations``: it was
  fused twice, e.g. re-applied after a lost answer), and every observation a vehicle saw committed
  to a tile must be there (``lost_observations``).
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from collections.abc import Iterable, Mapping

from pydantic import BaseModel

from nmp.client.tiles import TileClient
from nmp.contract import api
from nmp.contract.geometry import TileKey
from nmp.contract.observations import ObservationIds, overlap_counts

# Per vehicle run: tile → the run's observations it saw committed there (Uploader.acknowledged_ids()).
AckedObservations = Mapping[TileKey, ObservationIds]


class AuditReport(BaseModel):
    tiles: int
    commits: int
    forks: int  # two commits built on the same base: one of them overwrote the other
    broken_chains: int  # a commit whose base is not the commit before it
    hash_mismatches: int  # stored bytes (or ETag) that do not belong to the tile's last commit
    acked_writes: int
    lost_updates: int  # acknowledged writes that are not in any tile's chain
    acked_observations: int = 0  # (observation, tile) pairs vehicles saw committed
    lost_observations: int = 0  # of those, pairs in no commit of that tile
    duplicated_observations: int = 0  # (observation, tile) pairs in more than one commit of that tile

    @property
    def ok(self) -> bool:
        return not (
            self.forks
            or self.broken_chains
            or self.hash_mismatches
            or self.lost_updates
            or self.lost_observations
            or self.duplicated_observations
        )


def chain_faults(commits: list[api.Commit]) -> tuple[int, int]:
    """``(forks, broken)`` for one tile's commits in log order."""
    bases = [c.base_etag for c in commits]
    forks = len(bases) - len(set(bases))
    broken = sum(1 for prev, cur in zip([None, *commits], commits) if cur.base_etag != (prev.etag if prev else None))
    return forks, broken


def observation_faults(commits: Iterable[api.Commit], acked: Iterable[AckedObservations] = ()) -> tuple[int, int, int]:
    """``(acked, lost, duplicated)`` (observation, tile) pairs; see the module docstring.

    Counted on ranges (a sweep), never by expanding them: a log entry may name billions of seqs.
    """
    in_log: dict[tuple[TileKey, str], list[tuple[int, int]]] = defaultdict(list)
    for c in commits:
        if c.observations:
            ids = ObservationIds.parse(c.observations)
            in_log[(TileKey(c.tx, c.ty), ids.run)].extend(ids.ranges)
    wanted: dict[tuple[TileKey, str], list[tuple[int, int]]] = defaultdict(list)
    for per_run in acked:
        for key, ids in per_run.items():
            wanted[(key, ids.run)].extend(ids.ranges)
    n_acked = sum(ObservationIds(run, tuple(ranges)).count for (_, run), ranges in wanted.items())
    lost = duplicated = 0
    for group in in_log.keys() | wanted.keys():
        more_than_once, missing = overlap_counts(in_log.get(group, []), wanted.get(group, []))
        duplicated, lost = duplicated + more_than_once, lost + missing
    return n_acked, lost, duplicated


async def audit_log(
    client: TileClient, acked_etags: Iterable[str], acked_observations: Iterable[AckedObservations] = ()
) -> AuditReport:
    """Audit the map of ``client`` against what the vehicles saw acknowledged."""
    commits = await client.commits()
    by_tile: dict[TileKey, list[api.Commit]] = defaultdict(list)
    for c in sorted(commits, key=lambda c: c.seq):
        by_tile[TileKey(c.tx, c.ty)].append(c)
    forks = broken = mismatches = 0
    for key, chain in by_tile.items():
        f, b = chain_faults(chain)
        forks, broken = forks + f, broken + b
        stored = await client.get_bytes(key)
        head = chain[-1]
        if stored is None or stored[1] != head.etag or hashlib.sha256(stored[0]).hexdigest() != head.sha256:
            mismatches += 1
    in_log = {c.etag for c in commits}
    acked = list(acked_etags)
    n_obs, lost_obs, duplicated = observation_faults(commits, acked_observations)
    return AuditReport(
        tiles=len(by_tile),
        commits=len(commits),
        forks=forks,
        broken_chains=broken,
        hash_mismatches=mismatches,
        acked_writes=len(acked),
        lost_updates=sum(1 for e in acked if e not in in_log),
        acked_observations=n_obs,
        lost_observations=lost_obs,
        duplicated_observations=duplicated,
    )
