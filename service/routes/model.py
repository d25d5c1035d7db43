"""``GET /v1/model``: the live model."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import GatewayDep, class_table
from service.schemas import ModelInfo
from worker.bus import fleet_status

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
    log = log_status(gateway)
    if log is not None:
        info["points_acknowledged"] = log["points_acknowledged"]
        info["learners"] = log["learners"]
    info["workers"] = gateway.roster.report()
    return info


def log_status(gateway, timeout: float = 1.0) -> dict | None:
    """The training log's status (its lag report), or None when none answers."""
    for doc in fleet_status(gateway.session, gateway.keys, timeout, role="trainlog"):
        return doc
    return None
