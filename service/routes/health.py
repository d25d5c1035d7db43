"""``GET /healthz`` (the process is alive) and ``GET /readyz`` (a model can label points)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.deps import GatewayDep
from service.schemas import Health, NotReady, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is alive", response_model=Health)
def healthz() -> Health:
    return Health()


@router.get(
    "/readyz", summary="A model can label points", response_model=Ready,
    responses={503: {"model": NotReady, "description": "no model assembled yet"}},
)
def readyz(gateway: GatewayDep):
    model, version = gateway.assembler.model()
    if model is None:
        return JSONResponse(NotReady(reason="no model assembled yet").model_dump(), status_code=503)
    return Ready(model_version=version)
