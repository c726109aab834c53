"""Operations: liveness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from nmp.contract.api import HEALTH_PATH, METRICS_PATH, Health
from nmp.server import __version__
from nmp.server.deps import MetricsDep, StoreDep

router = APIRouter(tags=["ops"])


@router.get(HEALTH_PATH, operation_id="healthz")
@router.head(HEALTH_PATH, operation_id="healthz_head")
async def healthz(store: StoreDep) -> Health:
    """200 once the store is open (after crash recovery) and requests are being served.

    ``async`` (the store call is a dict lookup) so that it answers even when every worker thread
    is busy waiting on tile locks.
    """
    return Health(version=__version__, backend=store.name, durable=store.durable, maps=len(store.map_ids()))


@router.get(METRICS_PATH, response_class=Response)
async def metrics(metrics: MetricsDep) -> Response:
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
