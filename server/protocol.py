"""The connection layer: uvicorn's h11 protocol with the limits it lacks, the open-file limit, a quiet log.

uvicorn closes a keep-alive connection that stays silent (``timeout_keep_alive``), but every byte
resets that timer, so a client that sends its request head one byte at a time (slowloris) holds a
connection forever; and it accepts connections until the process runs out of file descriptors,
after which every accept fails and logs a traceback.  :func:`protocol_class` returns a subclass
of uvicorn's ``H11Protocol`` that adds:

* a **head timeout**: from a connection's start, or the end of its previous response, a complete
  request head must arrive within ``header_timeout_s``; else 408 (when part of one arrived) and close;
* a **head size limit** that holds for complete heads too (h11's ``max_incomplete_event_size``
  only bounds a head still arriving): over ``max_header_bytes`` is 431 and close;
* a **connection cap**: past ``max_connections`` the connection idle longest (waiting for a request
  head: a slowloris, or a keep-alive between requests) is closed to make room; when none is idle
  the new connection gets 503 ``server_busy`` and is closed;
* JSON bodies for the 400s h11 itself answers (malformed request, head over ``max_header_bytes``).

The cap must stay below the open-file limit: :func:`raise_open_file_limit` lifts the soft limit to
the hard one and :func:`connection_budget` keeps room for the store's own files and threads.
:class:`RepeatFilter` keeps one line per message per interval, so no error floods the log.
"""

from __future__ import annotations

import http
import json
import logging
import re
import resource
import time
from collections import OrderedDict
from typing import Any, ClassVar

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from nmp.server.settings import ServerSettings

log = logging.getLogger(__name__)

_SHED_LINGER_S = 1.0  # how long a refused connection may still send before it is closed


def raw_error(status: int, code: str, detail: str, *, retry_after: int | None = None) -> bytes:
    """A complete ``Connection: close`` HTTP/1.1 response with our JSON error body, as bytes."""
    body = json.dumps({"error": code, "detail": detail, "etag": None}).encode()
    head = [
        f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}",
        "content-type: application/json",
        f"content-length: {len(body)}",
        "connection: close",
    ]
    if retry_after is not None:
        head.append(f"retry-after: {retry_after}")
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


class GuardedH11Protocol(H11Protocol):
    """One HTTP/1.1 connection; see the module docstring.  Configure through :func:`protocol_class`."""

    header_timeout_s: ClassVar[float] = 10.0
    max_header_bytes: ClassVar[int] = 16 * 1024
    max_connections: ClassVar[int] = 4096
    # The connections of one server that wait for a request head, longest-waiting first.
    idle: ClassVar[OrderedDict[GuardedH11Protocol, None]] = OrderedDict()
    evicted: ClassVar[list[int]] = [0]  # counters shared by the server's connections
    shed: ClassVar[list[int]] = [0]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_timer: Any = None  # asyncio.TimerHandle while waiting for a request head
        self._waiting_from: object = None  # the cycle current when the wait began
        self._partial_head = False
        self._head_start = bytearray()  # the first bytes of the head being waited for (at most the limit)
        self._head_fits = False  # its end was seen within max_header_bytes
        self._refused = False

    # -- asyncio.Protocol ----------------------------------------------------------------------

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections and not self._evict_one():
            self._refuse()
            return
        self._await_head()

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return  # read and dropped, so that closing does not reset the connection
        if self._head_timer is not None:
            self._partial_head = True
            if self._head_too_large(data):
                detail = f"the request line and headers exceed {self.max_header_bytes} bytes"
                self.transport.write(raw_error(431, "request_header_too_large", detail))
                self._stop_waiting()
                self._close()
                return
        super().data_received(data)
        if self._head_timer is not None and self.cycle is not self._waiting_from:
            self._stop_waiting()  # a request head arrived: the connection is busy now

    def connection_lost(self, exc: Exception | None) -> None:
        self._stop_waiting()
        super().connection_lost(exc)

    # -- uvicorn hooks -------------------------------------------------------------------------

    def on_response_complete(self) -> None:
        finished = self.cycle
        super().on_response_complete()
        if not self.transport.is_closing() and self.cycle is finished:
            self._await_head()  # keep-alive: waiting for the next head (a pipelined one already started)

    def send_400_response(self, msg: str) -> None:
        detail = f"{msg} (malformed request line or headers, or a head over the size limit)"
        self.transport.write(raw_error(400, "invalid_http", detail))
        self.transport.close()

    # -- waiting for a request head --------------------------------------------------------------

    def _await_head(self) -> None:
        self._stop_waiting()
        self._waiting_from = self.cycle
        self._partial_head = False
        self._head_start.clear()
        self._head_fits = False
        self.idle[self] = None
        self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timed_out)

    def _head_too_large(self, data: bytes) -> bool:
        if self._head_fits:
            return False
        room = self.max_header_bytes + 4 - len(self._head_start)
        self._head_start += data[: max(room, 0)]
        ends = [i for i in (self._head_start.find(b"\r\n\r\n"), self._head_start.find(b"\n\n")) if i >= 0]
        if ends:
            self._head_fits = min(ends) <= self.max_header_bytes
            return not self._head_fits
        return len(self._head_start) > self.max_header_bytes

    def _stop_waiting(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None
        self.idle.pop(self, None)

    def _head_timed_out(self) -> None:
        self._head_timer = None
        self.idle.pop(self, None)
        if self.transport.is_closing():
            return
        if self._partial_head and self.conn.their_state is h11.IDLE:
            detail = f"the request head did not arrive complete within {self.header_timeout_s:g} s"
            self.transport.write(raw_error(408, "request_timeout", detail))
        self._close()

    def _close(self) -> None:
        try:
            self.conn.send(h11.ConnectionClosed())
        except h11.LocalProtocolError:
            pass  # mid-message: the close is abrupt anyway
        self.transport.close()

    # -- the connection cap ----------------------------------------------------------------------

    def _evict_one(self) -> bool:
        """Close the connection that has waited longest for a request head; False if none waits."""
        while self.idle:
            victim, _ = self.idle.popitem(last=False)
            if victim is not self and not victim.transport.is_closing():
                victim._stop_waiting()
                victim._close()
                self.evicted[0] += 1
                return True
        return False

    def _refuse(self) -> None:
        self._refused = True
        self.shed[0] += 1
        detail = f"the server has {self.max_connections} connections open, all busy: retry shortly"
        self.transport.write(raw_error(503, "server_busy", detail, retry_after=1))
        if self.transport.can_write_eof():
            self.transport.write_eof()  # the client reads the 503, then closes; we drop what it sends
        self.loop.call_later(_SHED_LINGER_S, self.transport.close)


def protocol_class(*, header_timeout_s: float, max_header_bytes: int, max_connections: int) -> type[GuardedH11Protocol]:
    """A protocol class for ``uvicorn.Config(http=...)`` with its own limits and idle registry (one per server)."""
    return type(
        "NmpH11Protocol",
        (GuardedH11Protocol,),
        {
            "header_timeout_s": header_timeout_s,
            "max_header_bytes": max_header_bytes,
            "max_connections": max_connections,
            "idle": OrderedDict(),
            "evicted": [0],
            "shed": [0],
        },
    )


# Query parameters whose values are secrets (a token sent where it does not belong is refused, and never logged).
_SECRET_PARAM = re.compile(
    r"(?i)([?&;](?:access_token|id_token|refresh_token|token|jwt|auth|authorization|bearer|api_key|apikey|key|"
    r"secret|password|passwd|signature|sig|code)=)[^&;#\s]*"
)
# Anything shaped like a JWT (three base64url parts, the first a JSON header), wherever it appears.
_JWT = re.compile(r"eyJ[A-Za-z0-9_-]{4,}\.[A-Za-z0-9_-]{4,}\.[A-Za-z0-9_-]*")
REDACTED = "REDACTED"


def redact(text: str) -> str:
    """``text`` (a request target) with token-like query values and JWTs replaced by ``REDACTED``."""
    text = _SECRET_PARAM.sub(lambda m: m.group(1) + REDACTED, text)
    return _JWT.sub(REDACTED, text)


class RedactFilter(logging.Filter):
    """On ``uvicorn.access``: the request target of every access-log line goes through :func:`redact`."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.msg, str):
            record.msg = redact(record.msg)
        return True


def install_redact_filter() -> None:
    """Put one :class:`RedactFilter` on the ``uvicorn.access`` logger (idempotent)."""
    access = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactFilter) for f in access.filters):
        access.addFilter(RedactFilter())


def uvicorn_config(app: Any, settings: ServerSettings, *, max_connections: int | None = None) -> uvicorn.Config:
    """How ``nmp-server`` runs ``app``: the guarded protocol and the connection limits of ``settings``.

    The access log (``access_log``) never shows a token: :class:`RedactFilter` rewrites its targets.
    """
    config = uvicorn.Config(
        app,
        http=protocol_class(
            header_timeout_s=settings.header_timeout_s,
            max_header_bytes=settings.max_header_bytes,
            max_connections=max_connections or settings.max_connections,
        ),
        timeout_keep_alive=settings.keepalive_timeout_s,  # type: ignore[arg-type]  # a float works
        h11_max_incomplete_event_size=settings.max_header_bytes,
        log_level=settings.log_level,
        access_log=settings.access_log,
        lifespan="on",
        timeout_graceful_shutdown=5,
    )
    install_redact_filter()  # after uvicorn.Config, which (re)configures its loggers
    return config


def raise_open_file_limit() -> int:
    """Lift the soft RLIMIT_NOFILE to the hard limit (no privilege needed); the soft limit now in effect."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 16)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError) as exc:
            log.warning("cannot raise the open-file limit from %d to %d: %s", soft, target, exc)
    return soft


def connection_budget(max_connections: int, open_file_limit: int, worker_threads: int) -> int:
    """``max_connections``, lowered to leave descriptors for the store (SQLite, chunk files per thread, logs)."""
    reserve = 2 * worker_threads + 128
    return max(16, min(max_connections, open_file_limit - reserve))


_DIGITS = re.compile(r"\d+")


class RepeatFilter(logging.Filter):
    """Passes the first record of each message per ``interval_s`` and counts the rest (no log floods)."""

    def __init__(self, interval_s: float = 10.0, max_keys: int = 1024) -> None:
        super().__init__()
        self.interval_s = interval_s
        self.max_keys = max_keys
        self._seen: dict[tuple[str, str], list[float]] = {}  # (logger, message) → [last shown, suppressed]

    def filter(self, record: logging.LogRecord) -> bool:
        decided = getattr(record, "_nmp_repeat", None)
        if decided is not None:  # the same record at a second handler
            return decided
        record._nmp_repeat = passed = self._decide(record)
        return passed

    def _decide(self, record: logging.LogRecord) -> bool:
        # The message with its numbers masked: one tile after another is a repeat, another error is not.
        key = (record.name, _DIGITS.sub("#", record.getMessage())[:200])
        now = time.monotonic()
        entry = self._seen.get(key)
        if entry is not None and now - entry[0] < self.interval_s:
            entry[1] += 1
            return False
        if len(self._seen) >= self.max_keys:
            self._seen.clear()
        if entry is not None and entry[1]:
            record.msg = f"{record.msg} [and {int(entry[1])} more like it in the last {self.interval_s:g} s]"
        self._seen[key] = [now, 0]
        return True


def install_repeat_filter(interval_s: float = 10.0) -> RepeatFilter:
    """Put one :class:`RepeatFilter` on the handlers of the root and uvicorn loggers."""
    flt = RepeatFilter(interval_s)
    for name in ("", "uvicorn", "uvicorn.error", "uvicorn.access"):
        for handler in logging.getLogger(name).handlers:
            handler.addFilter(flt)
    return flt
