"""The viewer: ``GET /`` (the page; its files under ``/static``), ``GET /v1/view`` (what it
shows), ``GET /v1/view/events`` (the same as server-sent events, whenever it changes) and
``GET /v1/view/scan?sensor=`` (a sensor's latest labelled cloud, binary, for drawing)."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import FileResponse, Response, StreamingResponse

from service.deps import GatewayDep, view_token
from service.schemas import ViewState, errors
from stacklsh.display import UNLABELLED_COLOUR, class_colours

#: the page's files (HTML, script, style, the vendored three.js), served under /static
STATIC = Path(__file__).resolve().parent.parent / "static"
#: how often an event stream looks for a change (s), and the longest it stays silent (s)
EVENT_POLL_S = 0.05
HEARTBEAT_S = 5.0

router = APIRouter(tags=["view"])


def view_state(gateway) -> dict:
    """What ``GET /v1/view`` answers (:class:`service.schemas.ViewState`)."""
    names = [c["name"] for c in gateway.classes()["classes"]]
    viewer = gateway.viewer
    viewer.watched()
    return {"version": viewer.version, "live": gateway.settings.view, "view_points": viewer.view_points,
            "classes": [{"name": n, "colour": c} for n, c in zip(names, class_colours(names))],
            "unlabelled_colour": UNLABELLED_COLOUR, "sensors": [f.entry(len(names)) for f in viewer.frames()],
            "latency": viewer.latency()}


@router.get("/", include_in_schema=False)
def page(gateway: GatewayDep) -> FileResponse:
    gateway.viewer.watched()  # the scans from now on: the page's first state has one soon
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


@router.get("/v1/view", summary="What the viewer shows: classes and colours, the latest cloud of each sensor, scan latency",
            dependencies=[Depends(view_token)], response_model=ViewState, responses=errors(401))
def view(gateway: GatewayDep) -> dict:
    return view_state(gateway)


@router.get(
    "/v1/view/events", summary="GET /v1/view as server-sent events, one whenever it changes",
    dependencies=[Depends(view_token)], response_class=StreamingResponse,
    responses={200: {"description": "an endless stream of `event: state` whose data is GET /v1/view's JSON: when a cloud arrives "
                                    f"(at most every {EVENT_POLL_S:g} s; a slow reader gets the latest, never a backlog), "
                                    f"and every {HEARTBEAT_S:g} s",
                     "content": {"text/event-stream": {"schema": {"type": "string"}}}},
               **errors(401)},
)
async def events(gateway: GatewayDep) -> StreamingResponse:
    async def stream():
        last, sent = None, 0.0
        while not gateway.stopping.is_set():  # the server shutting down: end, so it need not wait for us
            now = time.monotonic()
            if gateway.viewer.version != last or now - sent >= HEARTBEAT_S:
                doc = view_state(gateway)
                last, sent = doc["version"], now
                yield f"event: state\ndata: {json.dumps(doc)}\n\n"
            await asyncio.sleep(EVENT_POLL_S)

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


@router.get(
    "/v1/view/scan", summary="A sensor's latest labelled cloud, as the viewer draws it",
    dependencies=[Depends(view_token)], response_class=Response,
    responses={200: {"description": "little-endian: uint32 L; L bytes of JSON (the sensor's entry of GET /v1/view and `centre`, "
                                    "padded with spaces to 4-byte alignment); the k points shown as float32 x y z relative to "
                                    "`centre`; their k labels as uint8",
                     "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
               **errors(401, 404, 422)},
)
def scan(gateway: GatewayDep, sensor: Annotated[str, Query(min_length=1, max_length=256, description="a sensor of GET /v1/view")]) -> Response:
    gateway.viewer.watched()
    frame = gateway.viewer.frame(sensor)
    if frame is None:
        gateway.stats.reject("http_view", "no_sensor")
        raise HTTPException(404, detail={"reason": "no_sensor", "message": f"no labelled cloud of sensor {sensor!r}: see GET /v1/view for the sensors"})
    return Response(frame.to_bytes(len(gateway.classes()["classes"])), media_type="application/octet-stream", headers={"Cache-Control": "no-store"})
