"""The request guard: per-endpoint body limits, a stalled-body timeout, the upload cap, the last word on errors.

An ASGI middleware just outside FastAPI's exception handlers (and inside the metrics), so that

* a body larger than its endpoint's limit is refused with 413 before it is read (``Content-Length``)
  or as soon as the stream passes the limit (chunked), whoever reads it (our routes or FastAPI's
  JSON parser).  Before answering, the rest of the body is read and dropped for up to
  ``DRAIN_S`` (a "lingering close": most clients send their whole body before they read, and
  would see a reset instead of the 413); if it does not end by then, the connection is closed;
* a body that stops arriving for ``body_timeout_s`` gets 408 instead of holding a task forever;
* a body must also keep an average of ``min_body_rate_bytes_s`` (after ``body_rate_grace_s``) and
  arrive whole within ``body_deadline_s``: a drip of a byte a second cannot hold a slot (408);
* a ``/v1`` request that may carry a body (PUT, POST, PATCH, DELETE) has its token checked from the
  headers *before its body is read*: 401/403 without reading or parsing a byte of it;
* at most ``max_concurrent_uploads`` tile uploads (single PUTs and batch writes) are in flight, at
  most ``uploads_per_subject`` of them one token subject's, and at most
  ``max_upload_bytes_in_flight`` bytes of their bodies (``Content-Length``; the limit when it is
  unknown or the body is zstd-coded): the next one waits up to ``upload_wait_s`` *before its body is
  read*, then gets 503 ``server_busy``, so upload memory is bounded by construction;
* a JSON body (every body that is not an upload) may hold at most ``max_json_elements`` ``,`` and
  ``{`` (counted as it arrives): what parsing it allocates is bounded, not 20 times its size;
* reads reserve the bytes they will answer in :attr:`RequestGuard.reads` (:func:`reserve_read`,
  ``max_read_bytes_in_flight``) until their response is sent; past it 503 ``server_busy``;
* an unexpected exception is logged once and answered with a JSON 500, without re-raising (which
  made uvicorn log a second traceback and drop the keep-alive connection);
* a client that disconnected is not an error: nothing is sent, the metrics count it as 499.

It also runs blocking writes with a deadline (:func:`run_write`): a write that has not finished in
``write_timeout_s`` is answered 503 ``outcome_unknown`` (it may still commit); and blocking reads
(:func:`run_read`): one not done in ``read_timeout_s`` is answered 503 ``storage_unavailable``.
"""

from __future__ import annotations

import asyncio
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import anyio
import anyio.to_thread
from starlette.requests import ClientDisconnect
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from nmp.contract.api import ADMIN_PREFIX, API_PREFIX
from nmp.server.errors import (
    NmpServerError,
    OutcomeUnknown,
    PayloadTooLarge,
    RequestTimeout,
    ServerBusy,
    StorageUnavailable,
)
from nmp.server.metrics import CLIENT_GONE
from nmp.server.settings import ServerSettings

log = logging.getLogger(__name__)

T = TypeVar("T")

# How long a refused request's unread body is read and dropped before the answer (memory stays flat).
DRAIN_S = 1.0

_TILE_PUT = re.compile(rf"^{re.escape(API_PREFIX)}/maps/[^/]+/tiles/[^/]+/[^/]+$")
_BATCH_WRITE = re.compile(rf"^{re.escape(API_PREFIX)}/maps/[^/]+/tiles:write$")
_BATCH_READ = re.compile(rf"^{re.escape(API_PREFIX)}/maps/[^/]+/tiles:read$")
_BODY_METHODS = frozenset({"PUT", "POST", "PATCH", "DELETE"})
# The scope key under which a request's reservations (budget, bytes) wait for its response to be sent.
RESERVED = "nmp.reserved"
GUARD = "nmp.guard"


def required_scope(method: str, path: str) -> str | None:
    """The token scope a request that may carry a body needs, decided from method and path (None: checked later)."""
    if method not in _BODY_METHODS or not (path == API_PREFIX or path.startswith(API_PREFIX + "/")):
        return None
    if path == ADMIN_PREFIX or path.startswith(ADMIN_PREFIX + "/"):
        return "admin"
    if method == "POST" and _BATCH_READ.match(path):
        return "read"
    return "write"


class Admission:
    """Slots and bytes in flight, shared fairly: at most ``slots`` holders, ``per_subject`` of one subject,
    ``nbytes`` bytes (a request larger than all of it is let in alone).  Created on the serving loop."""

    def __init__(self, *, slots: int | None, nbytes: int, per_subject: int | None = None) -> None:
        self.slots, self.nbytes, self.per_subject = slots, nbytes, per_subject
        self.held = 0
        self.bytes_held = 0
        self.by_subject: dict[str, int] = {}
        self._changed = asyncio.Condition()

    def _fits(self, nbytes: int, subject: str | None) -> bool:
        if self.slots is not None and self.held >= self.slots:
            return False
        if subject is not None and self.per_subject is not None and self.by_subject.get(subject, 0) >= self.per_subject:
            return False
        return self.bytes_held == 0 or self.bytes_held + nbytes <= self.nbytes

    async def acquire(self, nbytes: int, subject: str | None, timeout_s: float) -> bool:
        """Take a slot and ``nbytes``; False if that was not possible within ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s), self._changed:
                await self._changed.wait_for(lambda: self._fits(nbytes, subject))
                self.held += 1
                self.bytes_held += nbytes
                if subject is not None:
                    self.by_subject[subject] = self.by_subject.get(subject, 0) + 1
        except TimeoutError:
            return False
        return True

    async def release(self, nbytes: int, subject: str | None) -> None:
        async with self._changed:
            self.held -= 1
            self.bytes_held -= nbytes
            if subject is not None:
                left = self.by_subject.get(subject, 1) - 1
                if left:
                    self.by_subject[subject] = left
                else:
                    self.by_subject.pop(subject, None)
            self._changed.notify_all()


async def reserve_read(scope: Scope, nbytes: int, what: str) -> None:
    """Reserve ``nbytes`` of the reads budget until this request's response is sent; 503 if there is no room.

    Without the guard (a route called some other way) nothing is reserved.
    """
    guard: RequestGuard | None = scope.get(GUARD)
    if guard is None or nbytes <= 0:
        return
    budget = guard.reads
    if not await budget.acquire(nbytes, None, guard.settings.read_wait_s):
        raise ServerBusy(
            f"{budget.bytes_held} bytes of reads are being answered (limit {budget.nbytes}); {what} of {nbytes} bytes"
            " must wait: retry later"
        )
    scope.setdefault(RESERVED, []).append((budget, nbytes, None))


@dataclass(frozen=True)
class BodyPolicy:
    """How much body an endpoint takes, and whether it counts as an upload (holds a slot)."""

    limit: int
    upload: bool


def body_policy(method: str, path: str, settings: ServerSettings) -> BodyPolicy:
    """The body policy of a request, from its method and path (before routing, so it applies to 404s too)."""
    if method == "PUT" and _TILE_PUT.match(path):
        return BodyPolicy(settings.max_body_bytes, upload=True)
    if method == "POST" and _BATCH_WRITE.match(path):
        return BodyPolicy(settings.batch_body_limit, upload=True)
    return BodyPolicy(settings.max_json_body_bytes, upload=False)


class _BodyAbort(Exception):
    """Raised out of ``receive`` when the body is too large or stalled; the guard answers it."""


def _declared_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            return int(value) if value.isdigit() else None
    return None


def error_response(exc: NmpServerError, *, close: bool = False) -> JSONResponse:
    """The JSON error of ``exc``, with its ``Retry-After``/``WWW-Authenticate``; ``Connection: close`` if asked."""
    headers: dict[str, str] = {}
    if exc.www_authenticate:
        headers["WWW-Authenticate"] = exc.www_authenticate
    if exc.etag and exc.status_code == 412:
        headers["ETag"] = exc.etag
    if exc.retry_after is not None:
        headers["Retry-After"] = str(exc.retry_after)
    if close:
        headers["Connection"] = "close"
    return JSONResponse(exc.body().model_dump(), status_code=exc.status_code, headers=headers)


class _Exchange:
    """One request as the guard sees it: bytes received, whether a response started, why it was cut."""

    def __init__(self, receive: Receive, send: Send, policy: BodyPolicy, settings: ServerSettings) -> None:
        self._receive, self._send = receive, send
        self.policy = policy
        self.body_timeout_s = settings.body_timeout_s
        self.min_rate = settings.min_body_rate_bytes_s
        self.grace_s = settings.body_rate_grace_s
        self.deadline_s = settings.body_deadline_s
        self.json_elements = None if policy.upload else settings.max_json_elements
        self.elements = 0
        self.start = asyncio.get_running_loop().time()
        self.received = 0
        self.body_done = False
        self.started = False
        self.abort: NmpServerError | None = None
        self.client_gone = False

    async def receive(self) -> Message:
        if self.body_done or self.abort is not None:
            return await self._receive()  # e.g. waiting for a disconnect: no deadline
        now = asyncio.get_running_loop().time()
        # The next message must come before the stall timeout, the total deadline, and the moment the
        # average rate since the start falls below the minimum (after the grace period).
        limits = [
            (now + self.body_timeout_s, f"nothing arrived for {self.body_timeout_s:g} s"),
            (self.start + self.deadline_s, f"the body did not arrive whole within {self.deadline_s:g} s"),
        ]
        if self.min_rate > 0:
            slow = f"the body arrived slower than {self.min_rate:g} bytes/s (after {self.grace_s:g} s)"
            limits.append((self.start + self.grace_s + self.received / self.min_rate, slow))
        when, why = min(limits)
        try:
            async with asyncio.timeout_at(when):
                message = await self._receive()
        except TimeoutError:
            self.abort = RequestTimeout(f"the request body stalled: {why} ({self.received} bytes received)")
            raise _BodyAbort from None
        if message["type"] == "http.disconnect":
            self.client_gone = True
        elif message["type"] == "http.request":
            self.received += len(message.get("body", b""))
            self.body_done = not message.get("more_body", False)
            if self.received > self.policy.limit:
                self.abort = PayloadTooLarge(
                    f"request body exceeds the limit of {self.policy.limit} bytes for this endpoint"
                )
                raise _BodyAbort
            if self.json_elements is not None:
                body = message.get("body", b"")
                self.elements += body.count(b",") + body.count(b"{")
                if self.elements > self.json_elements:
                    self.abort = PayloadTooLarge(
                        f"the JSON body has more than {self.json_elements} elements (',' and '{{') for this endpoint"
                    )
                    raise _BodyAbort
        return message

    async def send(self, message: Message) -> None:
        if self.abort is not None or self.client_gone:
            return  # the guard answers an abort itself; nobody listens to a gone client
        if message["type"] == "http.response.start":
            self.started = True
        await self._send(message)


class RequestGuard:
    """See the module docstring.  One per app; ``uploads`` is the upload-slot semaphore."""

    def __init__(self, app: ASGIApp, settings: ServerSettings) -> None:
        self.app = app
        self.settings = settings
        self._uploads: Admission | None = None  # created on the serving loop
        self._reads: Admission | None = None

    @property
    def uploads(self) -> Admission:
        if self._uploads is None:
            s = self.settings
            self._uploads = Admission(
                slots=s.max_concurrent_uploads, nbytes=s.max_upload_bytes_in_flight, per_subject=s.uploads_per_subject
            )
        return self._uploads

    @property
    def reads(self) -> Admission:
        if self._reads is None:
            self._reads = Admission(slots=None, nbytes=self.settings.max_read_bytes_in_flight)
        return self._reads

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        policy = body_policy(scope["method"], scope["path"], self.settings)
        declared = _declared_length(scope)
        if declared is not None and declared > policy.limit:
            exc = PayloadTooLarge(f"request body of {declared} bytes exceeds the limit of {policy.limit} bytes")
            await self._refuse(exc, scope, receive, send)
            return
        try:
            subject = self._check_token(scope)
        except NmpServerError as exc:  # 401/403 from the headers alone: the body is dropped, never parsed
            await self._refuse(exc, scope, receive, send)
            return
        nbytes = _upload_bytes(scope, declared, policy) if policy.upload else 0
        if policy.upload and not await self.uploads.acquire(nbytes, subject, self.settings.upload_wait_s):
            await self._refuse(self._busy(subject), scope, receive, send)
            return
        scope[GUARD] = self
        exchange = _Exchange(receive, send, policy, self.settings)
        try:
            await self._run(scope, exchange)
        finally:
            if policy.upload:
                await self.uploads.release(nbytes, subject)
            for budget, held, who in scope.pop(RESERVED, ()):
                await budget.release(held, who)

    def _check_token(self, scope: Scope) -> str | None:
        """The verified token subject of a request that may carry a body (None: no token or none needed).

        Raises the 401/403 the route's access dependency would, from the headers alone.
        """
        needed = required_scope(scope["method"], scope["path"])
        app = scope.get("app")
        auth = getattr(getattr(app, "state", None), "auth", None)
        if needed is None or auth is None or not auth.enabled:
            return None
        authorization = None
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                authorization = value.decode("latin-1")
                break
        principal = auth.authenticate(authorization)
        if needed != "read" or auth.reads == "token":
            auth.require(principal, needed)
        return None if principal is None else principal.subject

    def _busy(self, subject: str | None) -> ServerBusy:
        s, up = self.settings, self.uploads
        mine = up.by_subject.get(subject, 0) if subject is not None else 0
        if subject is not None and mine >= s.uploads_per_subject:
            why = f"{subject!r} has {mine} uploads in flight, its share of the {s.max_concurrent_uploads} slots"
        else:
            why = f"{up.held} uploads ({up.bytes_held} bytes) are in flight"
        return ServerBusy(f"{why}, and none finished within {s.upload_wait_s:g} s: retry later")

    @staticmethod
    async def _refuse(exc: NmpServerError, scope: Scope, receive: Receive, send: Send, *, read: bool = False) -> None:
        """Answer ``exc`` to a request whose body was not (all) ``read``: drop the rest first, close if it goes on."""
        ended = read or await _drain(receive)
        await error_response(exc, close=not ended)(scope, receive, send)

    async def _run(self, scope: Scope, exchange: _Exchange) -> None:
        try:
            await self.app(scope, exchange.receive, exchange.send)
        except _BodyAbort:
            pass  # answered below
        except ClientDisconnect:
            exchange.client_gone = True
        except Exception as exc:
            if exchange.client_gone:
                log.info("%s %s: client disconnected (%s)", scope["method"], scope["path"], type(exc).__name__)
            elif exchange.abort is None:
                log.error("%s %s failed", scope["method"], scope["path"], exc_info=exc)
                if exchange.started:
                    raise  # half a response is out: only closing the connection is left (uvicorn does it)
                internal = NmpServerError(f"{type(exc).__name__}: {exc}")
                await error_response(internal)(scope, exchange._receive, exchange._send)
                return
        if exchange.abort is not None and not exchange.started and not exchange.client_gone:
            if isinstance(exchange.abort, RequestTimeout):  # a stalled body will not end: close at once
                await error_response(exchange.abort, close=True)(scope, exchange._receive, exchange._send)
            else:
                await self._refuse(exchange.abort, scope, exchange._receive, exchange._send, read=exchange.body_done)
        elif exchange.client_gone:
            scope[CLIENT_GONE] = True
            log.debug("%s %s: client disconnected", scope["method"], scope["path"])


def _upload_bytes(scope: Scope, declared: int | None, policy: BodyPolicy) -> int:
    """What an upload may hold: its ``Content-Length``; the limit if unknown or content-coded (zstd)."""
    for name, value in scope.get("headers", ()):
        if name == b"content-encoding" and value.strip().lower() not in (b"", b"identity"):
            return policy.limit
    return policy.limit if declared is None else declared


async def _drain(receive: Receive) -> bool:
    """Read and drop a request's remaining body for at most :data:`DRAIN_S`; True if it ended."""
    try:
        async with asyncio.timeout(DRAIN_S):
            while True:
                message = await receive()
                if message["type"] != "http.request":
                    return False  # the client went away
                if not message.get("more_body", False):
                    return True
    except TimeoutError:
        return False


async def run_write(fn: Callable[[], T], timeout_s: float) -> T:
    """Run a blocking store write in a worker thread; 503 ``outcome_unknown`` if it takes over ``timeout_s``.

    The thread is not stopped (a write cannot be cancelled halfway): it may still commit, which is
    exactly why the answer is "unknown" rather than a failure.
    """
    with anyio.move_on_after(timeout_s):
        return await anyio.to_thread.run_sync(fn, abandon_on_cancel=True)
    raise OutcomeUnknown(
        f"the write did not finish within {timeout_s:g} s and may still commit: retry with the same "
        "Idempotency-Key to learn its outcome"
    )


async def run_read(fn: Callable[[], T], timeout_s: float) -> T:
    """Run a blocking store call that changes nothing in a worker thread; 503 ``storage_unavailable``
    if it is not done within ``timeout_s``, the wait for a free thread included (a hung database
    holds its threads until its own timeouts end the calls: the bound holds while they pile up)."""
    with anyio.move_on_after(timeout_s):
        return await anyio.to_thread.run_sync(fn, abandon_on_cancel=True)
    raise StorageUnavailable(f"the store did not answer within {timeout_s:g} s; nothing was changed: retry")
