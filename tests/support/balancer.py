"""A TCP load balancer on 127.0.0.1 for tests and benchmarks: each new connection goes to the next upstream.

    lb = Balancer([replica_a.url, replica_b.url]).start()   # round robin; policy="random" also
    httpx.get(lb.url + "/healthz")                          # served by one of them
    lb.drop(0)         # take upstream 0 out: its open connections are cut, new ones go to the others
    lb.restore(0)
    lb.connections     # connections handed to each upstream so far
    lb.stop()

It spreads *connections*, as an L4 balancer in front of replicas does (a keep-alive client keeps
talking to one replica until its connection ends).  A connection whose upstream refuses it (a
replica that is down) is tried on the next one, so a client sees a replica's death only on the
connections that were open to it.

``count_requests=True`` also parses the HTTP/1.1 requests flowing towards the upstreams (not the
answers) and counts them by method, with their body bytes: put one in front of the S3 server and
the replicas' S3 traffic is counted (obstore has no counter of its own).  A request body sent
chunked is not parsed: the connection's later requests are counted in ``unparsed`` instead.
"""

from __future__ import annotations

import asyncio
import random
import threading
from collections import Counter
from dataclasses import dataclass, field
from urllib.parse import urlsplit

_PUMP_BYTES = 1 << 16


@dataclass
class RequestCounts:
    """HTTP requests seen on the way to the upstreams (``count_requests=True``)."""

    requests: Counter[str] = field(default_factory=Counter)  # by method
    body_bytes: Counter[str] = field(default_factory=Counter)  # request bodies, by method
    unparsed: int = 0  # connections whose requests could not be followed (chunked bodies)

    def total(self) -> int:
        return sum(self.requests.values())


class _RequestParser:
    """Follows the request stream of one connection: header blocks and Content-Length bodies."""

    def __init__(self, counts: RequestCounts, lock: threading.Lock) -> None:
        self.counts, self.lock = counts, lock
        self.buffer = bytearray()
        self.body_left = 0
        self.broken = False

    def feed(self, data: bytes) -> None:
        if self.broken:
            return
        self.buffer += data
        while True:
            if self.body_left:
                taken = min(self.body_left, len(self.buffer))
                del self.buffer[:taken]
                self.body_left -= taken
                if self.body_left:
                    return
            end = self.buffer.find(b"\r\n\r\n")
            if end < 0:
                return
            head = bytes(self.buffer[:end]).split(b"\r\n")
            del self.buffer[: end + 4]
            method = head[0].split(b" ", 1)[0].decode("ascii", "replace")
            fields = {k.strip().lower(): v.strip() for k, _, v in (line.partition(b":") for line in head[1:])}
            with self.lock:
                self.counts.requests[method] += 1
                if b"chunked" in fields.get(b"transfer-encoding", b"").lower():
                    self.counts.unparsed += 1
                    self.broken = True
                    return
                self.body_left = int(fields.get(b"content-length", b"0") or 0)
                self.counts.body_bytes[method] += self.body_left


class Balancer:
    """Listens on 127.0.0.1 (a free port unless given) and proxies each connection to one upstream."""

    def __init__(
        self,
        upstreams: list[str],
        *,
        policy: str = "round-robin",
        seed: int | None = None,
        port: int = 0,
        count_requests: bool = False,
    ) -> None:
        if policy not in ("round-robin", "random"):
            raise ValueError(f"policy must be 'round-robin' or 'random', not {policy!r}")
        self.upstreams = [_host_port(u) for u in upstreams]
        self.policy = policy
        self.port = port
        self.connections = [0] * len(self.upstreams)  # handed to each upstream
        self.refused = [0] * len(self.upstreams)  # connect attempts an upstream refused (then: the next one)
        self.counts = RequestCounts() if count_requests else None
        self._rng = random.Random(seed)
        self._next = 0
        self._dropped: set[int] = set()
        self._open: dict[int, set[asyncio.StreamWriter]] = {i: set() for i in range(len(self.upstreams))}
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        if not self.port:
            raise RuntimeError("the balancer has not been started yet")
        return f"http://127.0.0.1:{self.port}"

    # -- life cycle (the proxy runs in a thread of its own, with its own event loop) ------------------

    def start(self) -> Balancer:
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                self._server = loop.run_until_complete(asyncio.start_server(self._serve, "127.0.0.1", self.port))
                self.port = self._server.sockets[0].getsockname()[1]
            except BaseException as exc:
                failure.append(exc)
                ready.set()
                return
            ready.set()
            loop.run_forever()
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

        self._thread = threading.Thread(target=run, name="balancer", daemon=True)
        self._thread.start()
        ready.wait()
        if failure:
            raise failure[0]
        return self

    def stop(self) -> None:
        if self._loop is None or self._thread is None:
            return

        async def close() -> None:
            self._server.close()
            for i in self._open:
                self._cut(i)
            await self._server.wait_closed()

        asyncio.run_coroutine_threadsafe(close(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        self._loop = self._thread = None

    def __enter__(self) -> Balancer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- faults ---------------------------------------------------------------------------------------

    def drop(self, i: int) -> None:
        """Stop handing connections to upstream ``i`` and cut those open to it (clients see them reset)."""
        with self._lock:
            self._dropped.add(i)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._cut, i)

    def restore(self, i: int) -> None:
        with self._lock:
            self._dropped.discard(i)

    def _cut(self, i: int) -> None:
        for writer in list(self._open[i]):
            writer.transport.abort()

    # -- proxying -------------------------------------------------------------------------------------

    def _order(self) -> list[int]:
        """The upstreams to try for a new connection: the policy's pick first, then the rest in turn."""
        with self._lock:
            live = [i for i in range(len(self.upstreams)) if i not in self._dropped]
            if not live:
                return []
            if self.policy == "random":
                first = self._rng.randrange(len(live))
            else:
                first, self._next = self._next % len(live), self._next + 1
        return live[first:] + live[:first]

    async def _serve(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        upstream = None
        for i in self._order():
            try:
                upstream = i, *await asyncio.open_connection(*self.upstreams[i])
                break
            except OSError:
                with self._lock:
                    self.refused[i] += 1
        if upstream is None:  # every upstream down or dropped: as a balancer with none healthy, reset
            client_w.transport.abort()
            return
        i, up_r, up_w = upstream
        with self._lock:
            self.connections[i] += 1
        self._open[i].update((client_w, up_w))
        parser = None if self.counts is None else _RequestParser(self.counts, self._lock)
        try:
            await asyncio.gather(self._pump(client_r, up_w, parser), self._pump(up_r, client_w, None))
        finally:
            self._open[i].difference_update((client_w, up_w))
            for w in (client_w, up_w):
                w.transport.abort()

    @staticmethod
    async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, parser: _RequestParser | None) -> None:
        try:
            while data := await reader.read(_PUMP_BYTES):
                if parser is not None:
                    parser.feed(data)
                writer.write(data)
                await writer.drain()
            if writer.can_write_eof():
                writer.write_eof()  # half-close: the other direction may still be answering
        except (ConnectionError, OSError):
            writer.transport.abort()


def _host_port(url: str) -> tuple[str, int]:
    """``http://127.0.0.1:8080`` (or ``127.0.0.1:8080``) → ``("127.0.0.1", 8080)``."""
    parts = urlsplit(url if "//" in url else f"//{url}")
    if parts.hostname is None or parts.port is None:
        raise ValueError(f"an upstream needs a host and a port: {url!r}")
    return parts.hostname, parts.port
