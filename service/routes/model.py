"""``GET /v1/model``: the live model."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import GatewayDep
from service.schemas import ModelInfo

router = APIRouter(prefix="/v1", tags=["model"])


def class_table(info: dict, started_with: dict | None = None) -> dict:
    """The fleet's class table, from its encoding; before there is one, the table the fleet
    was started with (``started_with``), else Oakland's; Oakland's for an encoding that
    carries none, ``class_<i>`` for a class count without a table."""
    from stacklsh.classes import OAKLAND_TABLE

    table = info.pop("class_table", None)
    n = info.get("n_classes")
    if table is None and n is None and started_with is not None:
        return started_with
    if table is None and n is not None and n != len(OAKLAND_TABLE):
        return {"classes": [{"name": f"class_{i}", "reads": [], "writes": None} for i in range(n)], "ignore": []}
    return table or OAKLAND_TABLE.to_doc()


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
