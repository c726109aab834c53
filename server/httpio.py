"""HTTP plumbing below the routes: bounded body reading, content codings, header values."""

from __future__ import annotations

from typing import TypeVar

from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from starlette.requests import Request

from nmp.contract.wire import WireError, WireTooLarge, decompress
from nmp.server.errors import InvalidRequest, PayloadTooLarge, UnsupportedMediaType

M = TypeVar("M", bound=BaseModel)

_MAX_HEADER_ID = 255


async def read_body(request: Request, limit: int) -> bytes:
    """The raw request body, refusing (413) more than ``limit`` bytes before buffering them."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"request body of {declared} bytes exceeds the limit of {limit} bytes")
    parts: list[bytes] = []
    size = 0
    async for part in request.stream():
        size += len(part)
        if size > limit:
            raise PayloadTooLarge(f"request body exceeds the limit of {limit} bytes")
        parts.append(part)
    return b"".join(parts)


def _codings(content_encoding: str | None) -> list[str]:
    codings = [c.strip().lower() for c in (content_encoding or "").split(",") if c.strip()]
    return [c for c in codings if c != "identity"]


def coded(content_encoding: str | None) -> bool:
    """Whether ``Content-Encoding`` names a coding other than identity."""
    return bool(_codings(content_encoding))


def check_coding(content_encoding: str | None) -> None:
    """415 unless ``Content-Encoding`` is identity or zstd."""
    if _codings(content_encoding) not in ([], ["zstd"]):
        raise UnsupportedMediaType(f"Content-Encoding {content_encoding!r} is not supported: send identity or zstd")


def decode_content(body: bytes, content_encoding: str | None, limit: int) -> bytes:
    """Undo ``Content-Encoding`` (identity or zstd; anything else is 415), at most ``limit`` bytes out.

    Every zstd frame is decoded (a body of several frames is one stream), with a bounded streaming read.
    """
    if not coded(content_encoding):
        return body
    check_coding(content_encoding)
    try:
        return decompress(body, limit)
    except WireTooLarge as exc:
        raise PayloadTooLarge(str(exc)) from None
    except WireError as exc:
        raise InvalidRequest(str(exc)) from None


def check_media_type(content_type: str | None, *expected: str) -> None:
    """415 unless the ``Content-Type`` (parameters ignored) is one of ``expected``; absent is accepted."""
    if content_type is None:
        return
    media = content_type.split(";", 1)[0].strip().lower()
    if media not in expected:
        raise UnsupportedMediaType(f"Content-Type must be {' or '.join(expected)}, got {content_type!r}")


def accepts_zstd(accept_encoding: str | None) -> bool:
    """Whether ``Accept-Encoding`` (RFC 9110 §12.5.3, with q-values) admits zstd."""
    if not accept_encoding:
        return False
    wildcard = False
    for element in accept_encoding.split(","):
        name, *params = (p.strip() for p in element.split(";"))
        q = 1.0
        for p in params:
            if p.lower().startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        name = name.lower()
        if name == "zstd":
            return q > 0
        if name == "*":
            wildcard = q > 0
    return wildcard


def header_id(value: str | None, header: str, default: str | None) -> str | None:
    """A short printable-ASCII identifier from a request header (writer id, idempotency key)."""
    if value is None:
        return default
    return check_identifier(value.strip(), header)


def check_identifier(value: str, what: str) -> str:
    """1 to 255 printable ASCII characters, no space at either end: what a header can carry (batch items too)."""
    if (
        not value
        or len(value) > _MAX_HEADER_ID
        or not (value.isascii() and value.isprintable())
        or value != value.strip()
    ):
        shown = value if len(value) <= 80 else value[:80] + "…"
        raise InvalidRequest(f"{what} must be 1 to {_MAX_HEADER_ID} printable ASCII characters, got {shown!r}")
    return value


def parse_json_body(model: type[M], body: bytes) -> M:
    """Validate a JSON body (blocking: run it in a worker thread); 422 ``invalid_request`` as FastAPI's own."""
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e["loc"])} for e in exc.errors(include_url=False, include_context=False)]
        raise RequestValidationError(errors) from None
