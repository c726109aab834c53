"""The scale-out :class:`TileStore`: Zarr v3 chunks in an S3 bucket, versions and the commit log in PostgreSQL.

Several server processes (replicas, on any number of machines) share one bucket and one database;
docs/storage.md, "The scale-out backend (S3 + PostgreSQL)", has the protocol and why it is safe.
The bucket holds exactly the Zarr layout of :class:`~server.storage.zarr_store.ZarrTileStore`
(same groups, array, attributes, codecs, one chunk per tile), so zarr-python reads it straight from
the bucket (``zarr.storage.ObjectStore``)::

    <bucket>/zarr.json                          root group; attributes["nmp"] describe the layout
    <bucket>/<map_id>/zarr.json                 one group per map; attributes["nmp"]["config"]
    <bucket>/<map_id>/prior/zarr.json           the map layer's array
    <bucket>/<map_id>/prior/c/0/<cy>/<cx>       one chunk per written tile (zstd), metadata nmp-version
    <bucket>/nmp-pending/<map>.<tx>.<ty>.<id>   chunks staged by writes, copied to their chunk key

PostgreSQL holds ``maps``, ``heads`` (current version per tile, and the staged object it still
lies in: ``source``), ``commits``, ``staged`` (writes staged but not committed), ``versions``
(history payloads, bytea) and ``log_seq`` (the commit log's sequence).  A write:

1. stage: a ``staged`` row, then the zstd chunk as a new object under ``nmp-pending/``;
2. commit: one transaction locks the head row (``SELECT … FOR UPDATE``; a create inserts it with
   ``ON CONFLICT DO NOTHING``), decides with :func:`~server.storage.base.decide_write`, moves the
   head to the new version with ``source`` = the staged object, deletes the ``staged`` row (a sweep
   that took it first makes the commit fail, nothing stored), keeps the payload in ``versions``
   and appends the commit;
3. publish: with the head row locked again, PUT the chunk key (only if the head still names this
   source), clear ``source``, then delete the staged object.  The write is acknowledged after (2):
   its bytes are durable in the staged object, which readers read while ``source`` is set.

Any replica rolls a half-published head forward (a read of a head committed more than
``publish_grace_s`` ago, and the sweep at open); the sweep also deletes staged objects no head
and no ``staged`` row names.  A PostgreSQL or S3 failure is a 503 ``storage_unavailable`` (or
``outcome_unknown`` when the COMMIT itself failed), within a few seconds (connect, statement and
S3 timeouts).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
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

_SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS nmp_schema (id integer PRIMARY KEY CHECK (id = 1), version integer NOT NULL);
CREATE TABLE IF NOT EXISTS maps (map_id text PRIMARY KEY, config text NOT NULL, created double precision NOT NULL);
CREATE TABLE IF NOT EXISTS heads (
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    version bigint NOT NULL, etag text NOT NULL, sha256 text NOT NULL, nbytes integer NOT NULL,
    source text, committed double precision NOT NULL,
    PRIMARY KEY (map_id, ty, tx)
);
CREATE INDEX IF NOT EXISTS heads_by_source ON heads (source) WHERE source IS NOT NULL;
CREATE TABLE IF NOT EXISTS commits (
    seq bigint PRIMARY KEY,
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    base_etag text, etag text NOT NULL, writer text NOT NULL, time double precision NOT NULL,
    sha256 text NOT NULL, idempotency_key text, observations text, delta_bytes integer
);
CREATE INDEX IF NOT EXISTS commits_by_map ON commits (map_id, seq);
CREATE INDEX IF NOT EXISTS commits_by_tile ON commits (map_id, tx, ty, seq);
CREATE INDEX IF NOT EXISTS commits_by_writer ON commits (map_id, writer, seq);
CREATE UNIQUE INDEX IF NOT EXISTS commits_by_idempotency_key
    ON commits (map_id, tx, ty, idempotency_key) WHERE idempotency_key IS NOT NULL;
CREATE TABLE IF NOT EXISTS log_seq (id integer PRIMARY KEY CHECK (id = 1), seq bigint NOT NULL);
INSERT INTO log_seq (id, seq) VALUES (1, 0) ON CONFLICT DO NOTHING;
CREATE TABLE IF NOT EXISTS staged (name text PRIMARY KEY, created timestamptz NOT NULL DEFAULT now());
CREATE TABLE IF NOT EXISTS versions (
    map_id text NOT NULL, tx integer NOT NULL, ty integer NOT NULL,
    version bigint NOT NULL, etag text NOT NULL, sha256 text NOT NULL, payload bytea NOT NULL,
    PRIMARY KEY (map_id, tx, ty, version)
);
CREATE INDEX IF NOT EXISTS versions_by_etag ON versions (map_id, tx, ty, etag);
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
_HEAD_COLUMNS = "version, etag, sha256, source, committed"


@dataclass(frozen=True)
class SweepReport:
    """What opening the store finished or removed for replicas that stopped mid-write."""

    heads_published: int = 0  # committed heads whose staged object was copied to the chunk key
    abandoned_removed: int = 0  # staged rows (and objects) of writes that never committed, past the grace
    orphans_removed: int = 0  # staged objects that no head and no staged row names


@dataclass(frozen=True)
class _Head:
    version: int
    etag: str
    sha256: str
    source: str | None  # the staged object (name under nmp-pending/) the bytes still lie in; None: the chunk
    committed: float  # the writer's clock, seconds since the epoch

    @property
    def record(self) -> HeadRecord:
        return HeadRecord(self.version, self.etag, self.sha256)


@dataclass(frozen=True)
class _Object:
    data: bytes
    version: int | None  # the chunk's VERSION_ATTRIBUTE; None if it has none (written by another tool)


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
    ) -> None:
        super().__init__(history_versions=history_versions)
        self.bucket = bucket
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

    def close(self) -> None:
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
        return _Object(data, None if version is None else int(version))

    def _put_object(self, key: str, data: bytes, doing: str, *, version: int | None = None) -> None:
        attributes = {} if version is None else {VERSION_ATTRIBUTE: str(version)}
        try:
            obstore.put(self._s3, key, data, attributes=attributes)
        except Exception as exc:
            raise _unavailable(exc, doing) from exc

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
            if row is None or row[0] != _SCHEMA_VERSION:
                conn.execute(_SCHEMA)
                conn.execute(
                    "INSERT INTO nmp_schema (id, version) VALUES (1, %s) ON CONFLICT (id) DO UPDATE SET version = %s",
                    (_SCHEMA_VERSION, _SCHEMA_VERSION),
                )
            conn.execute(_REVOCATION_SCHEMA)
            self._open_root_group()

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
        """Publish every committed head still in its staged object; delete staged objects of dead writes.

        Safe while other replicas write: a publish holds the head row's lock and checks ``source``;
        an object is deleted only when, in one snapshot, no head and no ``staged`` row names it (an
        object exists only after its row, and a commit swaps the row for the head atomically).
        """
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
            self._delete_object(f"{PENDING_DIR}/{name}")
        try:
            listed = [m["path"] for m in obstore.list(self._s3, prefix=f"{PENDING_DIR}/").collect()]
        except Exception as exc:
            raise _unavailable(exc, "sweep: listing staged objects failed") from exc
        names = [path.rsplit("/", 1)[-1] for path in listed]
        orphans = self._query(
            "SELECT n FROM unnest(%s::text[]) AS n WHERE NOT EXISTS (SELECT 1 FROM staged WHERE name = n)"
            " AND NOT EXISTS (SELECT 1 FROM heads WHERE source = n)",
            (names,),
            doing="sweep failed",
        )
        removed = sum(self._delete_object(f"{PENDING_DIR}/{name}") for (name,) in orphans)
        return SweepReport(heads_published=published, abandoned_removed=len(abandoned), orphans_removed=removed)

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

        A head's bytes are in its staged object while ``source`` names it (staged objects are never
        rewritten), then in the chunk, whose ``nmp-version`` says which version it holds.
        """
        for _ in range(16):
            head = self._head_now(map_id, key)
            if head is None:
                return None
            if head.source is not None:
                staged = self._get_object(f"{PENDING_DIR}/{head.source}", f"reading tile {key} of map {map_id!r}")
                if staged is not None:
                    if time.time() - head.committed > self.publish_grace_s:  # its writer stopped before publishing
                        try:
                            self._publish(map_id, key, head.source, staged.data, wait=False)
                        except NmpServerError as exc:
                            log.info("rolling tile %s of %r forward failed (it stays readable): %s", key, map_id, exc)
                    return head, staged.data
                # gone: published meanwhile (the chunk has it) or superseded (the head moved on)
            chunk = self._get_object(self._chunk_key(map_id, key), f"reading tile {key} of map {map_id!r}")
            if chunk is not None and chunk.version == head.version:
                return head, chunk.data
            again = self._head_now(map_id, key)
            if again == head and head.source is None:  # not a write in flight: the chunk contradicts its head
                if chunk is not None and chunk.version is None:
                    return head, chunk.data  # a chunk without our metadata (another tool's): the head is unchanged
                # Missing, or an older version's PUT that landed late (a request that timed out at the
                # client but reached S3 after a newer publish): put the head's bytes back from `versions`.
                repaired = self._repair_chunk(map_id, key, head)
                if repaired is not None:
                    return head, repaired
        raise StorageUnavailable(f"tile {key} of map {map_id!r} changed under 16 reads in a row: retry")

    def _repair_chunk(self, map_id: str, key: TileKey, head: _Head) -> bytes | None:
        """Rewrite the chunk of published head ``head`` from its payload in ``versions``; None if the head moved on."""
        doing = f"repairing the chunk of tile {key} of map {map_id!r}"
        rows = self._query(
            "SELECT payload FROM versions WHERE map_id = %s AND tx = %s AND ty = %s AND version = %s",
            (map_id, key.tx, key.ty, head.version),
            doing=doing,
        )
        if not rows:
            raise StorageError(
                f"tile {key} of map {map_id!r}: the chunk does not hold the head's version {head.version} "
                "and its payload is not kept (history_versions = 0)"
            )
        chunk = self._codecs[map_id].encode(bytes(rows[0][0]))
        with self._connection(doing) as conn, conn.transaction():
            row = conn.execute(
                "SELECT version, source FROM heads WHERE map_id = %s AND tx = %s AND ty = %s FOR UPDATE",
                (map_id, key.tx, key.ty),
            ).fetchone()
            if row is None or (row[0], row[1]) != (head.version, None):
                return None
            self._put_object(self._chunk_key(map_id, key), chunk, doing, version=head.version)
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

    def read(self, map_id: str, key: TileKey, *, zstd: bool) -> TileVersion | None:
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

    def read_cached(self, map_id: str, key: TileKey, etag: str, *, zstd: bool) -> TileVersion | None:
        return self._held.get(map_id, key, etag, zstd)

    def get(self, map_id: str, key: TileKey) -> TileVersion | None:
        return self.read(map_id, key, zstd=False)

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
        # Refuse a stale write before staging a megabyte (decided again, for real, in the transaction).
        done = None
        if request.idempotency_key is not None:
            done = self._commit_by_idempotency_key(request.map_id, request.key, request.idempotency_key)
        early = decide_write(request, done, None if done else self._head_record(request.map_id, request.key))
        if not isinstance(early, PendingWrite):
            return early
        chunk = self._codecs[request.map_id].encode(request.data)
        name = self._stage(request, chunk)
        try:
            outcome = self._commit(request, name)
        except OutcomeUnknown:
            raise  # the head may name the staged object: leave it (the sweep deletes it if not)
        except BaseException:
            self._unstage(name)
            raise
        if not isinstance(outcome[0], PendingWrite):
            self._unstage(name)
            return outcome  # replayed: a commit with this idempotency key landed since the early check
        write, superseded = outcome
        try:
            self._publish(write.map_id, write.key, name, chunk)
        except NmpServerError as exc:  # committed and readable from the staged object: rolled forward later
            log.warning(
                "publishing tile %s of %r failed (committed; rolled forward later): %s", write.key, write.map_id, exc
            )
        if superseded is not None:  # a head its writer never published: nothing will copy it now
            self._delete_object(f"{PENDING_DIR}/{superseded}")
        version = TileVersion(write.data, write.etag, write.sha256)
        self._held.put(write.map_id, write.key, version, zstd=False)
        return version, write.base_etag is None

    def _stage(self, request: WriteRequest, chunk: bytes) -> str:
        """A ``staged`` row, then the chunk as a new object under ``nmp-pending/``; its name.  Nothing is
        committed: a failure here is a 503 with nothing stored."""
        name = f"{request.map_id}.{request.key.tx}.{request.key.ty}.{uuid.uuid4().hex}"
        # The row first: an object without one is an orphan any sweep may delete.
        self._query("INSERT INTO staged (name) VALUES (%s) RETURNING name", (name,), doing="staging the write failed")
        try:
            self._put_object(f"{PENDING_DIR}/{name}", chunk, "staging the write failed")
        except BaseException:
            self._unstage(name)
            raise
        return name

    def _unstage(self, name: str) -> None:
        """Drop a write that did not commit (best effort: the sweep finds what is left)."""
        self._delete_object(f"{PENDING_DIR}/{name}")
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

    def _commit(self, request: WriteRequest, name: str) -> tuple[PendingWrite, str | None] | tuple[TileVersion, bool]:
        """Decide ``request`` with its head row locked and commit it naming staged object ``name``.

        Returns the committed write and the staged object of the head it replaced (if that head was
        never published), or the replayed outcome of an earlier commit with the idempotency key.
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
                    self._keep_version(conn, write)
                    (seq,) = conn.execute("UPDATE log_seq SET seq = seq + 1 WHERE id = 1 RETURNING seq").fetchone()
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
        return write, None if head is None else head.source

    def _move_head(self, conn: psycopg.Connection, write: PendingWrite, head: _Head | None) -> bool:
        """Compare-and-set the head row to ``write`` (naming its staged object); False if a create lost a race."""
        tile = (write.map_id, write.key.tx, write.key.ty)
        values = (write.version, write.etag, write.sha256, len(write.data), write.staged, write.time.timestamp())
        if head is None:
            cur = conn.execute(
                "INSERT INTO heads (map_id, tx, ty, version, etag, sha256, nbytes, source, committed)"
                " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT DO NOTHING",
                (*tile, *values),
            )
        else:
            cur = conn.execute(
                "UPDATE heads SET version = %s, etag = %s, sha256 = %s, nbytes = %s, source = %s, committed = %s"
                " WHERE map_id = %s AND tx = %s AND ty = %s AND version = %s",
                (*values, *tile, head.version),
            )
            if cur.rowcount != 1:  # the row is locked FOR UPDATE: nobody can have moved it
                raise StorageError(f"tile {write.key} of {write.map_id!r}: the locked head row changed")
        return cur.rowcount == 1

    def _keep_version(self, conn: psycopg.Connection, write: PendingWrite) -> None:
        """Keep the committed bytes; drop versions more than ``history_versions`` before it (same transaction)."""
        tile = (write.map_id, write.key.tx, write.key.ty)
        if self.history_versions:
            conn.execute(
                "INSERT INTO versions (map_id, tx, ty, version, etag, sha256, payload)"
                " VALUES (%s, %s, %s, %s, %s, %s, %s)",
                (*tile, write.version, write.etag, write.sha256, write.data),
            )
        conn.execute(
            "DELETE FROM versions WHERE map_id = %s AND tx = %s AND ty = %s AND version <= %s",
            (*tile, write.version - self.history_versions - 1),
        )

    def _publish(self, map_id: str, key: TileKey, name: str, chunk: bytes | None = None, *, wait: bool = True) -> bool:
        """Copy a committed head's staged object to its chunk key, with the head row locked; True if done here.

        Only while the head still names ``name``: the PUT happens under the row lock that any newer
        commit of the tile must take first, so an older version never lands over a newer one.
        ``wait=False``: give up at once if another replica holds the row (it is publishing or committing).
        """
        tile = (map_id, key.tx, key.ty)
        with self._connection(f"publishing tile {key} of map {map_id!r} failed") as conn, conn.transaction():
            row = conn.execute(
                "SELECT version, source FROM heads WHERE map_id = %s AND tx = %s AND ty = %s FOR UPDATE"
                + ("" if wait else " SKIP LOCKED"),
                tile,
            ).fetchone()
            if row is None or row[1] != name:
                return False  # published already, superseded, or locked by another replica
            if chunk is None:
                staged = self._get_object(f"{PENDING_DIR}/{name}", f"publishing tile {key} of map {map_id!r}")
                if staged is None:
                    raise StorageError(
                        f"tile {key} of map {map_id!r}: its head names staged object {name}, which is gone"
                    )
                chunk = staged.data
            self._put_object(self._chunk_key(map_id, key), chunk, "publishing the chunk failed", version=row[0])
            conn.execute(
                "UPDATE heads SET source = NULL WHERE map_id = %s AND tx = %s AND ty = %s AND source = %s",
                (*tile, name),
            )
        self._delete_object(f"{PENDING_DIR}/{name}")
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
            (log_seq,) = conn.execute("SELECT seq FROM log_seq WHERE id = 1").fetchone()
            offset = offsets.pop() if offsets else 0
            if not configs.keys() - set(fresh) and seq_range is not None:  # nothing claimed yet: choose
                taken = conn.execute("SELECT 1 FROM commits WHERE seq BETWEEN %s AND %s LIMIT 1", seq_range).fetchone()
                offset = 0 if taken is None else log_seq + 1 - seq_range[0]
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
            if seq_range is not None:
                conn.execute("UPDATE log_seq SET seq = greatest(seq, %s) WHERE id = 1", (seq_range[1] + offset,))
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
        # The chunk first: a head without source reads its chunk (checked by nmp-version).  A chunk
        # whose row never lands is overwritten by the next import of the tile.
        self._put_object(self._chunk_key(map_id, key), chunk, doing, version=head.version)
        tile = (map_id, key.tx, key.ty)
        committed = max((c.time.timestamp() for c, _ in commits), default=time.time())
        with self._connection(doing) as conn, conn.transaction():
            cur = conn.execute(
                "INSERT INTO heads (map_id, tx, ty, version, etag, sha256, nbytes, source, committed)"
                " VALUES (%s, %s, %s, %s, %s, %s, %s, NULL, %s) ON CONFLICT DO NOTHING",
                (*tile, head.version, head.etag, head.sha256, nbytes, committed),
            )
            if cur.rowcount != 1:
                raise StorageError(f"tile {key} of map {map_id!r} was written in the target while it was imported")
            with conn.cursor() as c:
                c.executemany(
                    "INSERT INTO versions (map_id, tx, ty, version, etag, sha256, payload)"
                    " VALUES (%s, %s, %s, %s, %s, %s, %s)",
                    [(*tile, n, v.etag, v.sha256, v.data) for n, v in versions],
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


def read_tile_from_bucket(zarr_store: ObjectStore, map_id: str, key: TileKey) -> np.ndarray:
    """Read one tile with nothing but zarr-python over the bucket (a reader's view), as ``read_tile_with_zarr``."""
    array = zarr.open_array(store=zarr_store, path=f"{map_id}/{ARRAY_NAME}", mode="r")
    attrs = array.attrs["nmp"]
    t, off = attrs["tile_cells"], attrs["tile_origin_offset"]
    i0, j0 = (key.ty + off) * t, (key.tx + off) * t
    return array[:, i0 : i0 + t, j0 : j0 + t]
