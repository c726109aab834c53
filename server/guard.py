"""The request guard: per-endpoint body limits, a stalled-body timeout, the upload cap, the last word on errors.

An ASGI middleware just outside FastAPI's exception handlers (and inside the metrics), so that

* a body larger than its endpoint's limit is refused with 413 before it is read (``Content-Length``)
  or as soon as the stream passes the limit (chunked), whoever reads it (our routes or FastAPI's
  JSON parser).  Before answering, the rest of the body is read and dropped for up to
  ``DRAIN_S`` (a "lingering close": most clients send their whole body before they read, and
  would see a reset instead of the 413); if it does not end by then, the connection is closed;
* a body that stops arriving for ``body_timeout_s`` gets 408 instead of holding a task forever;
* at most ``max_concurrent_uploads`` tile uploads (single PUTs and batch writes) are in flight: the
  next one waits up to ``upload_wait_s`` for a slot *before its body is read*, then gets 503
  ``server_busy``, so upload memory is bounded by the slots times the body limit;
* an unexpected exception is logged once and answered with a JSON 500, without re-raising (which
  made uvicorn log a second traceback and drop the keep-alive connection);
* a client that disconnected is not an error: nothing is sent, the metrics count it as 499.

It also runs blocking writes with a deadline (:func:`run_write`): a write that has not finished in
``write_timeout_s`` is answered 503 ``outcome_unknown`` (it may still commit).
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

from nmp.contract.api import API_PREFIX
from nmp.server.errors import NmpServerError, OutcomeUnknown, PayloadTooLarge, RequestTimeout, ServerBusy
from nmp.server.metrics import CLIENT_GONE
from nmp.server.settings import ServerSettings

log = logging.getLogger(__name__)

T = TypeVar("T")

# How long a refused request's unread body is read and dropped before the answer (memory stays flat).
DRAIN_S = 1.0

_TILE_PUT = re.compile(rf"^{re.escape(API_PREFIX)}/maps/[^/]+/tiles/[^/]+/[^/]+$")
_BATCH_WRITE = re.compile(rf"^{re.escape(API_PREFIX)}/maps/[^/]+/tiles:write$")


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
    """The JSON error of ``exc``; ``Retry-After`` where it has one, ``Connection: close`` when asked."""
    headers: dict[str, str] = {}
    if exc.etag and exc.status_code == 412:
        headers["ETag"] = exc.etag
    if exc.retry_after is not None:
        headers["Retry-After"] = str(exc.retry_after)
    if close:
        headers["Connection"] = "close"
    return JSONResponse(exc.body().model_dump(), status_code=exc.status_code, headers=headers)


class _Exchange:
    """One request as the guard sees it: bytes received, whether a response started, why it was cut."""

    def __init__(self, receive: Receive, send: Send, policy: BodyPolicy, body_timeout_s: float) -> None:
        self._receive, self._send = receive, send
        self.policy = policy
        self.body_timeout_s = body_timeout_s
        self.received = 0
        self.body_done = False
        self.started = False
        self.abort: NmpServerError | None = None
        self.client_gone = False

    async def receive(self) -> Message:
        if self.body_done or self.abort is not None:
            return await self._receive()  # e.g. waiting for a disconnect: no deadline
        try:
            async with asyncio.timeout(self.body_timeout_s):
                message = await self._receive()
        except TimeoutError:
            self.abort = RequestTimeout(
                f"the request body stalled: nothing arrived for {self.body_timeout_s:g} s "
                f"({self.received} bytes received)"
            )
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
        self._uploads: asyncio.Semaphore | None = None  # created on the serving loop

    @property
    def uploads(self) -> asyncio.Semaphore:
        if self._uploads is None:
            self._uploads = asyncio.Semaphore(self.settings.max_concurrent_uploads)
        return self._uploads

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
        if policy.upload and not await self._take_upload_slot():
            busy = ServerBusy(
                f"{self.settings.max_concurrent_uploads} uploads are in flight and none finished within "
                f"{self.settings.upload_wait_s:g} s: retry later"
            )
            await self._refuse(busy, scope, receive, send)
            return
        exchange = _Exchange(receive, send, policy, self.settings.body_timeout_s)
        try:
            await self._run(scope, exchange)
        finally:
            if policy.upload:
                self.uploads.release()

    @staticmethod
    async def _refuse(exc: NmpServerError, scope: Scope, receive: Receive, send: Send, *, read: bool = False) -> None:
        """Answer ``exc`` to a request whose body was not (all) ``read``: drop the rest first, close if it goes on."""
        ended = read or await _drain(receive)
        await error_response(exc, close=not ended)(scope, receive, send)

    async def _take_upload_slot(self) -> bool:
        try:
            async with asyncio.timeout(self.settings.upload_wait_s):
                await self.uploads.acquire()
        except TimeoutError:
            return False
        return True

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
