"""The HTTP gateway: classification and training over HTTP, the live model, metrics.

The model is assembled in this process from the fleet's parts (``{prefix}/model/**``, a
subscription plus a first query), the same way the hashers assemble theirs, so for the same
parts HTTP and the bus give the same labels. ``POST /v1/train`` puts the labelled cloud on
``{prefix}/train/{sensor}`` for the hashers; nothing is learned here.
"""

from __future__ import annotations

import json
import logging
import time
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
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
)
from worker.messages import (
    MAX_POINTS,
    Cloud,
    MessageError,
    decode_cloud,
    encode_cloud,
    pack,
)

log = logging.getLogger(__name__)

MSGPACK = "application/msgpack"
#: latency buckets (seconds): a 100k-point cloud takes a few hundred ms on two cores
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0)


class GatewaySettings(BaseSettings):
    """The gateway's settings, from flags or ``STACKLSH_GATEWAY_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="STACKLSH_GATEWAY_")

    connect: str = DEFAULT_ENDPOINT
    prefix: str = DEFAULT_PREFIX
    host: str = "127.0.0.1"
    port: int = 8000
    max_body_bytes: int = 64 << 20
    max_points: int = MAX_POINTS
    query_timeout_s: float = 2.0


class GatewayMetrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        r = self.registry
        self.latency = Histogram("stacklsh_request_latency_seconds", "HTTP request latency by endpoint and stage", ["endpoint", "stage"], buckets=LATENCY_BUCKETS, registry=r)
        self.points = Counter("stacklsh_points_classified_total", "Points labelled over HTTP", registry=r)
        self.trained = Counter("stacklsh_points_trained_total", "Labelled points put on the bus over HTTP", registry=r)
        self.rejected = Counter("stacklsh_messages_rejected_total", "Requests or messages refused, by reason", ["entry", "reason"], registry=r)
        self.version = Gauge("stacklsh_model_version", "Version of the assembled model", registry=r)
        self.age = Gauge("stacklsh_snapshot_age_seconds", "Seconds since the last model part arrived", registry=r)


def _cloud_from_json(doc) -> dict:
    """A cloud map from JSON: points as a list of [x, y, z], labels as a list of ints."""
    if not isinstance(doc, dict):
        raise MessageError("schema", "expected a JSON object")
    out = dict(doc)
    for name, dtype, shape in (("points", "<f4", None), ("labels", "|u1", None)):
        if name not in doc or doc[name] is None or isinstance(doc[name], dict):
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
    stats = Stats()
    metrics = GatewayMetrics()
    assembler = Assembler(keys, stats)
    state = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        own = session is None
        s = open_session(settings.connect) if own else session
        handles = [assembler.subscribe(s)]
        presence = Presence(s, keys, "gateway", f"{settings.host}:{settings.port}", stats)
        state["session"] = s
        try:
            yield
        finally:
            presence.close()
            for h in handles:
                h.undeclare()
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

    def refuse(entry: str, exc: MessageError) -> HTTPException:
        metrics.rejected.labels(entry, exc.reason).inc()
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
        try:
            cloud = await read_cloud(request, require_labels=False)
        except MessageError as exc:
            raise refuse("http_classify", exc) from None
        model, version = assembler.model()
        if model is None:
            metrics.rejected.labels("http_classify", "no_model").inc()
            raise HTTPException(503, detail={"reason": "no_model", "message": "no model yet: train the fleet or publish a model"})
        decoded = time.perf_counter()
        from starlette.concurrency import run_in_threadpool

        scores = await run_in_threadpool(model.predict_proba if proba else model.decision_function, cloud.points)
        labels = scores.argmax(axis=1).astype(np.uint8)
        done = time.perf_counter()
        metrics.latency.labels("classify", "decode").observe(decoded - started)
        metrics.latency.labels("classify", "model").observe(done - decoded)
        metrics.latency.labels("classify", "total").observe(done - started)
        metrics.points.inc(len(labels))
        doc = {"frame": cloud.frame, "seq": cloud.seq, "model_version": version, "latency_ms": (done - started) * 1000.0,
               "timings": {"decode_ms": (decoded - started) * 1000.0, "model_ms": (done - decoded) * 1000.0}}
        arrays = {"labels": labels}
        if proba:
            arrays["proba"] = scores.astype(np.float16)
        return respond(request, doc, arrays)

    @app.post("/v1/train", summary="Put a labelled cloud on the bus for the fleet to learn")
    async def train(request: Request, sensor: str = Query("http", pattern=r"^[A-Za-z0-9_.\-]{1,64}$")):
        try:
            cloud = await read_cloud(request, require_labels=True)
        except MessageError as exc:
            raise refuse("http_train", exc) from None
        labelled = int((cloud.labels != 255).sum())
        payload = encode_cloud(cloud.frame, cloud.seq, cloud.points, cloud.labels, cloud.stamp or time.time())
        state["session"].put(keys.train(sensor), payload, congestion_control=BLOCK)
        metrics.trained.inc(labelled)
        return {"accepted": labelled, "points": len(cloud.points), "key": keys.train(sensor)}

    @app.get("/v1/model", summary="The live model: version, parameters, codes populated, points learned")
    def model_info():
        info = assembler.info()
        info["classes"] = _class_names(info.get("n_classes"))
        return info

    @app.get("/metrics", include_in_schema=False)
    def metrics_endpoint():
        _, version = assembler.model()
        metrics.version.set(version)
        if assembler.updated:
            metrics.age.set(time.time() - assembler.updated)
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
