"""The scale-out :class:`TileStore`: immutable tile versions in S3; references and the commit log in PostgreSQL.

Several server processes (replicas, on any number of machines) share one bucket and one database;
docs/storage.md, "The scale-out backend (S3 + PostgreSQL)", has the protocol and why it is safe.
Every committed version of a tile is an object of its own, written once (``If-None-Match: *``) and
never modified; the bucket also holds exactly the Zarr layout of
:class:`~server.storage.zarr_store.ZarrTileStore` (same groups, array, attributes, codecs, one chunk
per tile: the *current* version, copied there), so zarr-python reads it straight from the bucket
(``zarr.storage.ObjectStore``)::

    <bucket>/zarr.json                            root group; attributes["nmp"] describe the layout
    <bucket>/<map_id>/zarr.json                   one group per map; attributes["nmp"]["config"]
    <bucket>/<map_id>/prior/zarr.json             the map layer's array
    <bucket>/<map_id>/prior/c/0/<cy>/<cx>         the current version's chunk (zstd); nmp-version, nmp-etag
    <bucket>/nmp-versions/<map_id>/<tx>.<ty>/<id> one immutable object per version (the zstd chunk bytes)

PostgreSQL holds ``maps``, ``heads`` (current version per tile: its version object ``object``, and
``source`` while that object is not yet copied to the chunk key), ``commits``, ``staged`` (version
objects written but not committed), ``versions`` (the kept history: references to version objects
with ETag, SHA-256 and size, never their bytes) and ``log_seqs`` (one commit sequence per map).
A write is two PostgreSQL transactions:

1. stage: one statement inserts the ``staged`` row and reads the head and the idempotency key's
   commit (the early check: a stale ``If-Match`` is a 412 before a megabyte is sent); then the zstd
   chunk is PUT, once, as a new version object;
2. commit: one transaction locks the head row (``SELECT … FOR UPDATE``; a create inserts it with
   ``ON CONFLICT DO NOTHING``), decides with :func:`~server.storage.base.decide_write`, moves the
   head to the new version object, deletes the ``staged`` row (a sweep that took it first makes the
   commit fail, nothing stored), references the version in ``versions``, PUTs the chunk key while it
   holds the row lock (the publish: an older version never lands over a newer one), then takes the
   map's next sequence number and appends the commit.  COMMIT.

A publish that failed (S3 down) leaves ``source`` set: readers read the version object, and any
replica rolls it forward (a read of a head committed more than ``publish_grace_s`` ago, the next
write, the sweep at open).  The sweep also deletes version objects that no row names.  Reads of a
version need no replica at all: :meth:`S3PostgresTileStore.version_location` hands out a
short-lived presigned GET URL of the version object.  A PostgreSQL or S3 failure is a 503
``storage_unavailable`` (or ``outcome_unknown`` when the COMMIT itself failed), within a few
seconds (connect, statement and S3 timeouts).  A database of the first layout (versions as bytea,
one global sequence) is upgraded in place at open: :meth:`S3PostgresTileStore.upgrade`.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, replace
from datetime import timedelta

import numcodecs.zstd
import numpy as np
import obstore
import psycopg
import psycopg_pool
import zarr
import zstandard
from obstore.exceptions import AlreadyExistsError
from obstore.store import S3Store
from zarr.storage import ObjectStore

from nmp.contract.api import Commit, MapConfig, Revocations, RevokedSubject, RevokedToken
from nmp.contract.geometry import TileKey
from nmp.server.errors import (
    InsufficientStorage,
    MapConfigConflict,
    NmpServerError,
    OutcomeUnknown,
    StorageError,
    StorageUnavailable,
    Unauthorized,
)
from nmp.server.storage import metadata
from nmp.server.storage.base import (
    HeadRecord,
    PendingWrite,
    TileHead,
    TileRange,
    TileVersion,
    WriteAuthority,
    WriteRequest,
    check_map_id,
    decide_write,
)
from nmp.server.storage.zarr_store import (
    ARRAY_NAME,
    LAYOUT,
    OFFSET,
    PENDING_DIR,
    _HeldTiles,
    create_map_nodes,
)

log = logging.getLogger(__name__)

VERSION_ATTRIBUTE = "nmp-version"  # S3 user metadata of a chunk object: the head version its bytes are
ETAG_ATTRIBUTE = "nmp-etag"  # ... and that version's ETag (a chunk of an aborted commit has another one)
SHA256_ATTRIBUTE = "nmp-sha256"  # S3 user metadata of a version object: the SHA-256 of the payload it decodes to
VERSIONS_DIR = "nmp-versions"  # <bucket>/nmp-versions/<map>/<tx>.<ty>/<id>: one immutable object per version
# What a presigned GET of a version object answers with (set when the object is written, never changed).
_VERSION_OBJECT_ATTRIBUTES = {
    "Content-Type": "application/octet-stream",
    "Cache-Control": "public, max-age=31536000, immutable",
}

# nmp_schema.version stays 1 (the tables' generation); nmp_layout.version says how tile bytes are kept:
# 1 (implied when nmp_layout is missing): payloads as bytea in ``versions``, one global ``log_seq`` row;
# 2: version objects in the bucket, references in ``versions``, one sequence per map (``log_seqs``).
_SCHEMA_VERSION = 1
_LEAVING_AT_ONCE = 64  # identity objects queued for the background thread at most (a later read asks again)
_LAYOUT_VERSION = 2
_SCHEMA = """
CREATE TABLE IF NOT EXISTS nmp_schema (id integer PRIMARY KEY CHECK (id = 1), version integer NOT NULL);
CREATE TABLE IF NOT EXISTS nmp_layout (id integer PRIMARY KEY CHECK (id = 1), version integer NOT NULL);
CREATE TABLE IF NOT EXISTS maps (map_id text PRIMARY KEY, config text NOT NULL, created double precision NOT NULL);
CREATE TABLE IF NOT EXISTS heads (
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    version bigint NOT NULL, etag text NOT NULL, sha256 text NOT NULL, nbytes integer NOT NULL,
    source text, committed double precision NOT NULL, object text, identity boolean NOT NULL DEFAULT false,
    PRIMARY KEY (map_id, ty, tx)
);
CREATE INDEX IF NOT EXISTS heads_by_source ON heads (source) WHERE source IS NOT NULL;
CREATE TABLE IF NOT EXISTS commits (
    seq bigint NOT NULL,
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    base_etag text, etag text NOT NULL, writer text NOT NULL, time double precision NOT NULL,
    sha256 text NOT NULL, idempotency_key text, observations text, delta_bytes integer,
    PRIMARY KEY (map_id, seq)
);
CREATE INDEX IF NOT EXISTS commits_by_tile ON commits (map_id, tx, ty, seq);
CREATE INDEX IF NOT EXISTS commits_by_writer ON commits (map_id, writer, seq);
CREATE UNIQUE INDEX IF NOT EXISTS commits_by_idempotency_key
    ON commits (map_id, tx, ty, idempotency_key) WHERE idempotency_key IS NOT NULL;
CREATE TABLE IF NOT EXISTS log_seqs (map_id text PRIMARY KEY, seq bigint NOT NULL);
CREATE TABLE IF NOT EXISTS staged (name text PRIMARY KEY, created timestamptz NOT NULL DEFAULT now());
CREATE TABLE IF NOT EXISTS versions (
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    version bigint NOT NULL, etag text NOT NULL, sha256 text NOT NULL, nbytes integer, object text,
    identity boolean NOT NULL DEFAULT false,
    PRIMARY KEY (map_id, tx, ty, version)
);
CREATE INDEX IF NOT EXISTS versions_by_etag ON versions (map_id, tx, ty, etag);
"""
# A database of layout 1 gets what layout 2 adds; its payloads move to the bucket in upgrade() (no
# lock held across it).  Every map's sequence continues after the global one, so every ``after=``
# cursor a client holds stays valid; dropping ``log_seq`` makes a server of layout 1 still running on
# this database fail its writes (503) instead of writing bytes into ``versions``.
_UPGRADE_TO_LAYOUT_2 = """
ALTER TABLE heads ADD COLUMN IF NOT EXISTS object text,
    ADD COLUMN IF NOT EXISTS identity boolean NOT NULL DEFAULT false;
ALTER TABLE versions ADD COLUMN IF NOT EXISTS nbytes integer, ADD COLUMN IF NOT EXISTS object text,
    ADD COLUMN IF NOT EXISTS identity boolean NOT NULL DEFAULT false,
    ALTER COLUMN payload DROP NOT NULL;
ALTER TABLE commits DROP CONSTRAINT IF EXISTS commits_pkey;
ALTER TABLE commits ADD PRIMARY KEY (map_id, seq);
DROP INDEX IF EXISTS commits_by_map;
CREATE TABLE log_seqs (map_id text PRIMARY KEY, seq bigint NOT NULL);
INSERT INTO log_seqs (map_id, seq) SELECT map_id, (SELECT seq FROM log_seq WHERE id = 1) FROM maps;
DROP TABLE log_seq;
"""
_DDL_LOCK = 0x6E6D7000  # pg_advisory_xact_lock key: one replica at a time creates or checks the schema
# The revocation list every replica shares (server/auth.py SharedRevocationList); made at every open.
_REVOCATION_SCHEMA = """
CREATE TABLE IF NOT EXISTS revoked_tokens (
    jti text PRIMARY KEY, expires_at double precision, revoked_at double precision NOT NULL, reason text
);
CREATE TABLE IF NOT EXISTS revoked_subjects (
    subject text PRIMARY KEY, before double precision NOT NULL, reason text
);
"""
# A write's commit holds this subject's lock shared, a revocation exclusive: a revocation waits for the
# commits that checked before it, and every commit after it sees it.
_SUBJECT_LOCK_SQL = "hashtext('nmp-subject:' || %s)"
_HEAD_COLUMNS = "version, etag, sha256, source, committed, object"


@dataclass(frozen=True)
class SweepReport:
    """What opening the store finished or removed for replicas that stopped mid-write."""

    heads_published: int = 0  # committed heads whose staged object was copied to the chunk key
    abandoned_removed: int = 0  # staged rows (and objects) of writes that never committed, past the grace
    orphans_removed: int = 0  # staged or version objects that no head, version or staged row names
    versions_upgraded: int = 0  # tiles whose bytea payloads moved to version objects (a layout-1 database)


@dataclass(frozen=True)
class _Head:
    version: int
    etag: str
    sha256: str
    source: str | None  # the version object not yet copied to the chunk key (see _object_key); None: published
    committed: float  # the writer's clock, seconds since the epoch
    object: str | None = None  # the version object holding these bytes; None: a layout-1 head not upgraded yet

    @property
    def record(self) -> HeadRecord:
        return HeadRecord(self.version, self.etag, self.sha256)


@dataclass(frozen=True)
class _Object:
    data: bytes
    version: int | None  # the chunk's VERSION_ATTRIBUTE; None if it has none (written by another tool)
    etag: str | None = None  # the chunk's ETAG_ATTRIBUTE (written since layout 2)


class _Settled(Exception):
    """The early check (before staging) already decided a write: an idempotent replay's outcome."""

    def __init__(self, outcome: tuple[TileVersion, bool]) -> None:
        super().__init__("settled before staging")
        self.outcome = outcome


def _identity_key(name: str) -> str:
    """The identity object beside version object ``name``: the payload itself, for clients that want no coding."""
    return f"{name}.identity"


def _object_key(name: str) -> str:
    """The bucket key of a staged or version object as ``staged``, ``heads`` and ``versions`` name it.

    Layout 2 names version objects by their whole key (under ``nmp-versions/``); a layout-1 database
    named staged objects by their file name under ``nmp-pending/`` (its unfinished writes, swept).
    """
    return name if name.startswith(f"{VERSIONS_DIR}/") else f"{PENDING_DIR}/{name}"


class _Locations:
    """(map, tile, ETag) → the key of that version's object, and whether its identity object was made.

    Both immutable once true, so never stale; bounded (least recently used goes first).  A version
    dropped from the history answers 404 at the bucket, as a URL signed for it before would.
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        self._keys: OrderedDict[tuple[str, int, int, str], tuple[str, bool]] = OrderedDict()
        self._capacity = capacity
        self._lock = threading.Lock()

    def get(self, map_id: str, key: TileKey, etag: str, *, zstd: bool = True) -> str | None:
        """The object to send for that coding (zstd: the version object; identity: its identity object, if made)."""
        with self._lock:
            found = self._keys.get((map_id, key.tx, key.ty, etag))
            if found is None:
                return None
            self._keys.move_to_end((map_id, key.tx, key.ty, etag))
        name, identity = found
        return name if zstd else _identity_key(name) if identity else None

    def put(self, map_id: str, key: TileKey, etag: str, name: str, *, identity: bool = False) -> None:
        with self._lock:
            self._keys[(map_id, key.tx, key.ty, etag)] = (name, identity)
            if len(self._keys) > self._capacity:
                self._keys.popitem(last=False)


class AnswerTimeout(psycopg.OperationalError, TimeoutError):
    """PostgreSQL did not answer within the client's own bound; the connection was closed."""


class BoundedConnection(psycopg.Connection):
    """A connection that waits at most ``answer_timeout_s`` for each answer of PostgreSQL.

    ``statement_timeout`` and ``lock_timeout`` are the server's: a frozen server (SIGSTOP, a paused
    VM, a host swapping) enforces neither, and its kernel keeps the TCP connection alive, so TCP
    keepalives never fire.  This bound is the client's: past it the connection is closed and
    :class:`AnswerTimeout` raised.  The server rolls back the open transaction when it runs again
    and reads the end of the connection, unless the COMMIT was already sent: then the write may
    land, which the commit path reports as ``outcome_unknown`` (a retry with the Idempotency-Key
    finds it).  Needs psycopg >= 3.3 (``Connection.wait(timeout=)``).
    """

    answer_timeout_s: float | None = None

    def wait(self, gen, interval: float = 0.1, timeout: float | None = None):  # type: ignore[override]
        bound = self.answer_timeout_s if timeout is None else timeout
        try:
            return super().wait(gen, interval=interval, timeout=bound)
        except psycopg.errors._WaitTimeout:  # raised by psycopg.waiting when ``timeout`` expires
            self.close()
            raise AnswerTimeout(f"PostgreSQL did not answer within {bound:g} s (connection closed)") from None


def _unavailable(exc: BaseException, doing: str) -> StorageError:
    """A PostgreSQL or S3 failure as the error a client can act on: 507 when the database is full, else 503."""
    if isinstance(exc, StorageError):
        return type(exc)(f"{doing}: {exc.detail}")
    if isinstance(exc, psycopg.errors.DiskFull):
        return InsufficientStorage(f"{doing}: the metadata database is out of space ({exc}); nothing was stored")
    return StorageUnavailable(f"{doing}: {type(exc).__name__}: {str(exc).strip()}")


def open_bucket(
    url: str, bucket: str, *, region: str, access_key: str | None, secret_key: str | None, timeout_s: float
) -> S3Store:
    """An obstore S3 client with short timeouts and few retries: an outage is a 503 in seconds, not a hang."""
    return S3Store(
        bucket,
        endpoint=url,
        region=region,
        access_key_id=access_key,
        secret_access_key=secret_key,
        skip_signature=access_key is None,
        virtual_hosted_style_request=False,  # path style: what MinIO, SeaweedFS and Ceph serve
        client_options={
            "allow_http": url.startswith("http://"),
            "timeout": f"{timeout_s}s",
            "connect_timeout": f"{min(timeout_s, 2.0)}s",
        },
        retry_config={
            "max_retries": 2,
            "backoff": {"init_backoff": timedelta(milliseconds=50), "max_backoff": timedelta(seconds=1), "base": 2},
            "retry_timeout": timedelta(seconds=timeout_s),
        },
    )


class S3PostgresTileStore(metadata.SqlTileStore):
    """Zarr v3 chunks in S3 + PostgreSQL metadata; any number of replicas on one bucket and database.

    ``worker=True`` skips the sweep at open (a parent process of ``--workers`` did it).  The timeouts
    bound every PostgreSQL statement (and lock wait) and every S3 request, retries included.
    """

    PARAM = "%s"  # psycopg's format paramstyle

    def __init__(
        self,
        *,
        s3_url: str,
        bucket: str,
        database_url: str,
        region: str = "us-east-1",
        access_key: str | None = None,
        secret_key: str | None = None,
        zstd_level: int = 3,
        history_versions: int = 8,
        worker: bool = False,
        decoded_cache_bytes: int = 128 << 20,
        timeout_s: float = 5.0,
        pool_size: int = 16,
        publish_grace_s: float = 2.0,
        abandoned_grace_s: float = 600.0,
        presign_reads: bool = False,
        presign_ttl_s: float = 300.0,
        public_s3_url: str | None = None,
    ) -> None:
        super().__init__(history_versions=history_versions)
        self.bucket = bucket
        # version_location: presigned GET URLs of version objects, valid this long, for the bucket as
        # clients reach it (``public_s3_url``; default ``s3_url``).  Off: the app serves every read.
        self.presign_reads = presign_reads
        self.presign_ttl_s = presign_ttl_s
        self._locations = _Locations()
        # With presigned reads a write also leaves its identity object (its payload), PUT beside the version
        # object in this pool, so no version's identity GET comes to a replica; versions written before
        # (or imported) get theirs from one background thread (_leave_identity_soon), each version once.
        self._beside: ThreadPoolExecutor | None = (
            ThreadPoolExecutor(pool_size, thread_name_prefix="nmp-s3-identity-put") if presign_reads else None
        )
        self._leaver: ThreadPoolExecutor | None = ThreadPoolExecutor(1, thread_name_prefix="nmp-s3-identity")
        self._leaving: set[tuple[str, TileKey, str]] = set()
        self._leaving_lock = threading.Lock()
        self._zstd_level = zstd_level
        self._held = _HeldTiles(decoded_cache_bytes)
        self.publish_grace_s = publish_grace_s  # a reader leaves a fresh head's publish to its writer this long
        self.abandoned_grace_s = abandoned_grace_s  # a staged, uncommitted write is abandoned after this long
        self._configs: dict[str, MapConfig] = {}
        self._arrays: dict[str, zarr.Array] = {}
        self._codecs: dict[str, numcodecs.zstd.Zstd] = {}
        self.recovery = SweepReport()
        self._s3 = open_bucket(
            s3_url, bucket, region=region, access_key=access_key, secret_key=secret_key, timeout_s=timeout_s
        )
        self._zstore = ObjectStore(self._s3)
        # Signing is local (no request): a second client only to sign for the address clients use.
        self._signer = (
            self._s3
            if public_s3_url in (None, s3_url)
            else open_bucket(
                public_s3_url, bucket, region=region, access_key=access_key, secret_key=secret_key, timeout_s=timeout_s
            )
        )
        self._legacy_payloads = False  # versions still has layout 1's payload column (upgrade() not finished)
        ms = int(timeout_s * 1000)
        self._database_url = database_url
        # The server's own timeouts end a statement (or lock wait) after ``timeout_s``; the client's
        # (BoundedConnection, a second later) also holds while the server is frozen and enforces nothing.
        self.answer_timeout_s = timeout_s + 1.0
        self._connect_kwargs = {
            "autocommit": True,  # a transaction is always explicit: ``conn.transaction()``
            "connect_timeout": max(1, math.ceil(min(timeout_s, 3.0))),
            "options": f"-c statement_timeout={ms} -c lock_timeout={ms}"
            f" -c idle_in_transaction_session_timeout={4 * ms}",
            # A peer that vanished (no RST): idle connections are probed, unacknowledged data ends them.
            "keepalives": 1,
            "keepalives_idle": max(1, math.ceil(timeout_s)),
            "keepalives_interval": 1,
            "keepalives_count": 3,
            "tcp_user_timeout": int(self.answer_timeout_s * 1000),
        }
        self._probe_lock = threading.Lock()
        self._probe_conn: BoundedConnection | None = None  # the health check's own connection
        self._pool = psycopg_pool.ConnectionPool(
            database_url,
            min_size=1,
            max_size=pool_size,
            timeout=timeout_s,  # waiting for a connection (the database down or every connection busy)
            # A connection lost in an outage is retried with a doubling delay; give up soon, so the pool
            # is not left in a 30 s back-off when the database is back: a request's wait grows it anew.
            reconnect_timeout=2 * timeout_s,
            connection_class=BoundedConnection,
            kwargs=self._connect_kwargs,
            configure=self._bound_answers,
            open=False,
            name="nmp-s3-postgres",
        )
        try:
            self._pool.open()
            self._open_schema()
            if not worker:
                self.recovery = self.sweep()
        except BaseException:
            self.close()
            raise
        if self.recovery != SweepReport():
            log.warning("bucket %s: finished or removed writes of stopped replicas: %s", bucket, self.recovery)

    @property
    def durable(self) -> bool:
        return True

    @property
    def _identity_at_write(self) -> bool:
        """Whether a write leaves its identity object beside its version object (with presigned reads)."""
        return self._beside is not None

    def close(self) -> None:
        with self._leaving_lock:
            leaver, self._leaver = self._leaver, None
        if leaver is not None:
            leaver.shutdown(wait=True)  # at most _LEAVING_AT_ONCE PUTs, each within the S3 timeout
        if self._beside is not None:
            self._beside.shutdown(wait=True)  # the writes' own: each within the S3 timeout
        self._pool.close()
        with self._probe_lock:
            if self._probe_conn is not None:
                self._probe_conn.close()

    def _bound_answers(self, conn: psycopg.Connection) -> None:
        if isinstance(conn, BoundedConnection):
            conn.answer_timeout_s = self.answer_timeout_s

    def health_checks(self) -> dict[str, Callable[[], object]]:
        return {"database": self._check_database, "object_store": self._check_bucket}

    def _check_database(self) -> None:
        """``SELECT 1`` on a connection of its own: a pool busy with requests is not a sick database."""
        with self._probe_lock:
            try:
                if self._probe_conn is None or self._probe_conn.closed:
                    self._probe_conn = BoundedConnection.connect(self._database_url, **self._connect_kwargs)
                    self._probe_conn.answer_timeout_s = min(self.answer_timeout_s, 2.0)
                self._probe_conn.execute("SELECT 1")
            except psycopg.Error as exc:
                if self._probe_conn is not None:
                    self._probe_conn.close()
                    self._probe_conn = None
                if isinstance(exc, TimeoutError | psycopg.errors.ConnectionTimeout):
                    raise TimeoutError(f"PostgreSQL: {exc}") from exc
                raise

    def _check_bucket(self) -> None:
        try:
            obstore.head(self._s3, "zarr.json")  # the root group's node: always there
        except FileNotFoundError:
            pass  # the bucket answered

    # -- PostgreSQL and S3, with their failures converted at this boundary ---------------------

    @contextmanager
    def _connection(self, doing: str) -> Iterator[psycopg.Connection]:
        try:
            with self._pool.connection() as conn:
                yield conn
        except NmpServerError:
            raise
        except psycopg.Error as exc:  # psycopg_pool.PoolTimeout is one too
            raise _unavailable(exc, doing) from exc

    def _query(self, sql: str, args: tuple = (), doing: str = "metadata query failed") -> list[tuple]:
        with self._connection(doing) as conn:
            return conn.execute(sql, args).fetchall()

    def _read(self, sql: str, args: tuple = ()) -> list[tuple]:
        return self._query(sql, args)  # any pooled connection: autocommit, so it sees the last COMMIT

    def _get_object(self, key: str, doing: str) -> _Object | None:
        try:
            got = obstore.get(self._s3, key)
            data = bytes(got.bytes())
        except FileNotFoundError:
            return None
        except Exception as exc:  # obstore's errors, timeouts included
            raise _unavailable(exc, doing) from exc
        version = got.attributes.get(VERSION_ATTRIBUTE)
        etag = got.attributes.get(ETAG_ATTRIBUTE)
        return _Object(data, None if version is None else int(version), None if etag is None else str(etag))

    def _put_object(
        self, key: str, data: bytes, doing: str, *, version: int | None = None, etag: str | None = None
    ) -> None:
        """PUT a chunk key (overwritten: the current version's copy), with the head version it holds."""
        attributes = {} if version is None else {VERSION_ATTRIBUTE: str(version)}
        if etag is not None:
            attributes[ETAG_ATTRIBUTE] = etag
        try:
            obstore.put(self._s3, key, data, attributes=attributes)
        except Exception as exc:
            raise _unavailable(exc, doing) from exc

    def _create_version_object(self, key: str, chunk: bytes, sha256: str, doing: str, *, zstd: bool = True) -> bool:
        """Write a version object once (``If-None-Match: *``); False if ``key`` exists already.

        Nothing ever overwrites a version object: a second write of the same key fails at S3, so an
        acknowledged version's bytes can only change by a hand outside the server (which reads detect:
        the object's SHA-256 is checked against the row that names it).  A zstd object is served with
        ``Content-Encoding: zstd``, as the app's own zstd version URL is (obstore reads the bytes as stored).
        """
        attributes = {**_VERSION_OBJECT_ATTRIBUTES, SHA256_ATTRIBUTE: sha256}
        if zstd:
            attributes["Content-Encoding"] = "zstd"
        try:
            obstore.put(self._s3, key, chunk, mode="create", attributes=attributes)
        except AlreadyExistsError:
            return False
        except Exception as exc:
            raise _unavailable(exc, doing) from exc
        return True

    def _version_bytes(self, map_id: str, key: str, sha256: str, doing: str) -> bytes:
        """The stored (zstd) bytes of version object ``key``, checked: they decode to the payload ``sha256`` names."""
        got = self._get_object(key, doing)
        if got is None:
            raise StorageError(f"{doing}: version object {key} is gone")
        if hashlib.sha256(self._decode(map_id, got.data)).hexdigest() != sha256:
            raise StorageError(f"{doing}: version object {key} does not hold the bytes its row names (sha256)")
        return got.data

    def _delete_object(self, key: str) -> bool:
        """Best effort: an object left behind is found by the next sweep."""
        try:
            obstore.delete(self._s3, key)
            return True
        except Exception as exc:
            log.info("could not delete %s from bucket %s (the next sweep will): %s", key, self.bucket, exc)
            return False

    # -- opening -------------------------------------------------------------------------------

    def _open_schema(self) -> None:
        """Tables and the root group, under an advisory lock: replicas may open at the same moment."""
        with self._connection("opening the metadata database failed") as conn, conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_DDL_LOCK,))
            exists = conn.execute("SELECT to_regclass('nmp_schema') IS NOT NULL").fetchone()[0]
            row = conn.execute("SELECT version FROM nmp_schema").fetchone() if exists else None
            if row is not None and row[0] > _SCHEMA_VERSION:
                raise StorageError(
                    f"the metadata database has schema version {row[0]}, expected at most {_SCHEMA_VERSION}"
                    " (written by a newer server?)"
                )
            layout = None if row is None else 1
            if conn.execute("SELECT to_regclass('nmp_layout') IS NOT NULL").fetchone()[0]:
                layout = conn.execute("SELECT version FROM nmp_layout").fetchone()[0]
            if layout is not None and layout > _LAYOUT_VERSION:
                raise StorageError(
                    f"the metadata database has layout version {layout}, expected at most {_LAYOUT_VERSION}"
                    " (written by a newer server?)"
                )
            if layout == 1:
                log.warning("metadata database of layout 1: upgrading to layout %d", _LAYOUT_VERSION)
                conn.execute(_UPGRADE_TO_LAYOUT_2)
            if layout != _LAYOUT_VERSION:
                conn.execute(_SCHEMA)
                for table, version in (("nmp_schema", _SCHEMA_VERSION), ("nmp_layout", _LAYOUT_VERSION)):
                    conn.execute(
                        f"INSERT INTO {table} (id, version) VALUES (1, %s) ON CONFLICT (id) DO UPDATE SET version = %s",
                        (version, version),
                    )
            conn.execute(_REVOCATION_SCHEMA)
            self._legacy_payloads = self._has_payload_column(conn)
            self._open_root_group()

    def _has_payload_column_now(self) -> bool:
        with self._connection("reading the schema failed") as conn:
            return self._has_payload_column(conn)

    @staticmethod
    def _has_payload_column(conn: psycopg.Connection) -> bool:
        return (
            conn.execute(
                "SELECT 1 FROM information_schema.columns WHERE table_schema = current_schema()"
                " AND table_name = 'versions' AND column_name = 'payload'"
            ).fetchone()
            is not None
        )

    def _open_root_group(self) -> None:
        try:
            group = zarr.open_group(store=self._zstore, mode="a", zarr_format=3)
            if "nmp" not in group.attrs:
                group.attrs["nmp"] = {
                    "layout": LAYOUT,
                    "maps": f"one group per map, holding the array {ARRAY_NAME!r}",
                    "metadata": "PostgreSQL (tile versions and the commit log)",
                }
        except Exception as exc:
            raise _unavailable(exc, f"opening bucket {self.bucket!r} failed") from exc

    def sweep(self) -> SweepReport:
        """Finish what stopped replicas left: upgrade layout-1 tiles, publish every committed head whose chunk
        was not copied yet, delete the staged objects of dead writes and every object no row names.

        Safe while other replicas write: a publish holds the head row's lock and checks ``source``;
        an object is deleted only when, in one snapshot, no head, no kept version and no ``staged`` row
        names it (an object exists only after its row, and a commit swaps the row for the head atomically).
        """
        upgraded = self.upgrade()
        published = 0
        for map_id, tx, ty, source in self._query(
            "SELECT map_id, tx, ty, source FROM heads WHERE source IS NOT NULL", doing="sweep failed"
        ):
            if self.map_config(map_id) is not None and self._publish(map_id, TileKey(tx, ty), source, wait=False):
                published += 1
        abandoned = self._query(
            "DELETE FROM staged WHERE created < now() - make_interval(secs => %s) RETURNING name",
            (self.abandoned_grace_s,),
            doing="sweep failed",
        )
        for (name,) in abandoned:
            self._delete_object(_object_key(name))
        try:
            listed = [
                m["path"]
                for prefix in (PENDING_DIR, VERSIONS_DIR)
                for m in obstore.list(self._s3, prefix=f"{prefix}/").collect()
            ]
        except Exception as exc:
            raise _unavailable(exc, "sweep: listing staged objects failed") from exc
        # Rows name layout-1 staged objects by their name under nmp-pending/, version objects by their key
        # (an identity object goes with the version object it sits beside).
        names = [path.removeprefix(f"{PENDING_DIR}/") for path in listed]
        orphans = {
            name
            for (name,) in self._query(
                "SELECT n FROM unnest(%s::text[]) AS n EXCEPT SELECT name FROM staged"
                " EXCEPT SELECT source FROM heads WHERE source IS NOT NULL"
                " EXCEPT SELECT object FROM heads WHERE object IS NOT NULL"
                " EXCEPT SELECT object FROM versions WHERE object IS NOT NULL",
                ([name.removesuffix(".identity") for name in names],),
                doing="sweep failed",
            )
        }
        removed = sum(
            self._delete_object(_object_key(name)) for name in names if name.removesuffix(".identity") in orphans
        )
        return SweepReport(
            heads_published=published,
            abandoned_removed=len(abandoned),
            orphans_removed=removed,
            versions_upgraded=upgraded,
        )

    # -- upgrading a layout-1 database in place -----------------------------------------------

    def upgrade(self) -> int:
        """Move every bytea payload of a layout-1 database into a version object, tile by tile; tiles upgraded.

        Each tile in one transaction with its head row locked: every kept payload (checked against its
        SHA-256) is written as ``nmp-versions/<map>/<tx>.<ty>/v<version>`` (``If-None-Match: *``; an
        object a cut-off run left is checked instead), read back and checked, and only then does its row
        name it (and drop the payload); a head whose version was not kept gets its object from its staged
        object or chunk the same way.  Idempotent, safe while replicas of this layout write (theirs are
        layout-2 rows already) and on several replicas at once.  When no payload is left, the column goes.
        """
        if not self._legacy_payloads and not self._query("SELECT 1 FROM heads WHERE object IS NULL LIMIT 1"):
            return 0
        tiles = self._query(
            "SELECT map_id, tx, ty FROM heads WHERE object IS NULL"
            " UNION SELECT map_id, tx, ty FROM versions WHERE object IS NULL ORDER BY 1, 3, 2",
            doing="upgrading the metadata database failed",
        )
        done, failed = 0, 0
        for map_id, tx, ty in tiles:
            try:
                done += self.map_config(map_id) is not None and self._upgrade_tile(map_id, TileKey(tx, ty))
            except NmpServerError as exc:  # this tile stays as it is (readable as before); the others go on
                failed += 1
                log.error("upgrade: tile (%d, %d) of map %r not upgraded: %s", tx, ty, map_id, exc)
        if failed:
            log.error("upgrade: %d tiles not upgraded (retried at the next open); %d upgraded", failed, done)
        elif self._legacy_payloads:
            with self._connection("upgrading the metadata database failed") as conn, conn.transaction():
                conn.execute("SELECT pg_advisory_xact_lock(%s)", (_DDL_LOCK,))
                left = conn.execute(
                    "SELECT (SELECT count(*) FROM versions WHERE object IS NULL)"
                    " + (SELECT count(*) FROM heads WHERE object IS NULL)"
                ).fetchone()[0]
                if not left and self._has_payload_column(conn):
                    conn.execute("ALTER TABLE versions DROP COLUMN payload")
            if left:
                log.error("upgrade: %d rows still name no version object (a map without its array?)", left)
            else:
                self._legacy_payloads = False
                log.warning("metadata database upgraded to layout 2: %d tiles' versions moved to objects", done)
        return done

    def _upgrade_tile(self, map_id: str, key: TileKey) -> bool:
        """One tile of :meth:`upgrade`; False if there was nothing left to do (another replica did it)."""
        doing = f"upgrading tile {key} of map {map_id!r} to version objects"
        tile = (map_id, key.tx, key.ty)
        base = f"{VERSIONS_DIR}/{map_id}/{key.tx}.{key.ty}"
        with self._connection(doing) as conn, conn.transaction():
            row = conn.execute(
                f"SELECT {_HEAD_COLUMNS} FROM heads WHERE map_id = %s AND tx = %s AND ty = %s FOR UPDATE", tile
            ).fetchone()
            head = None if row is None else _Head(*row)
            try:
                legacy = conn.execute(
                    "SELECT version, sha256, payload FROM versions"
                    " WHERE map_id = %s AND tx = %s AND ty = %s AND object IS NULL ORDER BY version",
                    tile,
                ).fetchall()
            except psycopg.errors.UndefinedColumn:
                return False  # another replica finished the upgrade and dropped the column meanwhile
            for version, sha256, payload in legacy:
                data = bytes(payload)
                if hashlib.sha256(data).hexdigest() != sha256:
                    raise StorageError(f"{doing}: the kept payload of version {version} does not match its SHA-256")
                name = f"{base}/v{version}"
                self._write_checked(map_id, name, self._codecs[map_id].encode(data), sha256, doing)
                conn.execute(
                    "UPDATE versions SET object = %s, nbytes = %s, payload = NULL"
                    " WHERE map_id = %s AND tx = %s AND ty = %s AND version = %s",
                    (name, len(data), *tile, version),
                )
            if head is None or head.object is not None:
                return bool(legacy)
            kept = conn.execute(
                "SELECT object FROM versions WHERE map_id = %s AND tx = %s AND ty = %s AND version = %s",
                (*tile, head.version),
            ).fetchone()
            name = kept[0] if kept else f"{base}/v{head.version}"
            if not kept:  # not in the history (history_versions = 0): the bytes are where readers find them
                stored = None
                if head.source is not None:
                    stored = self._get_object(_object_key(head.source), doing)
                if stored is None:
                    stored = self._get_object(self._chunk_key(map_id, key), doing)
                    if stored is not None and stored.version not in (None, head.version):
                        stored = None
                if stored is None:
                    raise StorageError(
                        f"{doing}: the bytes of its head {head.etag} are neither staged nor in the chunk"
                    )
                self._write_checked(map_id, name, stored.data, head.sha256, doing)
            # A head still in its layout-1 staged object is published from the new object instead (the old
            # one is then named by no row: the sweep deletes it).
            conn.execute(
                "UPDATE heads SET object = %s, source = CASE WHEN source IS NULL THEN NULL ELSE %s END"
                " WHERE map_id = %s AND tx = %s AND ty = %s",
                (name, name, *tile),
            )
        return True

    def _write_checked(self, map_id: str, name: str, chunk: bytes, sha256: str, doing: str) -> None:
        """Write version object ``name`` once (or find it from a cut-off run) and read it back, checked."""
        if hashlib.sha256(self._decode(map_id, chunk)).hexdigest() != sha256:
            raise StorageError(f"{doing}: the bytes for {name} do not match the SHA-256 of their row")
        self._create_version_object(name, chunk, sha256, doing)
        self._version_bytes(map_id, name, sha256, doing)

    # -- maps ----------------------------------------------------------------------------------

    def _load_map(self, map_id: str, config_json: str) -> MapConfig:
        try:
            array = zarr.open_array(store=self._zstore, path=f"{map_id}/{ARRAY_NAME}", mode="r", zarr_format=3)
        except Exception as exc:
            raise _unavailable(exc, f"map {map_id!r} is in the metadata but its array cannot be opened") from exc
        (codec,) = array.compressors  # every map is created with one zstd compressor
        self._codecs[map_id] = numcodecs.zstd.Zstd(level=codec.level, checksum=codec.checksum)
        self._arrays[map_id] = array
        config = MapConfig.model_validate_json(config_json)
        self._configs[map_id] = config  # last: the map is complete
        return config

    def create_map(self, map_id: str, config: MapConfig) -> bool:
        check_map_id(map_id)
        with self._connection(f"creating map {map_id!r} failed") as conn, conn.transaction():
            # Replicas creating one map at once: one makes the nodes and the row, the others see it.
            conn.execute("SELECT pg_advisory_xact_lock(hashtext(%s))", (f"nmp-map:{map_id}",))
            row = conn.execute("SELECT config FROM maps WHERE map_id = %s", (map_id,)).fetchone()
            if row is not None:
                existing = MapConfig.model_validate_json(row[0])
                if existing != config:
                    raise MapConfigConflict(
                        f"map {map_id!r} exists with {existing.model_dump()}, not {config.model_dump()}"
                    )
                return False
            # Nodes before the row: a failure in between leaves nodes without a row, which the next
            # create overwrites (no row ⇒ no commits ⇒ nothing to lose).
            try:
                array = create_map_nodes(
                    zarr.open_group(store=self._zstore, mode="r+"), map_id, config, self._zstd_level
                )
            except Exception as exc:
                raise _unavailable(exc, f"creating map {map_id!r} in bucket {self.bucket!r} failed") from exc
            conn.execute(
                "INSERT INTO maps (map_id, config, created) VALUES (%s, %s, %s)",
                (map_id, config.model_dump_json(), time.time()),
            )
        self._arrays[map_id] = array
        self._codecs[map_id] = numcodecs.zstd.Zstd(level=self._zstd_level)
        self._configs[map_id] = config
        return True

    def map_config(self, map_id: str) -> MapConfig | None:
        config = self._configs.get(map_id)
        if config is None:  # made by another replica since this one opened?
            rows = self._query("SELECT config FROM maps WHERE map_id = %s", (map_id,))
            if rows:
                config = self._load_map(map_id, rows[0][0])
        return config

    def map_ids(self) -> list[str]:
        ids = [m for (m,) in self._query("SELECT map_id FROM maps ORDER BY map_id")]
        return [m for m in ids if self.map_config(m) is not None]

    # -- tiles: reads --------------------------------------------------------------------------

    def _chunk_key(self, map_id: str, key: TileKey) -> str:
        chunk = self._arrays[map_id].metadata.encode_chunk_key((0, key.ty + OFFSET, key.tx + OFFSET))
        return f"{map_id}/{ARRAY_NAME}/{chunk}"

    def _head_now(self, map_id: str, key: TileKey) -> _Head | None:
        rows = self._query(
            f"SELECT {_HEAD_COLUMNS} FROM heads WHERE map_id = %s AND ty = %s AND tx = %s", (map_id, key.ty, key.tx)
        )
        return _Head(*rows[0]) if rows else None

    def _read_stored(self, map_id: str, key: TileKey) -> tuple[_Head, bytes] | None:
        """The head row and the stored (zstd) chunk bytes of its version; no lock, from any replica.

        A head's bytes are in its version object while ``source`` names it (checked against the head's
        SHA-256: never rewritten, but a hand outside the server could), then also in the chunk, whose
        ``nmp-etag`` says which version it holds.  A chunk that holds another is put back (below).
        """
        for _ in range(16):
            head = self._head_now(map_id, key)
            if head is None:
                return None
            if head.source is not None:
                doing = f"reading tile {key} of map {map_id!r}"
                staged = self._get_object(_object_key(head.source), doing)
                if staged is not None:
                    if hashlib.sha256(self._decode(map_id, staged.data)).hexdigest() != head.sha256:
                        raise StorageError(f"{doing}: version object {head.source} does not hold its head's bytes")
                    if time.time() - head.committed > self.publish_grace_s:  # its writer stopped before publishing
                        try:
                            self._publish(map_id, key, head.source, staged.data, wait=False)
                        except NmpServerError as exc:
                            log.info("rolling tile %s of %r forward failed (it stays readable): %s", key, map_id, exc)
                    return head, staged.data
                # gone: a layout-1 staged object published meanwhile (the chunk has it), or the head moved on
            chunk = self._get_object(self._chunk_key(map_id, key), f"reading tile {key} of map {map_id!r}")
            if chunk is not None and _holds(chunk, head):
                return head, chunk.data
            again = self._head_now(map_id, key)
            if again == head and head.source is None:  # not a write in flight: the chunk contradicts its head
                if chunk is not None and chunk.version is None:
                    return head, chunk.data  # a chunk without our metadata (another tool's): the head is unchanged
                # Missing, an older version's PUT that landed late (a request that timed out at the client
                # but reached S3 after a newer publish), or the PUT of a commit that never finished: put the
                # head's bytes back from its version object.
                repaired = self._repair_chunk(map_id, key, head)
                if repaired is not None:
                    return head, repaired
        raise StorageUnavailable(f"tile {key} of map {map_id!r} changed under 16 reads in a row: retry")

    def _repair_chunk(self, map_id: str, key: TileKey, head: _Head) -> bytes | None:
        """Rewrite the chunk of published head ``head`` from its version object; None if the head moved on."""
        doing = f"repairing the chunk of tile {key} of map {map_id!r}"
        if head.object is None:  # a layout-1 head: its bytes get an object first
            self._upgrade_tile(map_id, key)
            return None  # read the head again
        chunk = self._version_bytes(map_id, head.object, head.sha256, doing)
        with self._connection(doing) as conn, conn.transaction():
            row = conn.execute(
                "SELECT version, source FROM heads WHERE map_id = %s AND tx = %s AND ty = %s FOR UPDATE",
                (map_id, key.tx, key.ty),
            ).fetchone()
            if row is None or (row[0], row[1]) != (head.version, None):
                return None
            self._put_object(self._chunk_key(map_id, key), chunk, doing, version=head.version, etag=head.etag)
        log.warning("tile %s of %r: the chunk did not hold version %d; rewritten", key, map_id, head.version)
        return chunk

    def _decode(self, map_id: str, stored: bytes) -> bytes:
        nbytes = self._configs[map_id].grid().tile_nbytes
        try:
            data = zstandard.ZstdDecompressor().decompress(stored, max_output_size=nbytes)
        except zstandard.ZstdError as exc:
            raise StorageError(f"a stored chunk of map {map_id!r} is not valid zstd: {exc}") from exc
        if len(data) != nbytes:
            raise StorageError(f"a stored chunk of map {map_id!r} decodes to {len(data)} bytes, not {nbytes}")
        return data

    def _read_tile(self, map_id: str, key: TileKey, *, zstd: bool) -> TileVersion | None:
        self.require_config(map_id)
        head = self._head_now(map_id, key)
        if head is None:
            return None
        if (held := self._held.get(map_id, key, head.etag, zstd)) is not None:
            return held
        found = self._read_stored(map_id, key)
        if found is None:
            return None
        head, stored = found
        version = TileVersion(stored if zstd else self._decode(map_id, stored), head.etag, head.sha256)
        self._held.put(map_id, key, version, zstd)
        return version

    def read(self, map_id: str, key: TileKey, *, zstd: bool) -> TileVersion | None:
        version = self._read_tile(map_id, key, zstd=zstd)
        if version is not None and not zstd:  # a client's identity GET came to the app: next time, the bucket's
            self._leave_identity_soon(map_id, key, version)
        return version

    def _kept(self, map_id: str, key: TileKey, etag: str) -> tuple[str, str, bool] | None:
        """``(object key, sha256, identity object made)`` of kept version ``etag`` of the tile (the head or the
        history); None if not kept.  Remembered in :class:`_Locations` for :meth:`version_location`."""
        rows = self._query(
            "SELECT object, sha256, identity FROM heads WHERE map_id = %s AND tx = %s AND ty = %s AND etag = %s"
            " UNION ALL SELECT object, sha256, identity FROM versions"
            " WHERE map_id = %s AND tx = %s AND ty = %s AND etag = %s LIMIT 1",
            (map_id, key.tx, key.ty, etag) * 2,
        )
        if not rows:
            return None
        name, sha256, identity = rows[0]
        if name is None:  # a layout-1 row not upgraded yet: upgrade the tile, then it names its object
            self._upgrade_tile(map_id, key)
            return self._kept(map_id, key, etag)
        self._locations.put(map_id, key, etag, name, identity=identity)
        return name, sha256, identity

    def read_version(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        self.require_config(map_id)
        kept = self._kept(map_id, key, etag)  # first: the held copy of a version dropped from the history is not kept
        if kept is None:
            return None
        version = self._held.get(map_id, key, etag, zstd)
        if version is None:
            doing = f"reading version {etag} of tile {key} of {map_id!r}"
            stored = self._version_bytes(map_id, kept[0], kept[1], doing)
            version = TileVersion(stored if zstd else self._decode(map_id, stored), etag, kept[1])
        if not zstd and not kept[2]:
            self._leave_identity_soon(map_id, key, version)
        return version

    def version(self, map_id: str, key: TileKey, etag: str) -> TileVersion | None:
        self.require_config(map_id)
        kept = self._kept(map_id, key, etag)
        if kept is None:
            return None
        if (held := self._held.get(map_id, key, etag, False)) is not None:
            return held
        stored = self._version_bytes(map_id, kept[0], kept[1], f"reading version {etag} of tile {key} of {map_id!r}")
        return TileVersion(self._decode(map_id, stored), etag, kept[1])

    def _leave_identity_soon(self, map_id: str, key: TileKey, version: TileVersion) -> None:
        """:meth:`_leave_identity` in this store's background thread, once per version: never on the
        request's path (a GET served from memory answers at once; the next one is a 307)."""
        if not self.presign_reads or self._locations.get(map_id, key, version.etag, zstd=False) is not None:
            return
        job = (map_id, key, version.etag)
        with self._leaving_lock:
            if job in self._leaving or self._leaver is None or len(self._leaving) >= _LEAVING_AT_ONCE:
                return  # queued already, closed, or busy (a later read of the version asks again)
            self._leaving.add(job)

        def leave() -> None:
            try:
                self._leave_identity(map_id, key, version)
            finally:
                with self._leaving_lock:
                    self._leaving.discard(job)

        try:
            self._leaver.submit(leave)
        except RuntimeError:  # closed meanwhile
            with self._leaving_lock:
                self._leaving.discard(job)

    def _leave_identity(self, map_id: str, key: TileKey, version: TileVersion) -> None:
        """Write version ``version``'s identity object (its payload, once) beside its zstd one, and mark it.

        Version objects hold the zstd chunk; a client asking for identity gets its first GET of a
        version from the app (which has the payload at hand), and every later one, from any client,
        by a presigned URL of this object.  Best effort: a failure only keeps the app serving it.
        """
        if not self.presign_reads or self._locations.get(map_id, key, version.etag, zstd=False) is not None:
            return
        name = self._locations.get(map_id, key, version.etag)
        if name is None:
            kept = self._kept(map_id, key, version.etag)
            if kept is None or kept[2]:
                return
            name = kept[0]
        doing = f"leaving the identity object of version {version.etag} of tile {key} of {map_id!r}"
        try:
            self._create_version_object(_identity_key(name), version.data, version.sha256, doing, zstd=False)
            self._query(
                "WITH h AS (UPDATE heads SET identity = true WHERE map_id = %s AND tx = %s AND ty = %s AND object = %s"
                " RETURNING 1) UPDATE versions SET identity = true"
                " WHERE map_id = %s AND tx = %s AND ty = %s AND object = %s RETURNING 1",
                (map_id, key.tx, key.ty, name) * 2,
                doing=doing,
            )
        except NmpServerError as exc:
            log.info("%s failed (the app keeps serving it): %s", doing, exc)
            return
        self._locations.put(map_id, key, version.etag, name, identity=True)

    def list_tiles(self, map_id: str, bbox: TileRange | None = None) -> list[TileHead]:
        """The heads, as every SQL backend lists them; the version objects they name are remembered on the way
        (an area's freshness answer then locates each tile without another query)."""
        self.require_config(map_id)
        sql, args = metadata.tiles_query(map_id, bbox, self.PARAM)
        listing = "SELECT tx, ty, etag, sha256, nbytes FROM heads "  # the shared query, two columns added
        if not sql.startswith(listing):
            raise TypeError(f"metadata.tiles_query changed its columns: {sql[:80]!r}")
        sql = sql.replace(listing, "SELECT tx, ty, etag, sha256, nbytes, object, identity FROM heads ", 1)
        rows = self._read(sql, args)
        for tx, ty, etag, _, _, name, identity in rows:
            if name is not None:
                self._locations.put(map_id, TileKey(tx, ty), etag, name, identity=identity)
        return metadata.tile_heads([row[:5] for row in rows])

    def version_location(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> str | None:
        """A presigned GET URL (``presign_ttl_s``) of version ``etag``'s object: the stored zstd bytes, or with
        ``zstd=False`` its identity object once the app has served that version once (:meth:`_leave_identity`).

        None when ``presign_reads`` is off, for a version that is not kept, and for identity before then.
        Costs no S3 request, and no PostgreSQL query for a version this process has located before
        (a write, a listing, an earlier call).
        """
        if not self.presign_reads:
            return None
        self.require_config(map_id)
        name = self._locations.get(map_id, key, etag, zstd=zstd)
        if name is None:
            kept = self._kept(map_id, key, etag)
            if kept is None or not (zstd or kept[2]):
                return None
            name = kept[0] if zstd else _identity_key(kept[0])
        try:
            return obstore.sign(self._signer, "GET", name, timedelta(seconds=self.presign_ttl_s))
        except Exception as exc:
            raise _unavailable(exc, f"signing a URL for version {etag} of tile {key} of {map_id!r} failed") from exc

    def read_cached(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        held = self._held.get(map_id, key, etag, zstd)
        if held is not None and not zstd:  # served from memory (its writer's replica): the bucket's copy, later
            self._leave_identity_soon(map_id, key, held)
        return held

    def get(self, map_id: str, key: TileKey) -> TileVersion | None:
        return self._read_tile(map_id, key, zstd=False)

    def head(self, map_id: str, key: TileKey) -> str | None:
        self.require_config(map_id)
        head = self._head_now(map_id, key)
        return None if head is None else head.etag

    # -- tiles: the write protocol ------------------------------------------------------------

    def _head_record(self, map_id: str, key: TileKey) -> HeadRecord | None:
        head = self._head_now(map_id, key)
        return None if head is None else head.record

    def _commit_by_idempotency_key(self, map_id: str, key: TileKey, idempotency_key: str) -> Commit | None:
        return self._commit_with_key(map_id, key, idempotency_key)

    def _apply(self, write: PendingWrite) -> None:
        """Not on this backend's path: :meth:`_write` decides and commits inside one PostgreSQL
        transaction (a per-process lock would not serialise replicas), so nothing calls this."""
        raise TypeError("S3PostgresTileStore decides writes in PostgreSQL (_write), never under a process lock")

    def _write(self, request: WriteRequest) -> tuple[TileVersion, bool]:
        chunk = self._codecs[request.map_id].encode(request.data)
        try:
            name = self._stage(request, chunk)  # the early check, then the version object
        except _Settled as settled:
            return settled.outcome
        try:
            outcome = self._commit(request, name, chunk)
        except OutcomeUnknown:
            raise  # the head may name the version object: leave it (the sweep deletes it if not)
        except BaseException:
            self._unstage(name)
            raise
        if not isinstance(outcome[0], PendingWrite):
            self._unstage(name)
            return outcome  # replayed: a commit with this idempotency key landed since the early check
        write, dropped = outcome
        for old in dropped:  # versions past the history (their rows went in the commit)
            self._delete_object(_object_key(old))
        self._locations.put(write.map_id, write.key, write.etag, name, identity=self._identity_at_write)
        version = TileVersion(write.data, write.etag, write.sha256)
        self._held.put(write.map_id, write.key, version, zstd=False)
        return version, write.base_etag is None

    def _stage(self, request: WriteRequest, chunk: bytes) -> str:
        """Register the write and check it early, in one statement; then write its version object; its name.

        The ``staged`` row comes first (an object without one is an orphan any sweep may delete), in the
        same statement that reads the head and the commit carrying the idempotency key: a write the
        conditions refuse (412, 428; its row dropped again) or one that replays raises before a megabyte
        travels (:class:`_Settled` carries a replay's outcome).  Nothing is committed: a failure here
        is a 503 with nothing stored.
        """
        r = request
        name = f"{VERSIONS_DIR}/{r.map_id}/{r.key.tx}.{r.key.ty}/{uuid.uuid4().hex}"
        commit_columns = ", ".join(f"c.{column}" for column in metadata.COMMIT_COLUMNS.split(", "))
        row = self._query(
            "WITH s AS (INSERT INTO staged (name) VALUES (%s) RETURNING name)"
            f" SELECT h.version, h.etag, h.sha256, {commit_columns} FROM s"
            " LEFT JOIN heads h ON h.map_id = %s AND h.tx = %s AND h.ty = %s"
            " LEFT JOIN commits c ON c.map_id = %s AND c.tx = %s AND c.ty = %s AND c.idempotency_key = %s",
            (name, r.map_id, r.key.tx, r.key.ty, r.map_id, r.key.tx, r.key.ty, r.idempotency_key),
            doing="staging the write failed",
        )[0]
        head = None if row[0] is None else HeadRecord(*row[:3])
        done = None if row[3] is None else metadata.commit_from_row(row[3:])
        try:
            early = decide_write(request, done, None if done else head)
            if not isinstance(early, PendingWrite):
                raise _Settled(early)
        except BaseException:
            self._unstage(name, written=False)
            raise
        try:
            beside = None
            if self._beside is not None:  # its identity object, at the same time
                beside = self._beside.submit(
                    self._create_version_object,
                    _identity_key(name),
                    r.data,
                    r.sha256,
                    "staging the write failed",
                    zstd=False,
                )
            created = self._create_version_object(name, chunk, r.sha256, "staging the write failed")
            if beside is not None:
                created = beside.result() and created
            if not created:
                raise StorageError(f"version object {name} exists already (a name of this write's own)")
        except BaseException:
            if beside is not None:
                beside.exception()  # finished, either way, before the objects are deleted
            self._unstage(name)
            raise
        return name

    def _unstage(self, name: str, *, written: bool = True) -> None:
        """Drop a write that did not commit (best effort: the sweep finds what is left)."""
        if written:
            self._delete_object(_object_key(name))
            if self._beside is not None:
                self._delete_object(_identity_key(name))
        try:
            self._query("DELETE FROM staged WHERE name = %s RETURNING name", (name,))
        except NmpServerError as exc:
            log.info("could not drop staged row %s (a sweep will, after the grace): %s", name, exc)

    # -- revocations (shared by every replica: server/auth.py SharedRevocationList) -------------

    def revocation_backend(self) -> S3PostgresTileStore:
        return self

    def load_revocations(self) -> Revocations:
        doing = "reading the revocations failed"
        tokens = self._query("SELECT jti, expires_at, revoked_at, reason FROM revoked_tokens", doing=doing)
        subjects = self._query("SELECT subject, before, reason FROM revoked_subjects", doing=doing)
        return Revocations(
            tokens=[RevokedToken(jti=j, expires_at=e, revoked_at=r, reason=why) for j, e, r, why in tokens],
            subjects=[RevokedSubject(subject=s, before=b, reason=why) for s, b, why in subjects],
        )

    def add_revoked_token(self, entry: RevokedToken) -> None:
        with self._connection("revoking the token failed") as conn, conn.transaction():
            conn.execute(
                "INSERT INTO revoked_tokens (jti, expires_at, revoked_at, reason) VALUES (%s, %s, %s, %s)"
                " ON CONFLICT (jti) DO UPDATE SET expires_at = excluded.expires_at,"
                " revoked_at = excluded.revoked_at, reason = excluded.reason",
                (entry.jti, entry.expires_at, entry.revoked_at, entry.reason),
            )
            # A revoked token that has expired anyway needs no entry any more.
            conn.execute("DELETE FROM revoked_tokens WHERE expires_at < %s", (time.time() - 86400,))

    def add_revoked_subject(self, entry: RevokedSubject) -> None:
        with self._connection("revoking the subject failed") as conn, conn.transaction():
            conn.execute(f"SELECT pg_advisory_xact_lock({_SUBJECT_LOCK_SQL})", (entry.subject,))
            conn.execute(
                "INSERT INTO revoked_subjects (subject, before, reason) VALUES (%s, %s, %s)"
                " ON CONFLICT (subject) DO UPDATE SET before = excluded.before, reason = excluded.reason",
                (entry.subject, entry.before, entry.reason),
            )

    def _check_authority(self, conn: psycopg.Connection, authority: WriteAuthority) -> None:
        """401 when the shared table revokes the write's token (in its commit transaction)."""
        conn.execute(f"SELECT pg_advisory_xact_lock_shared({_SUBJECT_LOCK_SQL})", (authority.subject,))
        row = conn.execute(
            "SELECT reason FROM revoked_tokens WHERE jti = %s UNION ALL"
            " SELECT reason FROM revoked_subjects WHERE subject = %s AND %s <= before + %s LIMIT 1",
            (authority.jti, authority.subject, authority.issued_at, authority.skew_s),
        ).fetchone()
        if row is not None:
            raise Unauthorized(
                f"the token of {authority.subject!r} was revoked"
                + (f" ({row[0]})" if row[0] else "")
                + " before the write could commit: nothing was stored"
            )

    def _commit(
        self, request: WriteRequest, name: str, chunk: bytes
    ) -> tuple[PendingWrite, list[str]] | tuple[TileVersion, bool]:
        """Decide ``request`` with its head row locked, commit it naming version object ``name``, and
        publish ``chunk`` (its bytes) to the chunk key before the COMMIT, still holding the row lock.

        Returns the committed write and the version objects it dropped from the history (to delete
        once committed), or the replayed outcome of an earlier commit with the idempotency key.  The
        map's sequence row is the last lock taken, after the chunk PUT: a commit holds it for the
        length of two statements and the COMMIT, and commits of other maps never wait on it.
        """
        r, tile = request, (request.map_id, request.key.tx, request.key.ty)
        committing = False
        with self._connection(f"committing tile {r.key} of map {r.map_id!r} failed") as conn:
            try:
                with conn.transaction():
                    if r.authority is not None:
                        self._check_authority(conn, r.authority)
                    while True:
                        row = conn.execute(
                            f"SELECT {_HEAD_COLUMNS} FROM heads WHERE map_id = %s AND tx = %s AND ty = %s FOR UPDATE",
                            tile,
                        ).fetchone()
                        head = None if row is None else _Head(*row)
                        done = None
                        if r.idempotency_key is not None:
                            found = conn.execute(
                                metadata.commit_by_key_sql(self.PARAM), (*tile, r.idempotency_key)
                            ).fetchone()
                            done = None if found is None else metadata.commit_from_row(found)
                        decided = decide_write(r, done, None if head is None else head.record)
                        if not isinstance(decided, PendingWrite):
                            return decided
                        write = replace(decided, staged=name)
                        if self._move_head(conn, write, head):
                            break
                        # another replica created the tile since our SELECT: lock its row and decide again
                    if conn.execute("DELETE FROM staged WHERE name = %s", (name,)).rowcount != 1:
                        raise StorageUnavailable(
                            f"the staged chunk of this write to tile {r.key} of {r.map_id!r} was swept as abandoned"
                            " (the write took longer than the grace); nothing was stored"
                        )
                    dropped = self._keep_version(conn, write, head)
                    # The publish, under the row lock: no newer version of the tile can commit meanwhile.
                    self._publish(write.map_id, write.key, name, chunk, conn=conn)
                    (seq,) = conn.execute(
                        "INSERT INTO log_seqs (map_id, seq) VALUES (%s, 1)"
                        " ON CONFLICT (map_id) DO UPDATE SET seq = log_seqs.seq + 1 RETURNING seq",
                        (r.map_id,),
                    ).fetchone()
                    conn.execute(
                        f"INSERT INTO commits ({metadata.COMMIT_COLUMNS}, idempotency_key)"
                        " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)",
                        (
                            seq,
                            *tile,
                            write.base_etag,
                            write.etag,
                            write.writer,
                            write.time.timestamp(),
                            write.sha256,
                            write.observations,
                            write.delta_bytes,
                            write.idempotency_key,
                        ),
                    )
                    committing = True  # leaving the block sends COMMIT
            except psycopg.Error as exc:
                if committing:  # the COMMIT itself failed: it may have been durable before the connection broke
                    cause = _unavailable(exc, "COMMIT failed").detail
                    raise OutcomeUnknown(
                        f"tile {r.key} of map {r.map_id!r}: the write may have committed ({cause}); retry with the "
                        "same Idempotency-Key to learn the outcome"
                    ) from exc
                raise
        return write, dropped

    def _move_head(self, conn: psycopg.Connection, write: PendingWrite, head: _Head | None) -> bool:
        """Compare-and-set the head row to ``write`` (its version object, not yet published); False if a
        create lost a race."""
        tile = (write.map_id, write.key.tx, write.key.ty)
        values = (
            write.version,
            write.etag,
            write.sha256,
            len(write.data),
            write.staged,
            write.time.timestamp(),
            write.staged,
        )
        if head is None:
            cur = conn.execute(
                "INSERT INTO heads (map_id, tx, ty, version, etag, sha256, nbytes, source, committed, object,"
                " identity) VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT DO NOTHING",
                (*tile, *values, self._identity_at_write),
            )
        else:
            cur = conn.execute(
                "UPDATE heads SET version = %s, etag = %s, sha256 = %s, nbytes = %s, source = %s, committed = %s,"
                " object = %s, identity = %s WHERE map_id = %s AND tx = %s AND ty = %s AND version = %s",
                (*values, self._identity_at_write, *tile, head.version),
            )
            if cur.rowcount != 1:  # the row is locked FOR UPDATE: nobody can have moved it
                raise StorageError(f"tile {write.key} of {write.map_id!r}: the locked head row changed")
        return cur.rowcount == 1

    def _keep_version(self, conn: psycopg.Connection, write: PendingWrite, head: _Head | None) -> list[str]:
        """Reference the committed version in the history; drop the references more than ``history_versions``
        before it (same transaction).  Returns the version objects no row names any more (deleted after
        the COMMIT; one the delete misses is an orphan the sweep removes)."""
        tile = (write.map_id, write.key.tx, write.key.ty)
        if self.history_versions:
            conn.execute(
                "INSERT INTO versions (map_id, tx, ty, version, etag, sha256, nbytes, object, identity)"
                " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s)",
                (
                    *tile,
                    write.version,
                    write.etag,
                    write.sha256,
                    len(write.data),
                    write.staged,
                    self._identity_at_write,
                ),
            )
        dropped = conn.execute(
            "DELETE FROM versions WHERE map_id = %s AND tx = %s AND ty = %s AND version <= %s"
            " RETURNING object, identity",
            (*tile, write.version - self.history_versions - 1),
        ).fetchall()
        gone = [(name, identity) for name, identity in dropped if name is not None]
        if not self.history_versions and head is not None and head.object is not None:
            gone.append((head.object, True))  # no history: the replaced head's object is named by nothing now
        return [key for name, identity in gone for key in ((name, _identity_key(name)) if identity else (name,))]

    def _publish(
        self,
        map_id: str,
        key: TileKey,
        name: str,
        chunk: bytes | None = None,
        *,
        wait: bool = True,
        conn: psycopg.Connection | None = None,
    ) -> bool:
        """Copy a committed head's version object to its chunk key, with the head row locked; True if done here.

        Only while the head still names ``name`` as its ``source``: the PUT happens under the row lock
        that any newer commit of the tile must take first, so an older version never lands over a newer
        one.  ``wait=False``: give up at once if another replica holds the row (it is publishing or
        committing).  ``conn``: inside that transaction (the commit's own, the row locked already); an
        S3 failure then leaves ``source`` set (readers read the version object; rolled forward later).
        """
        if conn is None:
            with self._connection(f"publishing tile {key} of map {map_id!r} failed") as own, own.transaction():
                published = self._publish_locked(own, map_id, key, name, chunk, wait=wait)
        else:
            try:
                with conn.transaction():  # a savepoint: a failed publish leaves the commit intact
                    published = self._publish_locked(conn, map_id, key, name, chunk, wait=True)
            except NmpServerError as exc:
                log.warning("publishing tile %s of %r failed (committed; rolled forward later): %s", key, map_id, exc)
                return False
        if published and not name.startswith(f"{VERSIONS_DIR}/"):
            self._delete_object(_object_key(name))  # a layout-1 staged object: its bytes are in the chunk now
        return published

    def _publish_locked(
        self, conn: psycopg.Connection, map_id: str, key: TileKey, name: str, chunk: bytes | None, *, wait: bool
    ) -> bool:
        tile = (map_id, key.tx, key.ty)
        row = conn.execute(
            "SELECT version, source, etag, sha256 FROM heads WHERE map_id = %s AND tx = %s AND ty = %s FOR UPDATE"
            + ("" if wait else " SKIP LOCKED"),
            tile,
        ).fetchone()
        if row is None or row[1] != name:
            return False  # published already, superseded, or locked by another replica
        version, _, etag, sha256 = row
        if chunk is None:
            doing = f"publishing tile {key} of map {map_id!r}"
            if name.startswith(f"{VERSIONS_DIR}/"):
                chunk = self._version_bytes(map_id, name, sha256, doing)
            else:
                staged = self._get_object(_object_key(name), doing)
                if staged is None:
                    raise StorageError(
                        f"tile {key} of map {map_id!r}: its head names staged object {name}, which is gone"
                    )
                chunk = staged.data
        self._put_object(self._chunk_key(map_id, key), chunk, "publishing the chunk failed", version=version, etag=etag)
        conn.execute(
            "UPDATE heads SET source = NULL WHERE map_id = %s AND tx = %s AND ty = %s AND source = %s", (*tile, name)
        )
        return True

    # -- importing another store's maps as they are (server/migrate.py: nmp-server migrate) ---------
    #
    # Not writes: every head, ETag, version, commit (seq, time, writer …) lands exactly as the source
    # has it, so the ETags clients hold stay valid and the chain of If-Match continues.  An import is
    # claimed per map in ``nmp_imports`` (the migration's own table, created on first use), which lets
    # an interrupted migration of the same source resume and refuses every other overlap.

    def begin_import(
        self, configs: dict[str, MapConfig], *, source: str, seq_range: tuple[int, int] | None, resume: bool
    ) -> int:
        """Claim ``configs``' maps for an import from ``source`` (nodes, ``maps`` and ``nmp_imports`` rows,
        in one transaction: all claimed or none); the offset to add to the source's commit seqs.

        Seqs are kept as they are (0) unless the target's log already uses some in ``seq_range``
        (another store migrated in before): then they move past the target's log, in order.  The log
        sequence moves past the imported seqs first, so a write meanwhile never takes one of them.
        Raises :class:`~server.errors.MapConfigConflict` naming a map that exists in the target but
        not as an import from ``source``, or as one when ``resume`` is False.
        """
        doing = f"claiming maps {', '.join(configs)} for the import failed"
        with self._connection(doing) as conn, conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(hashtext('nmp-import'))")
            conn.execute(
                "CREATE TABLE IF NOT EXISTS nmp_imports (map_id text PRIMARY KEY, source text NOT NULL,"
                " seq_offset bigint NOT NULL, started double precision NOT NULL, finished double precision)"
            )
            offsets, fresh, refused = set(), [], []
            for map_id, config in configs.items():
                row = conn.execute("SELECT config FROM maps WHERE map_id = %s", (map_id,)).fetchone()
                if row is None:
                    fresh.append(map_id)
                    continue
                claim = conn.execute(
                    "SELECT source, seq_offset, finished FROM nmp_imports WHERE map_id = %s", (map_id,)
                ).fetchone()
                if claim is None or claim[0] != source:
                    origin = "" if claim is None else f" (imported from {claim[0]})"
                    refused.append(f"map {map_id!r} already exists in the target{origin}")
                elif not resume:
                    state = "a finished" if claim[2] is not None else "an unfinished"
                    refused.append(f"map {map_id!r} holds {state} import from this source (pass --resume)")
                elif MapConfig.model_validate_json(row[0]) != config:
                    refused.append(f"map {map_id!r} was imported with another config than the source's now")
                else:
                    offsets.add(claim[1])
            if refused:
                raise MapConfigConflict("; ".join(refused))
            if len(offsets) > 1:
                raise StorageError(f"the maps of the import from {source} carry different seq offsets {offsets}")
            offset = offsets.pop() if offsets else 0
            if not configs.keys() - set(fresh) and seq_range is not None:  # nothing claimed yet: choose
                # Seqs are per map now, but an import keeps them apart from every map's log as before, so
                # that logs migrated from several stores still merge into one order by seq.
                taken = conn.execute("SELECT 1 FROM commits WHERE seq BETWEEN %s AND %s LIMIT 1", seq_range).fetchone()
                (last,) = conn.execute("SELECT coalesce(max(seq), 0) FROM commits").fetchone()
                offset = 0 if taken is None else last + 1 - seq_range[0]
            root = zarr.open_group(store=self._zstore, mode="r+")
            for map_id in fresh:
                try:
                    create_map_nodes(root, map_id, configs[map_id], self._zstd_level)
                except Exception as exc:
                    raise _unavailable(exc, f"creating map {map_id!r} in bucket {self.bucket!r} failed") from exc
                conn.execute(
                    "INSERT INTO maps (map_id, config, created) VALUES (%s, %s, %s)",
                    (map_id, configs[map_id].model_dump_json(), time.time()),
                )
                conn.execute(
                    "INSERT INTO nmp_imports (map_id, source, seq_offset, started) VALUES (%s, %s, %s, %s)",
                    (map_id, source, offset, time.time()),
                )
            if seq_range is not None:  # each imported map's sequence continues after the imported seqs
                conn.execute(
                    "INSERT INTO log_seqs (map_id, seq) SELECT m, %s FROM unnest(%s::text[]) AS m"
                    " ON CONFLICT (map_id) DO UPDATE SET seq = greatest(log_seqs.seq, excluded.seq)",
                    (seq_range[1] + offset, list(configs)),
                )
        for map_id, config in configs.items():
            self._load_map(map_id, config.model_dump_json())
        return offset

    def import_tile(
        self,
        map_id: str,
        key: TileKey,
        *,
        head: HeadRecord,
        nbytes: int,
        chunk: bytes,
        versions: list[tuple[int, TileVersion]],
        commits: list[tuple[Commit, str | None]],
        seq_offset: int,
    ) -> bool:
        """Make ``head`` the tile's current version as another store holds it: ``chunk`` (the stored zstd
        bytes) at the chunk key, its kept ``versions`` and its ``commits`` (with their idempotency keys;
        seqs + ``seq_offset``), all in one transaction after the chunk.

        False if the tile holds this very head already (a resumed import); :class:`StorageError` if it
        holds another (written in the target meanwhile).
        """
        doing = f"importing tile {key} of map {map_id!r} failed"
        existing = self._head_now(map_id, key)
        if existing is not None:
            if existing.record == head:
                return False
            raise StorageError(
                f"tile {key} of map {map_id!r} is at {existing.etag} in the target, not the source's {head.etag}"
            )
        # The objects first, each written once and read back checked (a cut-off import finds its own and
        # checks them), then the chunk: a head without source reads its chunk (checked by nmp-etag).  A
        # chunk or an object whose rows never land is overwritten by / named in the next import of the tile.
        base = f"{VERSIONS_DIR}/{map_id}/{key.tx}.{key.ty}"
        for n, v in versions:
            self._write_checked(map_id, f"{base}/v{n}", self._codecs[map_id].encode(v.data), v.sha256, doing)
        head_object = f"{base}/v{head.version}"
        if head.version not in {n for n, _ in versions}:
            self._write_checked(map_id, head_object, chunk, head.sha256, doing)
        self._put_object(self._chunk_key(map_id, key), chunk, doing, version=head.version, etag=head.etag)
        tile = (map_id, key.tx, key.ty)
        committed = max((c.time.timestamp() for c, _ in commits), default=time.time())
        with self._connection(doing) as conn, conn.transaction():
            cur = conn.execute(
                "INSERT INTO heads (map_id, tx, ty, version, etag, sha256, nbytes, source, committed, object)"
                " VALUES (%s, %s, %s, %s, %s, %s, %s, NULL, %s, %s) ON CONFLICT DO NOTHING",
                (*tile, head.version, head.etag, head.sha256, nbytes, committed, head_object),
            )
            if cur.rowcount != 1:
                raise StorageError(f"tile {key} of map {map_id!r} was written in the target while it was imported")
            with conn.cursor() as c:
                c.executemany(
                    "INSERT INTO versions (map_id, tx, ty, version, etag, sha256, nbytes, object)"
                    " VALUES (%s, %s, %s, %s, %s, %s, %s, %s)",
                    [(*tile, n, v.etag, v.sha256, len(v.data), f"{base}/v{n}") for n, v in versions],
                )
                c.executemany(
                    f"INSERT INTO commits ({metadata.COMMIT_COLUMNS}, idempotency_key)"
                    " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)",
                    [
                        (
                            commit.seq + seq_offset,
                            *tile,
                            commit.base_etag,
                            commit.etag,
                            commit.writer,
                            commit.time.timestamp(),
                            commit.sha256,
                            commit.observations,
                            commit.delta_bytes,
                            idempotency_key,
                        )
                        for commit, idempotency_key in commits
                    ],
                )
        return True

    def finish_import(self, map_id: str) -> None:
        """Record that the map's import is complete and verified (a later ``--resume`` only verifies it)."""
        self._query(
            "UPDATE nmp_imports SET finished = %s WHERE map_id = %s RETURNING map_id",
            (time.time(), map_id),
            doing=f"recording the import of map {map_id!r} as finished failed",
        )

    def commit_log(self, map_id: str) -> list[tuple[Commit, str | None]]:
        """Every commit of the map, oldest first, with its idempotency key (what an import must carry over)."""
        rows = self._query(
            f"SELECT {metadata.COMMIT_COLUMNS}, idempotency_key FROM commits WHERE map_id = %s ORDER BY seq", (map_id,)
        )
        return [(metadata.commit_from_row(r[:-1]), r[-1]) for r in rows]

    def kept_versions(self, map_id: str) -> list[tuple[int, int, int, str, str]]:
        """``(tx, ty, version, etag, sha256)`` of every kept version of the map's tiles, in that order."""
        return self._query(
            "SELECT tx, ty, version, etag, sha256 FROM versions WHERE map_id = %s ORDER BY tx, ty, version", (map_id,)
        )


def _holds(chunk: _Object, head: _Head) -> bool:
    """Whether a chunk object holds ``head``'s version: its ``nmp-etag`` (layout 2), else its ``nmp-version``."""
    return chunk.etag == head.etag if chunk.etag is not None else chunk.version == head.version


def read_tile_from_bucket(zarr_store: ObjectStore, map_id: str, key: TileKey) -> np.ndarray:
    """Read one tile with nothing but zarr-python over the bucket (a reader's view), as ``read_tile_with_zarr``."""
    array = zarr.open_array(store=zarr_store, path=f"{map_id}/{ARRAY_NAME}", mode="r")
    attrs = array.attrs["nmp"]
    t, off = attrs["tile_cells"], attrs["tile_origin_offset"]
    i0, j0 = (key.ty + off) * t, (key.tx + off) * t
    return array[:, i0 : i0 + t, j0 : j0 + t]
