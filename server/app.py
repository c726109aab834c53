"""The app factory: ``create_app(settings)`` or ``create_app(store=...)``; the store opens in the lifespan."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from nmp.contract.api import IDEMPOTENCY_HEADER, WRITER_HEADER, ErrorBody
from nmp.server import __version__
from nmp.server.auth import load_authenticator
from nmp.server.errors import NmpServerError
from nmp.server.front_body import FrontBody
from nmp.server.guard import RequestGuard, error_response
from nmp.server.health import HealthMonitor
from nmp.server.metrics import Metrics, MetricsMiddleware
from nmp.server.routes import admin, maps, ops, tiles, versions, viewer
from nmp.server.settings import ServerSettings, get_settings
from nmp.server.storage import TileStore, open_store

log = logging.getLogger("nmp.server")

# Every HTTPException Starlette or FastAPI raises gets one of the documented codes (docs/api.md "Errors"):
# e.g. FastAPI's 400 for a JSON body it cannot parse (50 000 '[' exceed the parser's recursion limit).
_HTTP_CODES = {
    400: "invalid_request",
    404: "not_found",
    405: "method_not_allowed",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_request",
}


def create_app(settings: ServerSettings | None = None, *, store: TileStore | None = None) -> FastAPI:
    """Build the tile server.

    Args:
        settings: defaults to :func:`get_settings` (the ``NMP_SERVER_*`` environment).
        store: an already-open store to serve (the caller keeps ownership and closes it); by
            default the lifespan opens ``settings.backend`` at ``settings.store`` and closes it.
    """
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = store is None
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.worker_threads
        if getattr(app.state, "auth", None) is None:  # keys are read (or generated) before the store opens
            app.state.auth = await run_in_threadpool(load_authenticator, settings)
        app.state.store = await run_in_threadpool(open_store, settings) if owned else store
        opened = app.state.store
        await run_in_threadpool(app.state.auth.share_revocations, opened)  # S3 + PostgreSQL: in its database
        recovery = getattr(opened, "recovery", None)
        where = getattr(opened, "root", None) or getattr(opened, "bucket", "memory")
        log.info("store open: %s at %s (%s)", opened.name, where, recovery or "clean")
        monitor = app.state.health = HealthMonitor(opened)  # /healthz reads what it last probed
        probing = None
        if monitor.active:
            await monitor.probe()  # the first states, before the first request
            probing = asyncio.create_task(monitor.run(), name="nmp-health")
        try:
            yield
        finally:
            if probing is not None:
                probing.cancel()
            app.state.auth.close()
            if owned:
                await run_in_threadpool(opened.close)

    app = FastAPI(
        title="Neural Map Prior tile server",
        version=__version__,
        summary="Versioned tiles of a global neural map prior, with optimistic locking and a commit log.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    if store is not None:  # usable without the lifespan too (e.g. httpx.ASGITransport in tests)
        app.state.store = store
        app.state.health = HealthMonitor(store)
        app.state.auth = load_authenticator(settings)
        app.state.auth.share_revocations(store)
    if settings.cors_origins:  # off by default: no web page may call the API
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "HEAD", "POST", "PUT"],
            allow_headers=["Authorization", "Content-Type", "Content-Encoding", "If-Match", "If-None-Match"]
            + [IDEMPOTENCY_HEADER, WRITER_HEADER],
            expose_headers=["ETag", "Location", "Retry-After", "WWW-Authenticate"],
        )
    app.state.metrics = Metrics()
    # Added first, so it runs inside the metrics: body limits, upload cap, unexpected errors (server/guard.py).
    app.add_middleware(RequestGuard, settings=settings)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    # Outermost: a body the front wrote to disk becomes the request's body before anything counts it.
    app.add_middleware(FrontBody, secret=settings.front_secret, folder=settings.front_body_dir)
    _install_error_handlers(app)
    app.include_router(ops.router)
    app.include_router(maps.router)
    app.include_router(tiles.router)
    app.include_router(versions.router)
    app.include_router(versions.front_router)
    app.include_router(admin.router)
    app.include_router(viewer.router)  # the web map: static files only
    return app


def _error_response(status: int, body: ErrorBody, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(NmpServerError)
    async def nmp_error(request: Request, exc: NmpServerError) -> JSONResponse:
        if exc.status_code == 500:
            log.error("%s %s: %s", request.method, request.url.path, exc.detail, exc_info=exc)
        elif exc.status_code > 500:
            # A full disk or a write left unsettled is news, not a bug: one line, no traceback.
            log.warning("%s %s: %d %s: %s", request.method, request.url.path, exc.status_code, exc.code, exc.detail)
        response = error_response(exc)
        if exc.www_authenticate:  # RFC 6750 §3: the challenge of a 401 (and of a 403 for a missing scope)
            response.headers["WWW-Authenticate"] = exc.www_authenticate
        return response

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = [
            f"{'.'.join(str(p) for p in err.get('loc', ()))}: {err.get('msg', 'invalid')}" for err in exc.errors()[:5]
        ]
        return _error_response(422, ErrorBody(error="invalid_request", detail="; ".join(problems)))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "invalid_request" if exc.status_code < 500 else "internal_error")
        return _error_response(exc.status_code, ErrorBody(error=code, detail=str(exc.detail)), exc.headers)

    # Unexpected exceptions are answered by RequestGuard (a handler for Exception would re-raise them).
