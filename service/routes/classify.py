"""``POST /v1/classify``: label every point of a cloud."""

from __future__ import annotations

import time

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.deps import GatewayDep, LiveModel, ScanBody, classify_token, refuse
from service.schemas import MSGPACK, ClassifyResult, errors, request_body
from stacklsh.codec import encode_array
from worker.messages import MessageError, pack

router = APIRouter(prefix="/v1", tags=["classify"])


def respond(request: Request, doc: dict, arrays: dict) -> Response:
    """msgpack (arrays as array maps) when the client accepts it, else JSON (arrays as lists)."""
    if MSGPACK in request.headers.get("accept", ""):
        return Response(pack({**doc, **{k: encode_array(v) for k, v in arrays.items()}}), media_type=MSGPACK)
    return JSONResponse({**doc, **{k: v.tolist() for k, v in arrays.items()}})


@router.post(
    "/classify", summary="Label every point of a cloud", dependencies=[Depends(classify_token)],
    response_model=ClassifyResult, response_model_exclude_none=True,
    responses={
        200: {"content": {MSGPACK: {"schema": {"type": "string", "format": "binary", "description": "the same map, arrays as msgpack array maps (Accept: application/msgpack)"}}}},
        **errors(400, 401, 413, 415, 503),
    },
    openapi_extra=request_body(labelled=False),
)
async def classify(
    request: Request, gateway: GatewayDep, body: ScanBody, live: LiveModel,
    proba: bool = Query(False, description="also return class probabilities"),
) -> Response:
    timings = {}
    try:
        scores = await run_in_threadpool(lambda: live.model.decision_function(body.cloud.points, timings=timings))
    except ValueError as exc:  # a cloud the model cannot take, e.g. one too wide for its voxel grid (as on the bus)
        raise refuse(gateway.stats, "http_classify", MessageError("bad_cloud", f"cannot label this cloud: {exc}")) from None
    if proba:
        scores = live.model.proba_from_scores(scores)
    labels = scores.argmax(axis=1).astype(np.uint8)
    started, decoded, done = body.started, body.decoded, time.perf_counter()
    timings["total"] = done - started
    metrics = gateway.metrics
    for stage, seconds in timings.items():
        metrics.stage.labels("gateway", stage).observe(seconds)
    metrics.latency.labels("http").observe(done - started)
    metrics.classified.labels("gateway").inc(len(labels))
    doc = {"frame": body.cloud.frame, "seq": body.cloud.seq, "model_version": live.version, "latency_ms": (done - started) * 1000.0,
           "timings": {"decode_ms": (decoded - started) * 1000.0, "model_ms": (done - decoded) * 1000.0}}
    arrays = {"labels": labels}
    if proba:
        arrays["proba"] = scores.astype(np.float16)
    return respond(request, doc, arrays)
