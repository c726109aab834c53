"""The REST contract v1 (docs/api.md): paths, headers, and the JSON bodies, shared by server and client.

Single tile: ``GET|HEAD|PUT /v1/maps/{map_id}/tiles/{tx}/{ty}`` with raw payload bytes.
Batch: ``POST /v1/maps/{map_id}/tiles:read`` (JSON :class:`BatchReadRequest` → batch body of
:class:`BatchReadItem`) and ``POST /v1/maps/{map_id}/tiles:write`` (batch body of
:class:`BatchWriteItem` → JSON :class:`BatchWriteResponse`).  Each tile in a batch succeeds or
fails on its own, with the same conditional rules as the single-tile request.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from nmp.contract.geometry import GridSpec, TileKey
from nmp.contract.observations import MAX_OBSERVATIONS_TEXT, RUN_PATTERN, canonical_observations

API_PREFIX = "/v1"
MAP_ID_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"

TILE_MEDIA_TYPE = "application/octet-stream"
BATCH_MEDIA_TYPE = "application/x-nmp-tile-batch"
WRITER_HEADER = "X-NMP-Writer"
# An opaque client-chosen id per logical write: a retried PUT whose first try did commit gets
# that commit back instead of a 412 (so a lost response never makes the client re-apply).
IDEMPOTENCY_HEADER = "Idempotency-Key"
# Which of the writer's observations the written bytes add, "<run>:<ranges>" (contract/observations.py):
# recorded in the commit, so every observation's application is in the log exactly once.
OBSERVATIONS_HEADER = "X-NMP-Observations"
OBSERVATION_RUN_PATTERN = RUN_PATTERN

# Observation ids in their canonical text form (validated and normalised on input).
ObservationText = Annotated[str, Field(max_length=MAX_OBSERVATIONS_TEXT), AfterValidator(canonical_observations)]


def map_path(map_id: str) -> str:
    return f"{API_PREFIX}/maps/{map_id}"


def tile_path(map_id: str, key: TileKey) -> str:
    return f"{API_PREFIX}/maps/{map_id}/tiles/{key.tx}/{key.ty}"


def version_path(map_id: str, key: TileKey, etag: str, *, zstd: bool = False) -> str:
    """The immutable URL path of one version of a tile (``etag`` as the tile's ETag header gives it).

    Its bytes never change: clients and caches keep them for good (``Cache-Control: immutable``).
    ``zstd``: the stored zstd bytes, sent with ``Content-Encoding: zstd``; else the raw payload.
    """
    return f"{tile_path(map_id, key)}/versions/{etag.strip(chr(34))}{'.zst' if zstd else ''}"


def heads_path(map_id: str) -> str:
    """Freshness of an area in one request: the current ETag of every tile asked for."""
    return f"{map_path(map_id)}/heads"


def batch_read_path(map_id: str) -> str:
    return f"{API_PREFIX}/maps/{map_id}/tiles:read"


def batch_write_path(map_id: str) -> str:
    return f"{API_PREFIX}/maps/{map_id}/tiles:write"


def tiles_path(map_id: str) -> str:
    return f"{API_PREFIX}/maps/{map_id}/tiles"


def commits_path(map_id: str) -> str:
    return f"{API_PREFIX}/maps/{map_id}/commits"


class MapConfig(BaseModel):
    """Configuration of a map layer (the body of ``PUT /v1/maps/{map_id}``)."""

    # strict: "16" for tile_cells is an error, not 16 (request bodies say what they mean).
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    resolution_m: float = Field(0.3, gt=0, le=100, description="metres per prior cell")
    tile_cells: int = Field(128, ge=4, le=1024, description="cells per tile side (T)")
    channels: int = Field(64, ge=1, le=1024, description="feature channels (C)")
    dtype: Literal["float16"] = "float16"
    model: str | None = Field(
        None,
        max_length=128,
        description="identity of the model whose features the layer holds (model.model_digest): a neural prior"
        " only means something to the model that wrote it, so another model is refused like another grid",
    )

    def grid(self) -> GridSpec:
        return GridSpec(self.resolution_m, self.tile_cells, self.channels)


class MapInfo(BaseModel):
    map_id: str
    config: MapConfig
    tiles: int = Field(description="tiles stored")
    bytes: int = Field(description="payload bytes stored (uncompressed)")
    commits: int = Field(description="commits in the log")


class MapList(BaseModel):
    maps: list[MapInfo]


class TileEntry(BaseModel):
    tx: int
    ty: int
    etag: str


class TileListing(BaseModel):
    map_id: str
    tiles: list[TileEntry]


# The most tiles one freshness request may name (a 32 × 32 tile area: 1.2 km across at 38.4 m tiles).
MAX_HEADS_TILES = 1024


class HeadsRequest(BaseModel):
    """``POST /v1/maps/{map_id}/heads``: which versions are current for these tiles (at most
    :data:`MAX_HEADS_TILES`; ``GET …/heads?bbox=`` asks for the tiles intersecting a box instead)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    tiles: list[BatchReadTile] = Field(max_length=MAX_HEADS_TILES)


class TileHeadEntry(BaseModel):
    """A stored tile's current version, and where its immutable bytes lie."""

    tx: int
    ty: int
    etag: str
    sha256: str = Field(description="hex SHA-256 of the payload: check what the URL sends against it")
    url: str = Field(description="the version's immutable URL (raw payload): absolute, or relative to the server")
    url_zstd: str = Field(description="the same version as its stored zstd bytes (Content-Encoding: zstd)")


class TileHeads(BaseModel):
    """The answer of a freshness request: every asked tile that is stored; one not listed is the empty prior."""

    map_id: str
    tiles: list[TileHeadEntry]


class Commit(BaseModel):
    """One entry of the commit log: every successful write appends one."""

    seq: int = Field(description="position in the map's log, increasing")
    map_id: str
    tx: int
    ty: int
    base_etag: str | None = Field(description="the version this write replaced (None for a create)")
    etag: str
    writer: str
    time: datetime
    sha256: str = Field(description="hex SHA-256 of the stored payload bytes")
    observations: str | None = Field(
        None,
        description="the writer's observations these bytes add, '<run>:<ranges>' (e.g. '3f9a0c2be4d1:1-5,7');"
        " None when the write named none",
    )
    delta_bytes: int | None = Field(
        None,
        description="the write arrived as a tile delta of this many bytes (contract.wire) and was committed as"
        " the full tile it makes of its base; None for a full-tile write",
    )


class CommitLog(BaseModel):
    map_id: str
    commits: list[Commit]
    next_after: int | None = Field(None, description="pass as ?after= for the next page; None at the end")


class BatchReadTile(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    tx: int
    ty: int
    if_none_match: str | None = Field(None, description="an ETag the client holds: 304 if still current")


class BatchReadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    tiles: list[BatchReadTile] = Field(max_length=256)


class BatchReadItem(BaseModel):
    """Header item of a batch-read response; ``length`` bytes of payload follow for status 200."""

    tx: int
    ty: int
    status: Literal[200, 304, 404]
    etag: str | None = None


class BatchWriteItem(BaseModel):
    """Header item of a batch-write request; exactly one of ``if_match`` / ``if_none_match`` is required."""

    model_config = ConfigDict(extra="forbid", strict=True)
    tx: int
    ty: int
    if_match: str | None = None
    if_none_match: Literal["*"] | None = None
    idempotency_key: str | None = None
    observations: ObservationText | None = Field(
        None, description="the writer's observations the payload adds, '<run>:<ranges>' (as X-NMP-Observations)"
    )
    payload: Literal["tile", "delta"] = Field(
        "tile",
        description="'tile': the full C×T×T float16 payload; 'delta': the changed cells against the version"
        " if_match names (or the empty prior with if_none_match '*'), committed as a new full version",
    )
    length: int = Field(ge=0)


class BatchWriteResult(BaseModel):
    tx: int
    ty: int
    status: int = Field(description="200 replaced, 201 created, 412 stale or existing, 428 no condition, 4xx invalid")
    etag: str | None = Field(None, description="the new ETag on success, the current one on 412")
    error: str | None = None


class BatchWriteResponse(BaseModel):
    tiles: list[BatchWriteResult]


class ErrorBody(BaseModel):
    """Every 4xx/5xx carries this JSON."""

    error: str = Field(description="a stable machine-readable code, e.g. 'precondition_failed'")
    detail: str = Field(description="what was wrong, for a person")
    etag: str | None = Field(None, description="the tile's current ETag, on 412")


HEALTH_PATH = "/healthz"
METRICS_PATH = "/metrics"


DependencyState = Literal["ok", "timeout", "unavailable"]


class Health(BaseModel):
    """The body of ``GET /healthz``: 200 ``ok`` once the store is open and requests are served; 503
    ``degraded`` while a service the store depends on (backend s3) does not answer its checks."""

    status: Literal["ok", "degraded"] = "ok"
    version: str = Field(description="server package version")
    backend: str = Field(description="storage backend, e.g. 'ZarrTileStore'")
    durable: bool = Field(description="whether acknowledged writes survive a restart")
    maps: int = Field(description="map layers in the store (backend s3: as last read by a background check)")
    database: DependencyState | None = Field(None, description="backend s3: PostgreSQL, as last checked")
    object_store: DependencyState | None = Field(None, description="backend s3: the S3 bucket, as last checked")
    checked_s_ago: float | None = Field(None, description="age of the oldest check behind database/object_store")


# -- administration: revocations and quarantine (docs/api.md "Authentication"; admin scope) -------

ADMIN_PREFIX = f"{API_PREFIX}/admin"
REVOCATIONS_PATH = f"{ADMIN_PREFIX}/revocations"
QUARANTINE_PATH = f"{ADMIN_PREFIX}/quarantine"


class RevokedToken(BaseModel):
    jti: str = Field(min_length=1, max_length=255)
    expires_at: float | None = Field(None, description="the token's exp (unix s), when known: the entry can go after")
    revoked_at: float
    reason: str | None = None


class RevokedSubject(BaseModel):
    subject: str = Field(min_length=1, max_length=255)
    before: float = Field(description="tokens of this subject issued at or before this time (unix s) are revoked")
    reason: str | None = None


class Revocations(BaseModel):
    """The revocation list every replica reads (also the file's format)."""

    tokens: list[RevokedToken] = Field(default_factory=list)
    subjects: list[RevokedSubject] = Field(default_factory=list)


class RevokeRequest(BaseModel):
    """Revoke one token (``jti``) or every token issued so far to a ``subject``: exactly one of them."""

    model_config = ConfigDict(extra="forbid")
    jti: str | None = Field(None, min_length=1, max_length=255)
    subject: str | None = Field(None, min_length=1, max_length=255)
    expires_at: float | None = None
    reason: str | None = Field(None, max_length=1000)


class QuarantineRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    subject: str = Field(min_length=1, max_length=255, description="the writer to undo")
    maps: list[str] | None = Field(None, description="only these maps (default: every map)")
    dry_run: bool = Field(False, description="report what would be restored; change nothing, revoke nothing")
    revoke: bool = Field(True, description="revoke the subject's tokens first (so it cannot write on)")
    reason: str | None = Field(None, max_length=1000)


class QuarantinedTile(BaseModel):
    """What quarantine did to one tile the writer had written."""

    tx: int
    ty: int
    action: Literal["restored", "would_restore", "already_restored", "built_upon", "unrestorable", "conflict"]
    undone: list[int] = Field(default_factory=list, description="seqs of the writer's commits this restore undoes")
    restored_to: str | None = Field(None, description="ETag of the version restored; None: the empty prior")
    etag: str | None = Field(None, description="the restoring commit's new ETag")
    built_upon: list[int] = Field(
        default_factory=list, description="seqs of the writer's commits that other writers built on (left as they are)"
    )
    built_by: list[str] = Field(default_factory=list, description="the writers who built on them")
    detail: str = ""


class QuarantineMapReport(BaseModel):
    map_id: str
    commits: list[Commit] = Field(description="every commit of the writer in this map")
    tiles: list[QuarantinedTile]


class QuarantineReport(BaseModel):
    subject: str
    writer: str = Field(description="writer id of the restoring commits, quarantine:<operator>")
    dry_run: bool
    revoked: RevokedSubject | None = None
    maps: list[QuarantineMapReport]
