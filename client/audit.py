"""Lost-update check from the commit log: every tile's history is one chain, and its bytes match its head."""

from __future__ import annotations

import hashlib
from collections import defaultdict
from collections.abc import Iterable

from pydantic import BaseModel

from client.tiles import TileClient
from contract import api
from contract.geometry import TileKey


class AuditReport(BaseModel):
    tiles: int
    commits: int
    forks: int  # two commits built on the same base: one of them overwrote the other
    broken_chains: int  # a commit whose base is not the commit before it
    hash_mismatches: int  # stored bytes (or ETag) that do not belong to the tile's last commit
    acked_writes: int
    lost_updates: int  # acknowledged writes that are not in any tile's chain

    @property
    def ok(self) -> bool:
        return not (self.forks or self.broken_chains or self.hash_mismatches or self.lost_updates)


def chain_faults(commits: list[api.Commit]) -> tuple[int, int]:
    """``(forks, broken)`` for one tile's commits in log order."""
    bases = [c.base_etag for c in commits]
    forks = len(bases) - len(set(bases))
    broken = sum(1 for prev, cur in zip([None, *commits], commits) if cur.base_etag != (prev.etag if prev else None))
    return forks, broken


async def audit_log(client: TileClient, acked_etags: Iterable[str]) -> AuditReport:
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
    return AuditReport(
        tiles=len(by_tile),
        commits=len(commits),
        forks=forks,
        broken_chains=broken,
        hash_mismatches=mismatches,
        acked_writes=len(acked),
        lost_updates=sum(1 for e in acked if e not in in_log),
    )
