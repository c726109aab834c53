"""Prometheus metrics, one registry per app (so several apps in one test process do not collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, disable_created_metrics
from starlette.types import ASGIApp, Message, Receive, Scope, Send

# The *_created timestamp series double the exposition for no use here (process-wide setting).
disable_created_metrics()

# Any token is a valid HTTP method: label the known ones, lump the rest, so a client cannot mint series.
_METHODS = frozenset({"GET", "HEAD", "PUT", "POST", "DELETE", "OPTIONS", "PATCH"})
CLIENT_CLOSED = "499"  # nginx's code for "the client went away before the answer"
CLIENT_GONE = "nmp.client_gone"  # scope key that server/guard.py sets when the client disconnected


def method_label(method: str) -> str:
    return method if method in _METHODS else "other"


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "nmp_http_requests",
            "HTTP requests by route template, method and status",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.tile_bytes_in = Counter(
            "nmp_tile_bytes_in",
            "tile payload bytes received (after content decoding)",
            registry=self.registry,
        )
        self.tile_bytes_out = Counter(
            "nmp_tile_bytes_out",
            "tile bytes sent in GET and batch-read bodies (as on the wire)",
            registry=self.registry,
        )
        self.tile_writes = Counter(
            "nmp_tile_writes", "committed tile writes by result", ["result"], registry=self.registry
        )
        self.conflicts = Counter(
            "nmp_tile_conflicts",
            "tile writes refused with 412 (stale If-Match or existing tile)",
            registry=self.registry,
        )
        self.write_seconds = Histogram(
            "nmp_tile_write_seconds",
            "time to check and durably commit one tile write (lock wait included)",
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
            registry=self.registry,
        )


class MetricsMiddleware:
    """Counts every HTTP request by its route template (``/v1/maps/{map_id}/tiles/{tx}/{ty}``), not its path."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500

        async def send_and_record(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            code = CLIENT_CLOSED if scope.get(CLIENT_GONE) else str(status)
            self.metrics.requests.labels(route, method_label(scope["method"]), code).inc()
