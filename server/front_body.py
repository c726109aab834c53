"""Request bodies the front wrote to disk: the app reads the file instead of the socket.

Behind the single-machine front (deploy/nginx-front.conf), nginx receives a tile PUT's body itself
(``client_body_in_file_only``) and passes the app a request without one, naming the file in
``X-NMP-Body-File`` — so the megabyte never crosses a second socket nor Python's HTTP parser, which cost
the app as much CPU as the store's whole write (docs/benchmarks.md, "serving").  The app trusts the header
only with the front's secret (``X-NMP-Front-Secret``, made by deploy/front.py at each start and known to
nginx and the app alone) and only for a regular file directly inside the front's body folder; any other
request carrying these headers is refused (400), so a client cannot make the app read a file of its
choosing.  The routes see an ordinary request: its ``Content-Length`` is the file's size and its body
arrives a megabyte at a time when it is read (after the upload guard admitted it), so every limit,
guard and memory budget works as it does without the front.
"""

from __future__ import annotations

import hmac
import os
import stat
from pathlib import Path

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from nmp.server.errors import InvalidRequest
from nmp.server.guard import error_response

BODY_FILE = b"x-nmp-body-file"
FRONT_SECRET = b"x-nmp-front-secret"
_CHUNK_BYTES = 1 << 20  # a body message: one 1 MiB tile, a page-cache copy on the loop (0.1 ms)


class FrontBody:
    """ASGI middleware: a request whose body the front left in a file gets that file as its body."""

    def __init__(self, app: ASGIApp, secret: str | None, folder: Path | None) -> None:
        self.app = app
        self.secret = None if secret is None else secret.encode()
        self.folder = None if folder is None else str(Path(folder).resolve())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        named = claimed = None
        for name, value in scope["headers"]:
            if name == BODY_FILE:
                named = value
            elif name == FRONT_SECRET:
                claimed = value
        if named is None and claimed is None:
            await self.app(scope, receive, send)
            return
        try:
            fd, size = self._open(named, claimed)
        except InvalidRequest as exc:
            await error_response(exc)(scope, receive, send)
            return
        headers = [(k, v) for k, v in scope["headers"] if k not in (BODY_FILE, FRONT_SECRET, b"content-length")]
        headers.append((b"content-length", str(size).encode()))
        offset, given = 0, False

        async def from_file() -> Message:
            # Read when the route asks, a megabyte at a time, as a socket would give it: the upload guard
            # admits the request by its Content-Length first, and a refused one is drained chunk by chunk.
            nonlocal offset, given
            if given:
                return await receive()  # the connection's own messages (a disconnect)
            chunk = b"" if fd is None else _read_at(fd, offset, min(_CHUNK_BYTES, size - offset))
            offset += len(chunk)
            given = offset >= size
            return {"type": "http.request", "body": chunk, "more_body": not given}

        try:
            await self.app({**scope, "headers": headers}, from_file, send)
        finally:
            if fd is not None:
                os.close(fd)

    def _open(self, named: bytes | None, claimed: bytes | None) -> tuple[int | None, int]:
        """The open body file the front named and its size (None, 0: the request has no body)."""
        if self.secret is None or claimed is None or not hmac.compare_digest(claimed, self.secret):
            raise InvalidRequest("X-NMP-Body-File and X-NMP-Front-Secret are the front's own headers")
        if named is None:
            return None, 0  # nginx names no file for a request without a body
        folder, _, name = os.fsdecode(named).rpartition("/")
        if self.folder is None or folder != self.folder or not name.isdigit():  # nginx names them by number
            raise InvalidRequest("the body file is not in the front's body folder")
        try:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY | os.O_NOFOLLOW)
        except OSError as exc:
            raise InvalidRequest(f"the front's body file cannot be read: {exc.strerror}") from exc
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            os.close(fd)
            raise InvalidRequest("the front's body file is not a regular file")
        return fd, info.st_size


def _read_at(fd: int, offset: int, size: int) -> bytes:
    data = os.pread(fd, size, offset)
    while len(data) < size:  # pread may return less than asked
        more = os.pread(fd, size - len(data), offset + len(data))
        if not more:
            raise OSError(f"the front's body file ended at {offset + len(data)} bytes, before its {size}")
        data += more
    return data
