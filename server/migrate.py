"""``nmp-server migrate --from DIR --to s3://BUCKET``: copy a local store into the scale-out backend, verified.

Every map (same id and config), every tile's current version with its ETag and version number, the
kept history versions and the whole commit log (every field, seq order kept) land through the
backend's import API (:meth:`~server.storage.s3_postgres.S3PostgresTileStore.begin_import`,
``import_tile``), never as writes: a write would mint new ETags and times, and clients' ETags must
stay valid.  Then every tile is read back, through the target store and with plain zarr-python
from the bucket, and compared with the source's head (SHA-256 and ETag); commits and versions are
compared per map.  Exit 0 only if everything verified; 1 listing what did not; 2 when nothing could
be done (not a store, a server on it, the target unreachable or not empty).

The source is read, never written: the SQLite database read-only, chunk files as they are, while
this process holds the store's ``flock`` (a server holding it is refused; one starting meanwhile is).
Each tile lands in one target transaction after its chunk, so an interrupted run claims nothing
half-made: ``--resume`` skips the tiles already there and verifies everything again.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import os
import sqlite3
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zarr
import zstandard
from tqdm import tqdm
from zarr.storage import LocalStore, ObjectStore

from nmp.contract.api import Commit, MapConfig
from nmp.contract.geometry import TileKey
from nmp.server.errors import MapConfigConflict, NmpServerError, StorageUnavailable
from nmp.server.settings import ServerSettings
from nmp.server.storage import metadata
from nmp.server.storage.base import HeadRecord, TileVersion
from nmp.server.storage.zarr_store import (
    _SCHEMA_VERSION,
    ARRAY_NAME,
    META_FILENAME,
    OBJECTS_DIR,
    OFFSET,
    PENDING_DIR,
    ZSTD_SUFFIX,
    object_stem,
)

if TYPE_CHECKING:  # the scaleout extra: imported by open_store when the target opens
    from nmp.server.storage.s3_postgres import S3PostgresTileStore


class NotAStore(Exception):
    """``--from`` names no local store, or one this migration cannot read as it is."""


@dataclass(frozen=True)
class SourceTile:
    """One tile of the source as it is stored: its head, the chunk's zstd bytes, kept versions, commits."""

    key: TileKey
    head: HeadRecord
    nbytes: int
    chunk: bytes = field(repr=False)
    versions: list[tuple[int, TileVersion]] = field(repr=False)
    commits: list[tuple[Commit, str | None]] = field(repr=False)


class LocalSource:
    """A :class:`~server.storage.zarr_store.ZarrTileStore` folder read without opening it as a store.

    Holds the folder's ``flock`` while open (a server holding it is refused), reads SQLite with
    ``mode=ro`` and the chunk files (or a head's staged file, not yet renamed over its chunk).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        if not (self.root / META_FILENAME).is_file() or not (self.root / "zarr.json").is_file():
            raise NotAStore(f"{self.root} is not a local store (no {META_FILENAME} and zarr.json)")
        self._lock_fd = os.open(self.root, os.O_RDONLY)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock_fd)
            raise NotAStore(
                f"store {self.root} is in use by a server process (its lock is held): stop the server, then migrate"
            ) from None
        try:
            self._db = sqlite3.connect(f"file:{self.root / META_FILENAME}?mode=ro", uri=True)
            self._columns = self._check_schema()
        except BaseException:
            self.close()
            raise
        self._zstore = LocalStore(self.root, read_only=True)
        self._arrays: dict[str, zarr.Array] = {}

    def close(self) -> None:
        if getattr(self, "_db", None) is not None:
            self._db.close()
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def __enter__(self) -> LocalSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        try:
            return self._db.execute(sql, args).fetchall()
        except sqlite3.Error as exc:
            raise NotAStore(f"{self.root / META_FILENAME}: {exc}") from exc

    def _check_schema(self) -> dict[str, set[str]]:
        (version,) = self._query("PRAGMA user_version")[0]
        if version > _SCHEMA_VERSION:
            raise NotAStore(f"{self.root} has schema version {version}, newer than this migration knows")
        columns = {t: {r[1] for r in self._query(f"PRAGMA table_info({t})")} for t in ("maps", "heads", "commits")}
        if not all(columns.values()):
            raise NotAStore(f"{self.root / META_FILENAME} lacks the store's tables")
        if "intents" in {r[0] for r in self._query("SELECT name FROM sqlite_master WHERE type = 'table'")}:
            ((pending,),) = self._query("SELECT count(*) FROM intents")
            if pending:  # writes the store has not finished: a server finishes them when it opens the store
                raise NotAStore(
                    f"store {self.root} has {pending} write(s) not yet rolled forward: start nmp-server on it once "
                    "(it finishes them at open) and stop it, then migrate"
                )
        return columns

    def _column(self, table: str, name: str) -> str:
        """The column, or NULL in a store older than it (observations: schema 2, delta_bytes: 4)."""
        return name if name in self._columns[table] else "NULL"

    def maps(self) -> dict[str, MapConfig]:
        return {m: MapConfig.model_validate_json(c) for m, c in self._query("SELECT map_id, config FROM maps")}

    def seq_range(self) -> tuple[int, int] | None:
        ((lo, hi),) = self._query("SELECT min(seq), max(seq) FROM commits")
        return None if lo is None else (lo, hi)

    def heads(self, map_id: str) -> list[tuple[TileKey, HeadRecord, int]]:
        rows = self._query(
            "SELECT tx, ty, version, etag, sha256, nbytes FROM heads WHERE map_id = ? ORDER BY ty, tx", (map_id,)
        )
        return [(TileKey(tx, ty), HeadRecord(v, etag, sha), n) for tx, ty, v, etag, sha, n in rows]

    def commit_log(self, map_id: str) -> list[tuple[Commit, str | None]]:
        """Every commit of the map, oldest first, with its idempotency key."""
        # The columns of metadata.COMMIT_COLUMNS (those an old store lacks read as NULL), then the key.
        rows = self._query(
            "SELECT seq, map_id, tx, ty, base_etag, etag, writer, time, sha256,"
            f" {self._column('commits', 'observations')}, {self._column('commits', 'delta_bytes')}, idempotency_key"
            " FROM commits WHERE map_id = ? ORDER BY seq",
            (map_id,),
        )
        return [(metadata.commit_from_row(row[:-1]), row[-1]) for row in rows]

    def versions(self, map_id: str, key: TileKey) -> list[tuple[int, TileVersion]]:
        if "versions" not in {r[0] for r in self._query("SELECT name FROM sqlite_master WHERE type = 'table'")}:
            return []  # a store from before history
        rows = self._query(
            "SELECT version, etag, sha256, payload FROM versions WHERE map_id = ? AND tx = ? AND ty = ?"
            " ORDER BY version",
            (map_id, key.tx, key.ty),
        )
        return [
            (v, TileVersion(bytes(payload) or self._object(map_id, key, etag), etag, sha))
            for v, etag, sha, payload in rows
        ]

    def _object(self, map_id: str, key: TileKey, etag: str) -> bytes:
        """The payload of a kept version that schema 5 keeps as a version object (empty if unreadable:
        its SHA-256 check then reports it)."""
        path = self.root / OBJECTS_DIR / map_id / f"{key.tx}.{key.ty}.{object_stem(etag)}{ZSTD_SUFFIX}"
        try:
            return zstandard.ZstdDecompressor().decompress(path.read_bytes(), max_output_size=64 << 20)
        except (OSError, zstandard.ZstdError):
            return b""

    def kept_versions(self, map_id: str) -> list[tuple[int, int, int, str, str]]:
        """``(tx, ty, version, etag, sha256)`` of every kept version, as the target's ``kept_versions``."""
        if "versions" not in {r[0] for r in self._query("SELECT name FROM sqlite_master WHERE type = 'table'")}:
            return []
        return self._query(
            "SELECT tx, ty, version, etag, sha256 FROM versions WHERE map_id = ? ORDER BY tx, ty, version", (map_id,)
        )

    def chunk(self, map_id: str, key: TileKey) -> bytes | None:
        """The stored zstd bytes of the tile's head: its staged file while the head names one, else the chunk."""
        rows = self._query(
            f"SELECT {self._column('heads', 'source')} FROM heads WHERE map_id = ? AND tx = ? AND ty = ?",
            (map_id, key.tx, key.ty),
        )
        if rows and rows[0][0] is not None:
            try:
                return (self.root / PENDING_DIR / rows[0][0]).read_bytes()
            except FileNotFoundError:
                pass  # renamed over its chunk already
        array = self._arrays.get(map_id)
        if array is None:
            array = self._arrays[map_id] = zarr.open_array(store=self._zstore, path=f"{map_id}/{ARRAY_NAME}", mode="r")
        chunk_key = array.metadata.encode_chunk_key((0, key.ty + OFFSET, key.tx + OFFSET))
        try:
            return (self.root / map_id / ARRAY_NAME / chunk_key).read_bytes()
        except FileNotFoundError:
            return None


def _sha256_of_chunk(chunk: bytes, nbytes: int) -> str | None:
    """SHA-256 of the payload a stored chunk decodes to; None if it is not a zstd frame of ``nbytes`` bytes."""
    try:
        data = zstandard.ZstdDecompressor().decompress(chunk, max_output_size=nbytes)
    except zstandard.ZstdError:
        return None
    return hashlib.sha256(data).hexdigest() if len(data) == nbytes else None


@dataclass
class Summary:
    maps: int = 0
    tiles: int = 0
    copied: int = 0
    versions: int = 0
    commits: int = 0
    bytes: int = 0
    claimed: bool = False  # the target's maps are claimed for this import: a rerun needs --resume
    problems: list[str] = field(default_factory=list)

    def line(self, seconds: float) -> str:
        return (
            f"maps {self.maps}, tiles {self.tiles} ({self.copied} copied, {self.tiles - self.copied} already there"
            f" or not copied), versions {self.versions}, commits {self.commits}, {self.bytes / 2**20:.2f} MiB copied,"
            f" {seconds:.1f} s"
        )


def _bar(total: int, desc: str, show: bool) -> tqdm:
    return tqdm(total=total, desc=desc, unit="tile", file=sys.stderr, disable=not show, dynamic_ncols=True)


def _tiles_of(commits: list[tuple[Commit, str | None]]) -> dict[TileKey, list[tuple[Commit, str | None]]]:
    by_tile: dict[TileKey, list[tuple[Commit, str | None]]] = defaultdict(list)
    for c in commits:
        by_tile[TileKey(c[0].tx, c[0].ty)].append(c)
    return by_tile


def migrate(
    source: LocalSource,
    target: S3PostgresTileStore,
    bucket: ObjectStore,
    summary: Summary,
    *,
    resume: bool,
    progress: bool = False,
) -> None:
    """Copy every map of ``source`` into ``target`` and verify it, counting into ``summary``.

    ``bucket``: zarr-python's own view of the target's bucket (its own S3 client), for reading every
    tile back as any zarr reader would.

    Target failures (:class:`~server.errors.NmpServerError`) propagate: what was imported stays, tile by
    tile, for ``resume``.  Source problems and verification mismatches are listed in ``summary.problems``.
    """
    configs = source.maps()
    summary.maps = len(configs)
    if not configs:
        return
    offset = target.begin_import(configs, source=str(source.root), seq_range=source.seq_range(), resume=resume)
    summary.claimed = True
    plan = {m: source.heads(m) for m in sorted(configs)}
    logs = {m: source.commit_log(m) for m in plan}
    summary.tiles = sum(len(h) for h in plan.values())
    unheaded = {m: set(_tiles_of(logs[m])) - {k for k, _, _ in plan[m]} for m in plan}
    for m, keys in unheaded.items():
        for k in sorted(keys, key=lambda k: (k.ty, k.tx)):
            summary.problems.append(f"map {m!r} tile ({k.tx}, {k.ty}): commits in the source but no head; not copied")
    not_copied: set[tuple[str, TileKey]] = set()
    with _bar(summary.tiles, "copy", progress) as bar:
        for map_id, heads in plan.items():
            by_tile = _tiles_of(logs[map_id])
            for key, head, nbytes in heads:
                tile = _read_source_tile(source, map_id, key, head, nbytes, by_tile.get(key, []))
                if isinstance(tile, str):
                    summary.problems.append(tile)
                    not_copied.add((map_id, key))
                elif target.import_tile(
                    map_id,
                    key,
                    head=head,
                    nbytes=nbytes,
                    chunk=tile.chunk,
                    versions=tile.versions,
                    commits=tile.commits,
                    seq_offset=offset,
                ):
                    summary.copied += 1
                    summary.bytes += len(tile.chunk) + sum(len(v.data) for _, v in tile.versions)
                bar.update(1)
    with _bar(summary.tiles, "verify", progress) as bar:
        for map_id, heads in plan.items():
            found = _verify_map(source, target, bucket, map_id, heads, logs[map_id], offset, not_copied, bar)
            summary.problems += found
            summary.versions += len(target.kept_versions(map_id))
            summary.commits += len(logs[map_id])
            if not found and not any(m == map_id for m, _ in not_copied) and not unheaded[map_id]:
                target.finish_import(map_id)


def _read_source_tile(
    source: LocalSource,
    map_id: str,
    key: TileKey,
    head: HeadRecord,
    nbytes: int,
    commits: list[tuple[Commit, str | None]],
) -> SourceTile | str:
    """The tile, read and checked against its head (kept versions against their SHA-256s), or why it is
    not copied: a corrupt or missing chunk is reported, never copied silently."""
    where = f"map {map_id!r} tile ({key.tx}, {key.ty})"
    chunk = source.chunk(map_id, key)
    if chunk is None:
        return f"{where}: the source has a head ({head.etag}) but no chunk; not copied"
    sha = _sha256_of_chunk(chunk, nbytes)
    if sha != head.sha256:
        shown = "is not a zstd frame of the tile's size" if sha is None else f"decodes to SHA-256 {sha[:12]}…"
        return (
            f"{where}: the source chunk {shown}, but its head {head.etag} is {head.sha256[:12]}… (corrupt); not copied"
        )
    versions = source.versions(map_id, key)
    for n, v in versions:
        if hashlib.sha256(v.data).hexdigest() != v.sha256:
            return f"{where}: kept version {n} ({v.etag}) does not match its SHA-256 (corrupt); not copied"
    return SourceTile(key, head, nbytes, chunk, versions, commits)


def _verify_map(
    source: LocalSource,
    target: S3PostgresTileStore,
    bucket: ObjectStore,
    map_id: str,
    heads: list[tuple[TileKey, HeadRecord, int]],
    commits: list[tuple[Commit, str | None]],
    offset: int,
    not_copied: set[tuple[str, TileKey]],
    bar: tqdm,
) -> list[str]:
    """Every tile read back (the target's read path, and plain zarr from the bucket), commits and versions
    compared with the source: the mismatches."""
    problems: list[str] = []
    array = zarr.open_array(store=bucket, path=f"{map_id}/{ARRAY_NAME}", mode="r")
    t, off = array.attrs["nmp"]["tile_cells"], array.attrs["nmp"]["tile_origin_offset"]
    for key, head, _ in heads:
        bar.update(1)
        if (map_id, key) in not_copied:
            continue
        where = f"map {map_id!r} tile ({key.tx}, {key.ty})"
        got = target.read(map_id, key, zstd=False)
        if got is None:
            problems.append(f"{where}: missing in the target")
            continue
        if got.etag != head.etag or hashlib.sha256(got.data).hexdigest() != head.sha256:
            problems.append(f"{where}: the target serves {got.etag}, the source's head is {head.etag}")
        i0, j0 = (key.ty + off) * t, (key.tx + off) * t
        plain = np.ascontiguousarray(array[:, i0 : i0 + t, j0 : j0 + t], dtype="<f2").tobytes()
        if hashlib.sha256(plain).hexdigest() != head.sha256:
            problems.append(f"{where}: zarr-python reads other bytes from the bucket than the source's head")
    skipped = {k for m, k in not_copied if m == map_id}
    expected = [(replace_seq(c, offset), idem) for c, idem in commits if TileKey(c.tx, c.ty) not in skipped]
    got_log = target.commit_log(map_id)
    if len(got_log) != len(expected):
        problems.append(f"map {map_id!r}: {len(got_log)} commits in the target, {len(expected)} in the source")
    elif got_log and got_log[-1][0].seq != expected[-1][0].seq:
        problems.append(f"map {map_id!r}: last seq {got_log[-1][0].seq} in the target, {expected[-1][0].seq} expected")
    for (a, ia), (b, ib) in zip(got_log, expected, strict=False):
        if a != b or ia != ib:
            problems.append(f"map {map_id!r}: commit seq {b.seq} differs in the target ({a!r} vs {b!r})")
            break
    want_versions = [v for v in source.kept_versions(map_id) if TileKey(v[0], v[1]) not in skipped]
    got_versions = [tuple(v) for v in target.kept_versions(map_id)]
    if got_versions != [tuple(v) for v in want_versions]:
        problems.append(
            f"map {map_id!r}: {len(got_versions)} kept versions in the target, {len(want_versions)} in the source"
            " (or they differ)"
        )
    return problems


def replace_seq(commit: Commit, offset: int) -> Commit:
    return commit if offset == 0 else commit.model_copy(update={"seq": commit.seq + offset})


# -- the command ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nmp-server migrate",
        description="Copy a local store (every map, tile, ETag, kept version and commit) into the scale-out backend"
        " (an S3 bucket + PostgreSQL) and verify it tile by tile. Exit 0: everything verified; 1: mismatches (listed);"
        " 2: nothing done (not a store, a server runs on it, the target unreachable or not empty). Unset options"
        " fall back to NMP_SERVER_* (S3 keys: NMP_SERVER_S3_ACCESS_KEY/SECRET_KEY or AWS_*).",
    )
    p.add_argument("--from", dest="source", metavar="DIR", required=True, type=Path, help="the local store's directory")
    p.add_argument(
        "--to", dest="target", metavar="s3://BUCKET", required=True, help="s3://BUCKET: the scale-out store's bucket"
    )
    p.add_argument("--s3-url", help="the S3 endpoint URL (default NMP_SERVER_S3_URL)")
    p.add_argument("--database-url", help="PostgreSQL URL of the scale-out metadata (default NMP_SERVER_DATABASE_URL)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted migration of this same source: tiles already there are kept, all is verified",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    return p


def _bucket_of(target: str) -> str:
    if not target.startswith("s3://") or not target[5:].strip("/"):
        raise NotAStore(f"--to must be s3://BUCKET, not {target!r}")
    bucket, _, prefix = target[5:].partition("/")
    if prefix.strip("/"):
        raise NotAStore(
            f"--to {target}: the scale-out backend keeps a map's Zarr hierarchy at the bucket's root;"
            " a prefix inside the bucket is not supported"
        )
    return bucket


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    given = {"backend": "s3", "s3_url": args.s3_url, "database_url": args.database_url}
    try:
        given["s3_bucket"] = _bucket_of(args.target)
        settings = ServerSettings(**{k: v for k, v in given.items() if v is not None})
        if missing := settings.missing_for_backend():
            raise NotAStore(f"the target needs {', '.join(missing)}")
        source = LocalSource(args.source)
    except NotAStore as exc:
        print(f"nmp-server migrate: {exc}", file=sys.stderr)
        return 2
    from nmp.server.storage import open_store

    started = time.monotonic()
    summary = Summary()
    with source:
        try:
            with open_store(settings) as target:
                from nmp.server.storage.s3_postgres import open_bucket

                access_key, secret_key = settings.s3_credentials()
                s3 = open_bucket(
                    settings.s3_url,
                    settings.s3_bucket,
                    region=settings.s3_region,
                    access_key=access_key,
                    secret_key=secret_key,
                    timeout_s=settings.storage_timeout_s,
                )
                bucket = ObjectStore(s3, read_only=True)
                migrate(source, target, bucket, summary, resume=args.resume, progress=args.progress)  # type: ignore[arg-type]
        except MapConfigConflict as exc:
            print(f"nmp-server migrate: refused: {exc.detail}", file=sys.stderr)
            return 2
        except NmpServerError as exc:
            kind = "is unreachable" if isinstance(exc, StorageUnavailable) else "failed"
            hint = (
                "; what was copied is committed tile by tile: run again with --resume"
                if summary.claimed
                else "; nothing was claimed in the target"
            )
            print(f"nmp-server migrate: the target {kind}: {exc.detail}{hint}", file=sys.stderr)
            return 2
    print(summary.line(time.monotonic() - started))
    if summary.problems:
        print(f"NOT verified: {len(summary.problems)} problem(s):", file=sys.stderr)
        for problem in summary.problems:
            print(f"  {problem}", file=sys.stderr)
        return 1
    print("verified: every tile's SHA-256 and ETag, every commit and kept version match the source")
    return 0
