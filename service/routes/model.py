"""``GET /v1/model``: the live model."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import GatewayDep
from service.schemas import ModelInfo

router = APIRouter(prefix="/v1", tags=["model"])


def class_names(n: int | None) -> list[str]:
    """Oakland's class names for its class count, else ``class_<i>``."""
    from stacklsh.classes import OAKLAND_CLASSES

    if n is None or n == len(OAKLAND_CLASSES):
        return list(OAKLAND_CLASSES)
    return [f"class_{i}" for i in range(n)]


@router.get(
    "/model", summary="The live model: version, parameters, codes populated, points learned",
    response_model=ModelInfo, response_model_exclude_unset=True,
)
def model_info(gateway: GatewayDep) -> dict:
    info = gateway.assembler.info()
    info["classes"] = class_names(info.get("n_classes"))
    return info
