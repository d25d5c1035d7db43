"""``POST /v1/train``: a labelled cloud into the training log, for the fleet to learn; answered
once the log has committed it."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Query
from starlette.concurrency import run_in_threadpool

from service.deps import GatewayDep, LabelledBody, refuse, train_token
from service.schemas import TrainAccepted, errors, request_body
from worker.messages import MessageError, encode_cloud
from worker.trainlog import NotAcknowledged, append

router = APIRouter(prefix="/v1", tags=["train"])


@router.post(
    "/train", summary="Put a labelled cloud in the training log for the fleet to learn", dependencies=[Depends(train_token)],
    response_model=TrainAccepted, responses=errors(400, 401, 408, 413, 415, 422, 429, 503),
    openapi_extra=request_body(labelled=True),
)
async def train(
    gateway: GatewayDep, body: LabelledBody,
    sensor: str = Query("http", pattern=r"^[A-Za-z0-9_.\-]{1,64}$", description="the training key's last part"),
) -> TrainAccepted:
    """200 once the cloud is committed to the training log (durable: every acknowledged
    labelled point is learned once by the fleet); the same frame and seq again is not added
    twice (``duplicate``). 503 when no log answered in time: not acknowledged, retry."""
    cloud = body.cloud
    payload = encode_cloud(cloud.frame, cloud.seq, cloud.points, cloud.labels, cloud.stamp or time.time())
    try:
        answer = await run_in_threadpool(append, gateway.session, gateway.keys, sensor, payload, gateway.settings.log_timeout_s)
    except NotAcknowledged as exc:  # 503 with Retry-After when no log answered, 400 when it refused the cloud
        raise refuse(gateway.stats, "http_train", MessageError(exc.reason, str(exc))) from None
    if not answer["duplicate"]:
        gateway.metrics.trained.labels("gateway").inc(answer["accepted"])
    return TrainAccepted(accepted=answer["accepted"], points=answer["points"], key=gateway.keys.log_append(sensor), lsn=answer["lsn"], duplicate=answer["duplicate"])
