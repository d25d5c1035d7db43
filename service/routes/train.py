"""``POST /v1/train``: put a labelled cloud on the bus for the fleet to learn."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Query

from service.deps import GatewayDep, LabelledBody, train_token
from service.schemas import TrainAccepted, errors, request_body
from worker.bus import BLOCK
from worker.messages import encode_cloud

router = APIRouter(prefix="/v1", tags=["train"])


@router.post(
    "/train", summary="Put a labelled cloud on the bus for the fleet to learn", dependencies=[Depends(train_token)],
    response_model=TrainAccepted, responses=errors(400, 401, 408, 413, 415, 422, 429),
    openapi_extra=request_body(labelled=True),
)
async def train(
    gateway: GatewayDep, body: LabelledBody,
    sensor: str = Query("http", pattern=r"^[A-Za-z0-9_.\-]{1,64}$", description="the training key's last part"),
) -> TrainAccepted:
    cloud = body.cloud
    labelled = int((cloud.labels != 255).sum())
    key = gateway.keys.train(sensor)
    payload = encode_cloud(cloud.frame, cloud.seq, cloud.points, cloud.labels, cloud.stamp or time.time())
    gateway.session.put(key, payload, congestion_control=BLOCK)
    gateway.metrics.trained.labels("gateway").inc(labelled)
    return TrainAccepted(accepted=labelled, points=len(cloud.points), key=key)
