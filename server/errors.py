"""The server's error hierarchy.

Every error the storage layer or a route raises on purpose is a :class:`NmpServerError`; the app
turns it into a JSON :class:`contract.api.ErrorBody` with the class's HTTP status and stable
``code``.  Foreign exceptions (``WireError``, ``sqlite3.Error``, zarr's) are converted where they
are caught, never leaked to a client as a bare 500 traceback.

::

    NmpServerError
    ├── NotFound                    404
    │   ├── MapNotFound                 map_not_found
    │   └── TileNotFound                tile_not_found
    ├── InvalidRequest              400 invalid_request
    │   ├── InvalidTile                 invalid_tile           (wrong size, NaN/Inf)
    │   ├── TileOutOfRange              tile_out_of_range
    │   ├── InvalidPrecondition         invalid_precondition   (If-Match syntax)
    │   ├── InvalidBatch                invalid_batch          (batch framing)
    │   └── UnprocessableRequest    422 invalid_request        (well-formed, but cannot be done: a map too big)
    │       └── InvalidMapId            invalid_map_id         (a name the store uses for its own files)
    ├── Unauthorized                401 unauthorized           (no, bad, expired or revoked token; WWW-Authenticate)
    ├── Forbidden                   403 insufficient_scope / forbidden_origin
    ├── RequestTimeout              408 request_timeout        (the body stalled)
    ├── MapConfigConflict           409 map_config_conflict
    ├── PreconditionFailed          412 precondition_failed    (carries the current ETag)
    ├── PayloadTooLarge             413 payload_too_large
    ├── ResponseTooLarge            413 response_too_large     (a batch read that could answer too many bytes)
    ├── UnsupportedMediaType        415 unsupported_media_type
    ├── IdempotencyKeyReused        422 idempotency_key_reused (carries the committed ETag)
    ├── PreconditionRequired        428 precondition_required
    ├── RateLimited                 429 rate_limited           (per token subject; Retry-After)
    ├── ServerBusy                  503 server_busy            (too many uploads in flight; Retry-After)
    └── StorageError                500 storage_error          (the metadata contradicts itself: a bug)
        ├── StorageUnavailable      503 storage_unavailable    (I/O failed; nothing was stored; Retry-After)
        ├── OutcomeUnknown          503 outcome_unknown        (intent durable, not committed: it may still)
        └── InsufficientStorage     507 insufficient_storage   (disk full; nothing was stored; Retry-After)

A retry of an ``outcome_unknown`` write with the same Idempotency-Key returns the real outcome
once the store can settle it (until then, ``outcome_unknown`` again).
"""

from __future__ import annotations

import math

from nmp.contract.api import ErrorBody


class NmpServerError(Exception):
    """Base class: an error with an HTTP status and a stable machine-readable code."""

    status_code: int = 500
    code: str = "internal_error"
    retry_after: int | None = None  # seconds, sent as Retry-After (503, 507)
    www_authenticate: str | None = None  # sent as WWW-Authenticate (401, 403 of a token)

    def __init__(self, detail: str, *, etag: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.etag = etag

    def body(self) -> ErrorBody:
        return ErrorBody(error=self.code, detail=self.detail, etag=self.etag)


class NotFound(NmpServerError):
    status_code = 404
    code = "not_found"


class MapNotFound(NotFound, KeyError):
    code = "map_not_found"

    def __init__(self, map_id: str) -> None:
        super().__init__(f"map {map_id!r} does not exist (create it with PUT /v1/maps/{map_id})")
        self.map_id = map_id

    def __str__(self) -> str:  # KeyError would quote the message
        return self.detail


class TileNotFound(NotFound):
    code = "tile_not_found"


class InvalidRequest(NmpServerError, ValueError):
    status_code = 400
    code = "invalid_request"


class InvalidTile(InvalidRequest):
    code = "invalid_tile"


class TileOutOfRange(InvalidRequest):
    code = "tile_out_of_range"


class InvalidPrecondition(InvalidRequest):
    code = "invalid_precondition"


class InvalidBatch(InvalidRequest):
    code = "invalid_batch"


class UnprocessableRequest(InvalidRequest):
    """A well-formed request that cannot be carried out as asked (e.g. a map whose tiles exceed the body limit)."""

    status_code = 422


class InvalidMapId(UnprocessableRequest):
    """A map id that names one of the store's own files (``zarr.json``, ``nmp-meta.sqlite3-wal``, …)."""

    code = "invalid_map_id"


class Unauthorized(NmpServerError):
    """No token where one is needed, or one that is not valid (RFC 6750 §3: with a WWW-Authenticate challenge)."""

    status_code = 401
    code = "unauthorized"

    def __init__(self, detail: str, *, error: str | None = "invalid_token") -> None:
        super().__init__(detail)
        # RFC 6750 §3.1: no error code when the request carried no token at all
        self.www_authenticate = 'Bearer realm="nmp"' + (
            f', error="{error}", error_description="{_quoted(detail)}"' if error else ""
        )


class Forbidden(NmpServerError):
    """A valid token without the scope the request needs, or a write from a foreign web page."""

    status_code = 403
    code = "forbidden"

    def __init__(self, detail: str, *, code: str = "forbidden", scope: str | None = None) -> None:
        super().__init__(detail)
        self.code = code
        if scope is not None:
            self.www_authenticate = f'Bearer realm="nmp", error="insufficient_scope", scope="{scope}"'


def _quoted(text: str) -> str:
    """A header quoted-string's content: printable ASCII without quote or backslash."""
    return "".join(c for c in text if c.isascii() and c.isprintable() and c not in '"\\')


class RequestTimeout(NmpServerError):
    status_code = 408
    code = "request_timeout"


class MapConfigConflict(NmpServerError):
    status_code = 409
    code = "map_config_conflict"


class PreconditionFailed(NmpServerError):
    """The tile's current version is not the one the request was conditioned on."""

    status_code = 412
    code = "precondition_failed"

    def __init__(self, current_etag: str | None, detail: str | None = None) -> None:
        if detail is None:
            detail = (
                f"the tile's current version is {current_etag}: fetch it, re-apply your update and retry"
                if current_etag
                else "the tile does not exist yet (send If-None-Match: * to create it)"
            )
        super().__init__(detail, etag=current_etag)

    @property
    def current_etag(self) -> str | None:
        return self.etag


class PayloadTooLarge(NmpServerError):
    status_code = 413
    code = "payload_too_large"


class ResponseTooLarge(NmpServerError):
    """A batch read whose answer could exceed ``max_batch_read_bytes``: ask for fewer tiles at once."""

    status_code = 413
    code = "response_too_large"


class UnsupportedMediaType(NmpServerError):
    status_code = 415
    code = "unsupported_media_type"


class IdempotencyKeyReused(NmpServerError):
    """An Idempotency-Key that already committed different bytes to this tile."""

    status_code = 422
    code = "idempotency_key_reused"


class PreconditionRequired(NmpServerError):
    status_code = 428
    code = "precondition_required"

    def __init__(self, detail: str | None = None) -> None:
        super().__init__(
            detail
            or "a tile write must be conditional: send If-Match: <etag> to replace a version, "
            "or If-None-Match: * to create the tile"
        )


class RateLimited(NmpServerError):
    status_code = 429
    code = "rate_limited"

    def __init__(self, detail: str, *, retry_after_s: float) -> None:
        super().__init__(detail)
        self.retry_after = max(1, math.ceil(retry_after_s))


class StorageError(NmpServerError):
    status_code = 500
    code = "storage_error"


class ServerBusy(NmpServerError):
    """Too many uploads in flight (or connections busy): nothing was read or stored; retry shortly."""

    status_code = 503
    code = "server_busy"
    retry_after = 1


class StorageUnavailable(StorageError):
    """The store could not read or write (I/O error, a pending write it cannot settle); nothing was stored."""

    status_code = 503
    code = "storage_unavailable"
    retry_after = 5


class OutcomeUnknown(StorageError):
    """The write's intent is durable but it did not commit yet: it may still commit (roll-forward).

    Retry with the same Idempotency-Key to learn the outcome.
    """

    status_code = 503
    code = "outcome_unknown"
    retry_after = 5


class InsufficientStorage(StorageError):
    """The disk (or the metadata database) is full; nothing was stored."""

    status_code = 507
    code = "insufficient_storage"
    retry_after = 30
