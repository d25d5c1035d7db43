"""``POST /v1/classify``: label every point of a cloud; a LAS/LAZ, PLY or PCD body is
answered with the same kind of file, labelled."""

from __future__ import annotations

import time

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.deps import GatewayDep, LiveModel, ScanBody, classify_token, refuse, show_token
from service.schemas import FILES, MSGPACK, ClassifyResult, errors, request_body
from stacklsh.arrays import argmax_rows
from stacklsh.codec import encode_array
from stacklsh.io import CloudFormatError
from stacklsh.tiles import tiled_scores
from worker.messages import MessageError, pack

router = APIRouter(prefix="/v1", tags=["classify"])


def respond(request: Request, doc: dict, arrays: dict) -> Response:
    """msgpack (arrays as array maps) when the client accepts it, else JSON (arrays as lists)."""
    if MSGPACK in request.headers.get("accept", ""):
        return Response(pack({**doc, **{k: encode_array(v) for k, v in arrays.items()}}), media_type=MSGPACK)
    return JSONResponse({**doc, **{k: v.tolist() for k, v in arrays.items()}})


def _label(model, points, tile_points: int, label, timings: dict):
    """The scores of every point, labelled by ``label`` (the gateway's labelling threads) as one
    job for the cloud, or one for each tile of a cloud over ``tile_points`` (the same scores, in
    the working set of one tile; a small cloud waits one tile at most behind a big one)."""
    if len(points) > tile_points:
        return tiled_scores(model, points, tile_points=tile_points, timings=timings, run=label)
    return label(lambda: model.decision_function(points, timings=timings))


@router.post(
    "/classify", summary="Label every point of a cloud", dependencies=[Depends(classify_token), Depends(show_token)],
    response_model=ClassifyResult, response_model_exclude_none=True,
    responses={
        200: {
            "description": "the labels; for a LAS/LAZ, PLY or PCD body the same kind of file, labelled (X-Stacklsh-Note: a point format change)",
            "content": {
                MSGPACK: {"schema": {"type": "string", "format": "binary", "description": "the same map, arrays as msgpack array maps (Accept: application/msgpack)"}},
                **{media: {"schema": schema} for media, schema in FILES.items()},
            },
        },
        **errors(400, 401, 408, 413, 415, 422, 429, 503),
    },
    openapi_extra=request_body(labelled=False),
)
async def classify(
    request: Request, gateway: GatewayDep, body: ScanBody, live: LiveModel,
    proba: bool = Query(False, description="also return class probabilities"),
    show: str | None = Query(None, pattern=r"^[A-Za-z0-9_.\-]{1,64}$",
                             description="also show the labelled cloud on the viewer (GET /) as this sensor (needs the token when one is set)"),
) -> Response:
    """The labels of every point, as JSON or msgpack; a LAS/LAZ body comes back as the same
    file with its classification set (ASPRS codes; a point format 0-5 file that gets a pole
    moves to the matching format 6-10, said in ``X-Stacklsh-Note``), a PLY body as a binary
    PLY of its points and a ``label`` property (the class index), a PCD body as a binary PCD
    of its points and a uint32 ``label`` field (PCL's ``PointXYZL``). ``proba`` applies to
    JSON and msgpack answers only; ``show`` puts the labelled cloud on the viewer."""
    timings = {}
    proba = proba and body.file is None
    points, tile_points = body.cloud.points, gateway.settings.tile_points
    try:
        scores = await run_in_threadpool(_label, live.model, points, tile_points, gateway.label, timings)
    except ValueError as exc:  # a cloud the model cannot take, e.g. one too wide for its voxel grid (as on the bus)
        raise refuse(gateway.stats, "http_classify", MessageError("bad_cloud", f"cannot label this cloud: {exc}")) from None
    if proba:
        scores = live.model.proba_from_scores(scores)
    labels = argmax_rows(scores, np.uint8)
    started, decoded, done = body.started, body.decoded, time.perf_counter()
    timings["total"] = done - started
    metrics = gateway.metrics
    for stage, seconds in timings.items():
        metrics.stage.labels("gateway", stage).observe(seconds)
    metrics.latency.labels("http").observe(done - started)
    metrics.classified.labels("gateway").inc(len(labels))
    if show is not None:
        cloud = body.cloud
        await run_in_threadpool(gateway.viewer.show, show, cloud.frame, cloud.seq, cloud.points, labels, live.version, timings["total"] * 1000.0)
    if body.file is not None:
        try:
            data, media_type, note = await run_in_threadpool(body.file.answer, labels, live.model.classes_table())
        except CloudFormatError as exc:  # read and labelled, but laspy cannot write the file back as it came
            raise refuse(gateway.stats, "http_classify", MessageError("bad_file", str(exc))) from None
        headers = {"X-Stacklsh-Model-Version": str(live.version), "X-Stacklsh-Latency-Ms": f"{(done - started) * 1000.0:.3f}"}
        if note:
            headers["X-Stacklsh-Note"] = note
        return Response(data, media_type=media_type, headers=headers)
    doc = {"frame": body.cloud.frame, "seq": body.cloud.seq, "model_version": live.version, "latency_ms": (done - started) * 1000.0,
           "timings": {"decode_ms": (decoded - started) * 1000.0, "model_ms": (done - decoded) * 1000.0}}
    arrays = {"labels": labels}
    if proba:
        arrays["proba"] = scores.astype(np.float16)
    return respond(request, doc, arrays)
