"""Operations: liveness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from nmp.contract.api import HEALTH_PATH, METRICS_PATH, Health
from nmp.server import __version__
from nmp.server.deps import MetricsDep, StoreDep
from nmp.server.errors import StorageUnavailable
from nmp.server.health import HealthMonitor

router = APIRouter(tags=["ops"])


@router.get(
    HEALTH_PATH,
    operation_id="healthz",
    response_model=Health,
    responses={503: {"model": Health, "description": "degraded: a service of the store does not answer"}},
)
@router.head(HEALTH_PATH, operation_id="healthz_head", response_model=Health)
async def healthz(request: Request, store: StoreDep) -> JSONResponse:
    """200 once the store is open (after crash recovery) and requests are being served; 503
    ``degraded`` (with ``Retry-After``) while a service the store depends on fails its checks.

    ``async`` and never waiting on the store, so that it answers at once even when every worker
    thread is busy (tile locks) or the database hangs: the services' states and (backend s3) the
    map count come from the background checks of server/health.py.
    """
    monitor: HealthMonitor | None = getattr(request.app.state, "health", None)
    states: dict[str, str] = {}
    age = maps = None
    if monitor is not None and monitor.active:
        if monitor.rounds == 0:  # served without the lifespan (tests): one round now, bounded
            await monitor.probe()
        states, age, maps = monitor.report()
    if maps is None:  # a local store's map ids are in memory (or a local SQLite file); else none read yet
        maps = 0 if store.blocking_metadata else len(store.map_ids())
    degraded = any(state != "ok" for state in states.values())
    health = Health(
        status="degraded" if degraded else "ok",
        version=__version__,
        backend=store.name,
        durable=store.durable,
        maps=maps,
        checked_s_ago=None if age is None else round(age, 3),
        **states,
    )
    headers = {"Retry-After": str(StorageUnavailable.retry_after)} if degraded else None
    return JSONResponse(health.model_dump(exclude_none=True), status_code=503 if degraded else 200, headers=headers)


@router.get(METRICS_PATH, response_class=Response)
async def metrics(metrics: MetricsDep) -> Response:
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
