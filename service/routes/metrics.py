"""``GET /metrics``: the gateway's Prometheus metrics."""

from __future__ import annotations

import logging
import time

from fastapi import APIRouter, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import GatewayDep

log = logging.getLogger(__name__)

router = APIRouter(tags=["metrics"])


@router.get("/metrics", summary="Prometheus metrics (text exposition format)", response_class=PlainTextResponse)
def metrics_endpoint(gateway: GatewayDep) -> Response:
    metrics, assembler = gateway.metrics, gateway.assembler
    _, version = assembler.model()
    metrics.version.labels("gateway").set(version)
    if assembler.updated:
        metrics.snapshot_age.labels("gateway").set(time.time() - assembler.updated)
    try:
        alive = gateway.session.liveliness().get(gateway.keys.alive("learner", "*"), timeout=0.5)
        metrics.learners_alive.set(sum(1 for reply in alive if reply.ok is not None))
    except Exception:  # noqa: BLE001 - a metrics scrape never fails for the bus
        log.exception("cannot count the learners")
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
