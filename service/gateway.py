"""The HTTP gateway: classification and training over HTTP, the live model, metrics.

The model is assembled in this process from the fleet's parts (``{prefix}/model/**``, a
subscription plus a first query), the same way the hashers assemble theirs, so for the same
parts HTTP and the bus give the same labels. ``POST /v1/train`` puts the labelled cloud on
``{prefix}/train/{sensor}`` for the hashers; nothing is learned here.
"""

from __future__ import annotations

import base64
import hmac
import json
import logging
import time
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from stacklsh.snapshot import encode_array
from worker.assembly import Assembler
from worker.bus import (
    BLOCK,
    DEFAULT_ENDPOINT,
    DEFAULT_PREFIX,
    Keys,
    Presence,
    Stats,
    open_session,
    undeclare,
)
from worker.messages import (
    MAX_POINTS,
    Cloud,
    MessageError,
    decode_cloud,
    encode_cloud,
    pack,
)
from worker.metrics import Metrics

log = logging.getLogger(__name__)

MSGPACK = "application/msgpack"


class GatewaySettings(BaseSettings):
    """The gateway's settings, from flags or ``STACKLSH_GATEWAY_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="STACKLSH_GATEWAY_")

    connect: str = Field(default=DEFAULT_ENDPOINT, validation_alias=AliasChoices("STACKLSH_GATEWAY_CONNECT", "STACKLSH_CONNECT", "connect"))
    prefix: str = Field(default=DEFAULT_PREFIX, validation_alias=AliasChoices("STACKLSH_GATEWAY_PREFIX", "STACKLSH_PREFIX", "prefix"))
    log_level: str = Field(default="INFO", validation_alias=AliasChoices("STACKLSH_LOG_LEVEL", "log_level"))
    host: str = "127.0.0.1"
    port: int = 8000
    max_body_bytes: int = 64 << 20
    max_points: int = MAX_POINTS
    query_timeout_s: float = 2.0
    zenoh_config: str | None = None
    #: guards POST /v1/train (and classify when guard_classify); unset: open, with a warning
    api_token: str | None = Field(default=None, validation_alias=AliasChoices("STACKLSH_API_TOKEN", "api_token"))
    guard_classify: bool = False


def _cloud_from_json(doc) -> dict:
    """A cloud map from JSON: points as a list of [x, y, z] (or the array map with base64
    data), labels as a list of ints (or the same)."""
    if not isinstance(doc, dict):
        raise MessageError("schema", "expected a JSON object")
    out = dict(doc)
    for name, dtype in (("points", "<f4"), ("labels", "|u1")):
        if name not in doc or doc[name] is None:
            continue
        if isinstance(doc[name], dict):  # the msgpack array map, its data in base64
            data = doc[name].get("data")
            if isinstance(data, str):
                try:
                    out[name] = {**doc[name], "data": base64.b64decode(data, validate=True)}
                except ValueError:
                    raise MessageError("schema", f"{name}: data must be base64 in JSON") from None
            continue
        try:
            arr = np.asarray(doc[name], dtype=np.float64 if name == "points" else np.int64)
        except (TypeError, ValueError):
            raise MessageError("schema", f"{name} must be a list of numbers") from None
        if name == "points" and (arr.ndim != 2 or arr.shape[1:] != (3,)):
            raise MessageError("shape", f"points must be a list of [x, y, z], got shape {list(arr.shape)}")
        if name == "labels" and (arr.ndim != 1 or (arr.size and (arr.min() < 0 or arr.max() > 255))):
            raise MessageError("shape", "labels must be a list of integers in 0..255")
        out[name] = encode_array(arr.astype(dtype))
    return out


def create_app(settings: GatewaySettings | None = None, session=None) -> FastAPI:
    """The FastAPI app; it opens (and closes) its own Zenoh session unless given one."""
    settings = settings or GatewaySettings()
    keys = Keys(settings.prefix)
    metrics = Metrics("gateway")
    stats = Stats(metrics)
    if not settings.api_token:
        log.warning("STACKLSH_API_TOKEN is not set: POST /v1/train is open to anyone who can reach %s:%d", settings.host, settings.port)
    assembler = Assembler(keys, stats)
    state = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        own = session is None
        s = open_session(settings.connect, settings.zenoh_config) if own else session
        handles = [assembler.subscribe(s)]
        presence = Presence(s, keys, "gateway", f"{settings.host}:{settings.port}", stats)
        state["session"] = s
        try:
            yield
        finally:
            presence.close()
            undeclare(handles)
            if own:
                s.close()

    app = FastAPI(
        title="stacklsh gateway", version="1",
        description="Label point clouds with the live stacked-LSH model; feed labelled clouds to the fleet.",
        lifespan=lifespan,
    )
    app.state.assembler, app.state.metrics, app.state.stats = assembler, metrics, stats

    async def read_cloud(request: Request, require_labels: bool) -> Cloud:
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > settings.max_body_bytes:
            raise MessageError("too_large", f"body of {int(declared):,} bytes is over the {settings.max_body_bytes:,} byte limit")
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > settings.max_body_bytes:
                raise MessageError("too_large", f"body is over the {settings.max_body_bytes:,} byte limit")
        body = bytes(body)
        kind = request.headers.get("content-type", MSGPACK).split(";")[0].strip().lower()
        if kind in (MSGPACK, "application/x-msgpack"):
            return decode_cloud(body, require_labels=require_labels, max_points=settings.max_points)
        if kind == "application/json":
            try:
                doc = json.loads(body)
            except ValueError as exc:
                raise MessageError("not_json", f"not JSON: {exc}") from None
            return decode_cloud(_cloud_from_json(doc), require_labels=require_labels, max_points=settings.max_points)
        if kind == "application/octet-stream":
            if require_labels:
                raise MessageError("schema", "raw float32 bodies carry no labels: train with msgpack or JSON")
            if len(body) % 12:
                raise MessageError("shape", f"a raw body is float32 N x 3: {len(body)} bytes is not a multiple of 12")
            doc = {"frame": request.query_params.get("frame", "http"), "seq": int(request.query_params.get("seq", "0")),
                   "points": {"dtype": "<f4", "shape": [len(body) // 12, 3], "data": body}}
            return decode_cloud(doc, max_points=settings.max_points)
        raise MessageError("content_type", f"unsupported content type {kind!r}: use {MSGPACK}, application/json or application/octet-stream")

    def authorise(request: Request, entry: str) -> None:
        if not settings.api_token:
            return
        given = request.headers.get("authorization", "")
        scheme, _, token = given.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), settings.api_token.encode()):
            stats.reject(entry, "unauthorised")
            raise HTTPException(401, detail={"reason": "unauthorised", "message": "a valid bearer token is required (Authorization: Bearer <token>)"}, headers={"WWW-Authenticate": "Bearer"})

    def refuse(entry: str, exc: MessageError) -> HTTPException:
        stats.reject(entry, exc.reason)
        status = 413 if exc.reason == "too_large" else 415 if exc.reason == "content_type" else 400
        return HTTPException(status_code=status, detail={"reason": exc.reason, "message": str(exc)})

    def respond(request: Request, doc: dict, arrays: dict) -> Response:
        if MSGPACK in request.headers.get("accept", ""):
            return Response(pack({**doc, **{k: encode_array(v) for k, v in arrays.items()}}), media_type=MSGPACK)
        return JSONResponse({**doc, **{k: v.tolist() for k, v in arrays.items()}})

    @app.post("/v1/classify", summary="Label every point of a cloud")
    async def classify(request: Request, proba: bool = Query(False, description="also return class probabilities")):
        started = time.perf_counter()
        if settings.guard_classify:
            authorise(request, "http_classify")
        try:
            cloud = await read_cloud(request, require_labels=False)
        except MessageError as exc:
            raise refuse("http_classify", exc) from None
        model, version = assembler.model()
        if model is None:
            stats.reject("http_classify", "no_model")
            raise HTTPException(503, detail={"reason": "no_model", "message": "no model yet: train the fleet or publish a model"})
        decoded = time.perf_counter()
        from starlette.concurrency import run_in_threadpool

        timings = {}
        scores = await run_in_threadpool(lambda: model.decision_function(cloud.points, timings=timings))
        if proba:
            scores = model.proba_from_scores(scores)
        labels = scores.argmax(axis=1).astype(np.uint8)
        done = time.perf_counter()
        timings["total"] = done - started
        for stage, seconds in timings.items():
            metrics.stage.labels("gateway", stage).observe(seconds)
        metrics.latency.labels("http").observe(done - started)
        metrics.classified.labels("gateway").inc(len(labels))
        doc = {"frame": cloud.frame, "seq": cloud.seq, "model_version": version, "latency_ms": (done - started) * 1000.0,
               "timings": {"decode_ms": (decoded - started) * 1000.0, "model_ms": (done - decoded) * 1000.0}}
        arrays = {"labels": labels}
        if proba:
            arrays["proba"] = scores.astype(np.float16)
        return respond(request, doc, arrays)

    @app.post("/v1/train", summary="Put a labelled cloud on the bus for the fleet to learn")
    async def train(request: Request, sensor: str = Query("http", pattern=r"^[A-Za-z0-9_.\-]{1,64}$")):
        authorise(request, "http_train")
        try:
            cloud = await read_cloud(request, require_labels=True)
        except MessageError as exc:
            raise refuse("http_train", exc) from None
        labelled = int((cloud.labels != 255).sum())
        payload = encode_cloud(cloud.frame, cloud.seq, cloud.points, cloud.labels, cloud.stamp or time.time())
        state["session"].put(keys.train(sensor), payload, congestion_control=BLOCK)
        metrics.trained.labels("gateway").inc(labelled)
        return {"accepted": labelled, "points": len(cloud.points), "key": keys.train(sensor)}

    @app.get("/v1/model", summary="The live model: version, parameters, codes populated, points learned")
    def model_info():
        info = assembler.info()
        info["classes"] = _class_names(info.get("n_classes"))
        return info

    @app.get("/metrics", include_in_schema=False)
    def metrics_endpoint():
        _, version = assembler.model()
        metrics.version.labels("gateway").set(version)
        if assembler.updated:
            metrics.snapshot_age.labels("gateway").set(time.time() - assembler.updated)
        try:
            alive = state["session"].liveliness().get(keys.alive("learner", "*"), timeout=0.5)
            metrics.learners_alive.set(sum(1 for reply in alive if reply.ok is not None))
        except Exception:  # noqa: BLE001 - a metrics scrape never fails for the bus
            log.exception("cannot count the learners")
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/healthz", summary="The process is alive")
    def healthz():
        return {"status": "ok"}

    @app.get("/readyz", summary="A model can label points")
    def readyz():
        model, version = assembler.model()
        if model is None:
            return JSONResponse({"ready": False, "reason": "no model assembled yet"}, status_code=503)
        return {"ready": True, "model_version": version}

    return app


def _class_names(n):
    from stacklsh.classes import OAKLAND_CLASSES

    if n is None or n == len(OAKLAND_CLASSES):
        return list(OAKLAND_CLASSES)
    return [f"class_{i}" for i in range(n)]


def serve(settings: GatewaySettings) -> None:
    """Run the gateway until SIGINT or SIGTERM (uvicorn handles both)."""
    import uvicorn

    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="warning")
