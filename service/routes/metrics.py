"""``GET /metrics``: the gateway's Prometheus metrics."""

from __future__ import annotations

import time

from fastapi import APIRouter, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import GatewayDep

router = APIRouter(tags=["metrics"])


@router.get("/metrics", summary="Prometheus metrics (text exposition format)", response_class=PlainTextResponse)
def metrics_endpoint(gateway: GatewayDep) -> Response:
    metrics, assembler = gateway.metrics, gateway.assembler
    _, version = assembler.model()
    metrics.version.labels("gateway").set(version)
    if assembler.updated:
        metrics.snapshot_age.labels("gateway").set(time.time() - assembler.updated)
    counts = gateway.roster.counts()
    for (role, state), n in counts.items():
        metrics.workers.labels(role, state).set(n)
    metrics.learners_alive.set(sum(n for (role, state), n in counts.items() if role == "learner" and state != "gone"))
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
