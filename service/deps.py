"""The gateway's runtime and its FastAPI dependencies (auth, the live model, the cloud of a body)."""

from __future__ import annotations

import hmac
import time
from dataclasses import dataclass
from typing import Annotated, Any

import zenoh
from fastapi import Depends, HTTPException, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.bodies import FileBody, read_cloud
from service.settings import GatewaySettings
from worker.assembly import Assembler
from worker.bus import Keys, Stats
from worker.messages import Cloud, MessageError
from worker.metrics import Metrics


@dataclass
class Gateway:
    """What the routes share: settings, bus keys, metrics, the live model, the bus session."""

    settings: GatewaySettings
    keys: Keys
    metrics: Metrics
    stats: Stats
    assembler: Assembler
    session: zenoh.Session | None = None  # set by the lifespan
    class_table: dict | None = None  # the table the fleet was started with (settings.classes), until its encoding says


def get_gateway(request: Request) -> Gateway:
    return request.app.state.gateway


GatewayDep = Annotated[Gateway, Depends(get_gateway)]

#: the bearer scheme every guarded route depends on (a test checks that each does)
bearer = HTTPBearer(auto_error=False, description="the token of STACKLSH_API_TOKEN; routes are open while it is unset")


def require_token(entry: str, *, only_if: str | None = None):
    """A dependency refusing (401) requests without the bearer token, when a token is set
    (and, with ``only_if``, when that boolean setting is on); refusals count under ``entry``."""

    def check(gateway: GatewayDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        settings = gateway.settings
        if not settings.api_token or (only_if and not getattr(settings, only_if)):
            return
        token = credentials.credentials.strip() if credentials else ""
        if not hmac.compare_digest(token.encode(), settings.api_token.encode()):
            gateway.stats.reject(entry, "unauthorised")
            raise HTTPException(
                401, detail={"reason": "unauthorised", "message": "a valid bearer token is required (Authorization: Bearer <token>)"},
                headers={"WWW-Authenticate": "Bearer"},
            )

    check.__name__ = f"token_for_{entry}"
    return check


train_token = require_token("http_train")
classify_token = require_token("http_classify", only_if="guard_classify")


def refuse(stats: Stats, entry: str, exc: MessageError) -> HTTPException:
    """The 4xx for a bad body, counted under ``entry``."""
    stats.reject(entry, exc.reason)
    status = 413 if exc.reason == "too_large" else 415 if exc.reason == "content_type" else 400
    return HTTPException(status_code=status, detail={"reason": exc.reason, "message": str(exc)})


@dataclass(frozen=True)
class Received:
    """A checked cloud, with when its request started and when it was decoded (perf_counter)."""

    cloud: Cloud
    started: float
    decoded: float
    file: FileBody | None = None  # the LAS/LAZ or PLY file the cloud came in, to answer with


async def _received(request: Request, gateway: Gateway, entry: str, **kwargs) -> Received:
    started = time.perf_counter()
    try:
        cloud, file = await read_cloud(request, gateway.settings, **kwargs)
    except MessageError as exc:
        raise refuse(gateway.stats, entry, exc) from None
    except ValueError as exc:  # numpy refusing what the checks let through, e.g. a shape of 2**63 x 0
        raise refuse(gateway.stats, entry, MessageError("shape", f"not a cloud: {exc}")) from None
    return Received(cloud, started, time.perf_counter(), file)


async def scan_body(
    request: Request, gateway: GatewayDep,
    frame: Annotated[str, Query(description="the frame of a raw float32 or file body")] = "http",
    seq: Annotated[int, Query(description="the sequence number of a raw float32 or file body")] = 0,
) -> Received:
    """The cloud to label, from a msgpack, JSON, raw float32, LAS/LAZ or PLY body."""
    return await _received(request, gateway, "http_classify", require_labels=False, frame=frame, seq=seq, files=True)


async def labelled_body(request: Request, gateway: GatewayDep) -> Received:
    """The labelled cloud to learn, from a msgpack or JSON body."""
    return await _received(request, gateway, "http_train", require_labels=True)


@dataclass(frozen=True)
class Live:
    """The assembled model and its version."""

    model: Any
    version: int


def live_model(gateway: GatewayDep) -> Live:
    """The live model, or 503 while none is assembled."""
    model, version = gateway.assembler.model()
    if model is None:
        gateway.stats.reject("http_classify", "no_model")
        raise HTTPException(503, detail={"reason": "no_model", "message": "no model yet: train the fleet or publish a model"})
    return Live(model, version)


ScanBody = Annotated[Received, Depends(scan_body)]
LabelledBody = Annotated[Received, Depends(labelled_body)]
LiveModel = Annotated[Live, Depends(live_model)]
