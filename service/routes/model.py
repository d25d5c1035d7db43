"""``GET /v1/model``: the live model."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import GatewayDep, class_table
from service.schemas import ModelInfo

router = APIRouter(prefix="/v1", tags=["model"])


@router.get(
    "/model", summary="The live model: version, parameters, codes populated, points learned",
    response_model=ModelInfo, response_model_exclude_unset=True,
)
def model_info(gateway: GatewayDep) -> dict:
    info = gateway.assembler.info()
    table = class_table(info, gateway.class_table)
    info["classes"] = [c["name"] for c in table["classes"]]
    info["class_table"] = table
    return info
