"""Settings of the tile server deployable (environment prefix ``NMP_SERVER_``)."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1 << 20


class ServerSettings(BaseSettings):
    """Everything the server needs to start; ``NMP_SERVER_STORE=/data/nmp`` etc. override the defaults."""

    model_config = SettingsConfigDict(env_prefix="NMP_SERVER_", extra="ignore")

    store: Path = Field(Path(".nmp/store"), description="store directory (the Zarr hierarchy and its metadata)")
    backend: Literal["zarr", "memory", "s3"] = Field(
        "zarr",
        description="'memory' keeps nothing across restarts; 's3': chunks in an S3 bucket, metadata in PostgreSQL"
        " (any number of replicas on one bucket and database)",
    )
    s3_url: str | None = Field(None, description="S3 endpoint URL (backend s3), e.g. http://127.0.0.1:8333")
    s3_bucket: str | None = Field(None, description="bucket holding the Zarr hierarchy (backend s3)")
    s3_region: str = Field("us-east-1", description="S3 region (backend s3)")
    s3_access_key: str | None = Field(None, description="S3 access key (backend s3); unset: AWS_ACCESS_KEY_ID")
    s3_secret_key: str | None = Field(
        None, description="S3 secret key (backend s3); unset: AWS_SECRET_ACCESS_KEY", repr=False
    )
    database_url: str | None = Field(
        None,
        description="PostgreSQL URL for versions and the commit log (backend s3), e.g. postgresql://h/db",
        repr=False,
    )
    s3_presign_reads: bool = Field(
        False,
        description="backend s3: a GET of a tile answers 307 to a presigned URL of its version object in the bucket"
        " (the replica sends no S3 request; clients must reach the bucket and follow redirects). False: the app serves",
    )
    s3_public_url: str | None = Field(
        None, description="backend s3: the S3 endpoint as clients reach it, for presigned URLs; unset: s3_url"
    )
    storage_timeout_s: float = Field(
        5.0, gt=0, le=60, description="backend s3: bound on each PostgreSQL statement and S3 request (then 503)"
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535, description="0 picks a free port")
    max_body_bytes: int = Field(64 * MiB, gt=0, description="largest single-tile PUT body, after zstd decoding")
    max_batch_body_bytes: int | None = Field(
        None, gt=0, description="largest batch-write body, after zstd decoding (unset: max_body_bytes)"
    )
    max_json_body_bytes: int = Field(
        256 * 1024, gt=0, description="largest JSON body (map creation, batch read) and any other request's body"
    )
    max_batch_tiles: int = Field(256, ge=1, description="most tiles in one batch read or write")
    max_concurrent_uploads: int = Field(
        16, ge=1, description="tile uploads (PUT, batch write) in flight at once (see max_upload_bytes_in_flight)"
    )
    upload_wait_s: float = Field(
        30.0, ge=0, description="how long an upload waits for a slot (its body unread) before 503 server_busy"
    )
    max_uploads_per_subject: int | None = Field(
        None, ge=1, description="upload slots one token subject may hold at once (unset: half the slots, at least 1)"
    )
    max_upload_bytes_in_flight: int = Field(
        256 * MiB,
        gt=0,
        description="bytes of upload bodies (Content-Length, or the limit when unknown or zstd) in flight at once",
    )
    max_tile_bytes: int = Field(
        16 * MiB, gt=0, description="largest tile (C*T*T*2 bytes) a map may be created with (else 422)"
    )
    max_batch_read_bytes: int = Field(
        64 * MiB,
        gt=0,
        description="largest batch-read answer (distinct tiles x tile size): past it 413 response_too_large",
    )
    max_read_bytes_in_flight: int = Field(
        256 * MiB, gt=0, description="bytes of tile reads being answered at once; past it 503 server_busy"
    )
    read_wait_s: float = Field(
        2.0, ge=0, description="how long a read waits for room in max_read_bytes_in_flight before 503 server_busy"
    )
    max_json_elements: int = Field(
        4096,
        ge=64,
        description="most ',' and '{' in a JSON body (bounds what parsing it allocates): past it 413",
    )
    max_header_bytes: int = Field(16 * 1024, ge=1024, description="largest request line + headers (h11)")
    header_timeout_s: float = Field(
        10.0, gt=0, description="a connection must send a complete request head within this (slowloris), else closed"
    )
    body_timeout_s: float = Field(30.0, gt=0, description="a request body may stall this long at most, else 408")
    min_body_rate_bytes_s: float = Field(
        16 * 1024,
        ge=0,
        description="after body_rate_grace_s a body must have arrived at this average rate at least, else 408; 0: off",
    )
    body_rate_grace_s: float = Field(5.0, ge=0, description="how long a body may arrive slower than its minimum rate")
    body_deadline_s: float = Field(120.0, gt=0, description="a request body must have arrived whole by then, else 408")
    keepalive_timeout_s: float = Field(5.0, gt=0, description="idle keep-alive connections are closed after this")
    max_connections: int = Field(
        4096,
        ge=16,
        description="open connections at most (bounded further by the open-file limit); past it the oldest idle "
        "connection is closed, or, with none idle, the new one gets 503",
    )
    write_timeout_s: float = Field(
        30.0, gt=0, description="a write not finished by then is answered 503 outcome_unknown (it may still commit)"
    )
    read_timeout_s: float = Field(
        10.0, gt=0, description="a read's store calls not finished by then are answered 503 storage_unavailable"
    )
    workers: int = Field(
        1,
        ge=1,
        le=64,
        description="server processes on one store (zarr: each decides writes in SQLite; s3: each is a replica)",
    )
    worker_threads: int = Field(
        64, ge=4, description="threads for blocking store calls; requests waiting on a busy tile's lock hold one each"
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    access_log: bool = Field(False, description="log every request (uvicorn access log)")

    # -- who may read and write (server/auth.py, docs/api.md "Authentication") --
    auth: bool = Field(
        True, description="require bearer tokens; false is for local development only (anyone may write)"
    )
    auth_reads: Literal["token", "open"] = Field(
        "token", description="'token': reads need a token with read scope; 'open': anyone may read"
    )
    auth_public_key: str | None = Field(None, description="PEM of the Ed25519 public key(s) that verify tokens")
    auth_public_key_file: Path | None = Field(
        None, description="file with the PEM of the Ed25519 public key(s) that verify tokens (several: key rotation)"
    )
    auth_dir: Path | None = Field(
        None,
        description="where a key pair is generated when no public key is configured, and the default revocation"
        " list; default <store>/_nmp_auth",
    )
    auth_revocations_file: Path | None = Field(
        None, description="revoked token ids and subjects, read by every replica; default <auth_dir>/revoked.json"
    )
    auth_audience: str = Field("nmp-tile-service", description="the 'aud' a token must carry")
    auth_leeway_s: float = Field(30.0, ge=0, description="clock skew allowed on 'exp' and 'iat'")
    cors_origins: list[str] = Field(
        default_factory=list, description="web origins allowed to call the API (CORS); none by default"
    )
    rate_limit_writes_per_s: float = Field(0.0, ge=0, description="write requests per second per token subject; 0: off")
    rate_limit_burst: int = Field(20, ge=1, description="writes a subject may send at once before the rate applies")
    history_versions: int = Field(
        8, ge=0, description="previous versions of each tile whose bytes are kept (what quarantine can restore)"
    )
    front: bool = Field(
        False,
        description="zarr backend: a front (deploy/nginx-front.conf, `make serve`) serves version objects from the"
        " store's disk; a GET of a tile answers 307 to its immutable version URL. False: the app serves every byte",
    )
    front_secret: str | None = Field(
        None,
        description="the front's shared secret (deploy/front.py makes one at each start): with it, a request may"
        " name the file its body was written to (X-NMP-Body-File, server/front_body.py); unset: never",
    )
    front_body_dir: Path | None = Field(None, description="the folder the front writes request bodies to")
    decoded_cache_mb: int = Field(
        128, ge=0, description="per worker process: decoded tiles kept in memory by ETag for identity GETs; 0: off"
    )
    # -- the web map (server/routes/viewer.py, docs/api.md "The web map") --
    viewer_export: Path | None = Field(
        None, description="an `nmp-client export-map` folder whose decoded raster and vectors the web map shows"
    )
    viewer_assets: Path | None = Field(
        None,
        description="folder with Leaflet (leaflet.js, leaflet.css, images/) for the web map; default the package's"
        " viewer/vendor/leaflet, which `make viewer-assets` fills",
    )

    def missing_for_backend(self) -> list[str]:
        """The settings the chosen backend needs but lacks, as ``"s3_url (NMP_SERVER_S3_URL, --s3-url)"``."""
        if self.backend != "s3":
            return []
        flags = {"s3_url": "s3-url", "s3_bucket": "bucket", "database_url": "database-url"}
        return [
            f"{name} (NMP_SERVER_{name.upper()}, --{flag})" for name, flag in flags.items() if not getattr(self, name)
        ]

    def s3_credentials(self) -> tuple[str | None, str | None]:
        """The S3 key pair: the settings', else the standard AWS environment variables (None, None: anonymous)."""
        return (
            self.s3_access_key or os.environ.get("AWS_ACCESS_KEY_ID"),
            self.s3_secret_key or os.environ.get("AWS_SECRET_ACCESS_KEY"),
        )

    @property
    def uploads_per_subject(self) -> int:
        """The upload slots one subject may hold (``max_uploads_per_subject``, else half the slots)."""
        share = self.max_uploads_per_subject or max(1, self.max_concurrent_uploads // 2)
        return min(share, self.max_concurrent_uploads)

    @property
    def batch_body_limit(self) -> int:
        """The batch-write body limit in effect (``max_batch_body_bytes``, else ``max_body_bytes``)."""
        return self.max_batch_body_bytes or self.max_body_bytes


@lru_cache
def get_settings() -> ServerSettings:
    """The process-wide settings, read from the environment once."""
    return ServerSettings()
