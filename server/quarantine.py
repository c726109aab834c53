"""Quarantine a writer: an operator's undo of what one token subject (a faulty vehicle) wrote.

For every tile the writer committed to, look at the tile's chain of commits:

* its **latest** commits are the writer's (a run at the end of the chain): restore, as a *new*
  commit by ``quarantine:<operator>``, the version before that run — its bytes from the store's
  version history (:meth:`TileStore.version`), or the empty prior (zeros) when the writer created
  the tile.  ``If-Match`` the head we looked at: a concurrent write makes us look again.
* other writers have **built on** the writer's commits: their versions contain its contribution
  and cannot be separated from it, so those commits are *reported* (with who built on them) and
  left as they are.  A tile can be both: its last run restored, earlier commits reported.
* the version before the run is no longer kept (the history holds ``history_versions`` per tile):
  ``unrestorable``, reported, unchanged.

The caller revokes the writer's tokens first (server/routes/admin.py, server/cli.py), so that it
cannot write on while this runs.  Everything here blocks.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from nmp.contract.api import Commit, QuarantinedTile, QuarantineMapReport, QuarantineReport, RevokedSubject
from nmp.contract.geometry import TileKey
from nmp.contract.tokens import RESERVED_SUBJECT_PREFIX
from nmp.contract.wire import encode_tile
from nmp.server.errors import PreconditionFailed
from nmp.server.storage import TileStore

log = logging.getLogger(__name__)

_PAGE = 1000
_ATTEMPTS = 3  # a tile that changes under us this often is reported as a conflict


def all_commits(
    store: TileStore, map_id: str, *, tile: TileKey | None = None, writer: str | None = None
) -> list[Commit]:
    out: list[Commit] = []
    after = 0
    while True:
        page = store.commits(map_id, tile=tile, writer=writer, after=after, limit=_PAGE)
        out += page
        if len(page) < _PAGE:
            return out
        after = page[-1].seq


def quarantine_map(store: TileStore, map_id: str, subject: str, *, writer: str, dry_run: bool) -> QuarantineMapReport:
    """Undo ``subject``'s latest commits on every tile of ``map_id`` it wrote (see the module docstring)."""
    commits = all_commits(store, map_id, writer=subject)
    keys = list(dict.fromkeys(TileKey(c.tx, c.ty) for c in commits))  # first-written order
    tiles = [_quarantine_tile(store, map_id, key, subject, writer=writer, dry_run=dry_run) for key in keys]
    return QuarantineMapReport(map_id=map_id, commits=commits, tiles=tiles)


def _quarantine_tile(
    store: TileStore, map_id: str, key: TileKey, subject: str, *, writer: str, dry_run: bool
) -> QuarantinedTile:
    for _ in range(_ATTEMPTS):
        chain = all_commits(store, map_id, tile=key)
        start = len(chain)
        while start > 0 and chain[start - 1].writer == subject:
            start -= 1
        tail, before = chain[start:], chain[:start]
        report = QuarantinedTile(tx=key.tx, ty=key.ty, action="built_upon", **_built_upon(before, subject))
        if not tail:
            last = chain[-1]
            if last.writer.startswith(RESERVED_SUBJECT_PREFIX) and len(chain) > 1 and chain[-2].writer == subject:
                # An earlier quarantine run restored this tile already; only its earlier commits are left to report.
                undone = chain[:-1]
                while undone and undone[-1].writer == subject:
                    undone.pop()
                report = report.model_copy(update={"action": "already_restored", **_built_upon(undone, subject)})
                report.detail = f"restored by {last.writer} (commit {last.seq})"
            else:
                report.detail = "other writers committed after this writer's last commit: left as it is"
            return report
        report.undone = [c.seq for c in tail]
        target = before[-1] if before else None
        if target is None:
            data = encode_tile(store.require_config(map_id).grid().empty_tile())
            what = "the empty prior (this writer created the tile)"
        else:
            kept = store.version(map_id, key, target.etag)
            if kept is None or kept.sha256 != target.sha256:
                report.action = "unrestorable"
                report.detail = (
                    f"the bytes of {target.etag} (commit {target.seq}) are no longer kept: the store keeps "
                    f"{store.history_versions} version(s) before the current one; left as it is"
                )
                return report
            data, what = kept.data, f"{target.etag} (commit {target.seq} by {target.writer})"
        report.restored_to = None if target is None else target.etag
        if report.built_upon:
            what += "; it still holds this writer's earlier commits that others built on"
        if dry_run:
            report.action = "would_restore"
            report.detail = f"would restore {what}"
            return report
        try:
            version, _ = store.put(map_id, key, data, if_match=tail[-1].etag, writer=writer)
        except PreconditionFailed:
            continue  # someone wrote meanwhile: look at the chain again
        report.action = "restored"
        report.etag = version.etag
        report.detail = f"restored {what}"
        log.info("quarantine of %r: tile %s of %r restored to %s", subject, key, map_id, report.restored_to)
        return report
    return QuarantinedTile(
        tx=key.tx, ty=key.ty, action="conflict", detail=f"the tile changed {_ATTEMPTS} times while restoring it: rerun"
    )


def _built_upon(before: list[Commit], subject: str) -> dict:
    """The writer's commits in ``before`` (each has another writer's commit after it) and who built on them."""
    first = next((i for i, c in enumerate(before) if c.writer == subject), None)
    if first is None:
        return {"built_upon": [], "built_by": []}
    later = before[first:]
    return {
        "built_upon": [c.seq for c in later if c.writer == subject],
        "built_by": sorted({c.writer for c in later if c.writer != subject}),
    }


def run_quarantine(
    store: TileStore,
    subject: str,
    *,
    writer: str,
    maps: list[str] | None = None,
    dry_run: bool = False,
    revoke: Callable[[], RevokedSubject] | None = None,
) -> QuarantineReport:
    """Revoke (``revoke``, unless ``dry_run``), then quarantine ``subject`` in ``maps`` (default: all)."""
    for map_id in maps or ():
        store.require_config(map_id)  # 404 before anything is revoked
    revoked = revoke() if revoke is not None and not dry_run else None
    reports = [quarantine_map(store, m, subject, writer=writer, dry_run=dry_run) for m in maps or store.map_ids()]
    return QuarantineReport(subject=subject, writer=writer, dry_run=dry_run, revoked=revoked, maps=reports)
