"""The HTTP gateway's app factory: classification and training over HTTP, the live model, metrics.

The model is assembled in this process from the fleet's parts (``{prefix}/model/**``, a
subscription plus a first query), the same way the hashers assemble theirs, so for the same
parts HTTP and the bus give the same labels. ``POST /v1/train`` puts the labelled cloud on
``{prefix}/train/{sensor}`` for the hashers; nothing is learned here. The routes are in
:mod:`service.routes`, their dependencies in :mod:`service.deps`.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

import zenoh
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from service.deps import Gateway
from service.routes import api_router
from service.routes.view import STATIC
from service.settings import GatewaySettings
from service.view import Viewer
from worker.assembly import Assembler
from worker.bus import Keys, Presence, Stats, open_session, undeclare
from worker.metrics import Metrics
from worker.roster import Roster

log = logging.getLogger(__name__)


def create_app(settings: GatewaySettings | None = None, *, session: zenoh.Session | None = None) -> FastAPI:
    """The FastAPI app; it opens (and closes) its own Zenoh session unless given one."""
    settings = settings or GatewaySettings()
    keys = Keys(settings.prefix)
    metrics = Metrics("gateway")
    stats = Stats(metrics)
    viewer = Viewer(keys, stats, view_points=settings.view_points, max_sensors=settings.view_sensors, max_points=settings.max_points)
    gateway = Gateway(settings, keys, metrics, stats, Assembler(keys, stats), viewer, Roster(keys))
    if settings.classes is not None:
        from stacklsh.io import read_class_table

        gateway.class_table = read_class_table(settings.classes).to_doc()
    if not settings.api_token:
        log.warning("STACKLSH_API_TOKEN is not set: POST /v1/train and POST /v1/classes are open to anyone who can reach %s:%d", settings.host, settings.port)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        own = session is None
        s = open_session(settings.connect, settings.zenoh_config) if own else session
        handles = [gateway.assembler.subscribe(s), *(viewer.subscribe(s) if settings.view else ())]
        presence = Presence(s, keys, "gateway", f"{settings.host}:{settings.port}", stats)
        gateway.roster.start(s)
        gateway.session = s
        try:
            yield
        finally:
            gateway.stopping.set()
            gateway.roster.close()
            presence.close()
            undeclare(handles)
            gateway.session = None
            if own:
                s.close()

    app = FastAPI(
        title="stacklsh gateway", version="1",
        description="Label point clouds with the live stacked-LSH model; feed labelled clouds to the fleet. "
                    "[The viewer](/): the latest labelled scan of each sensor in 3-D, the live model, and files dropped to classify.",
        lifespan=lifespan,
    )
    app.state.gateway = gateway
    app.include_router(api_router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.exception_handler(RequestValidationError)
    async def invalid_query(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI validates the query parameters only (the routes read their bodies): one
        # problem, in the shape of every other refusal, naming the parameter; counted
        first = exc.errors()[0]
        where = " ".join(str(part) for part in first.get("loc", ()))
        gateway.stats.reject(http_entry(request.url.path), "invalid_query")
        return JSONResponse({"detail": {"reason": "invalid_query", "message": f"{where}: {first.get('msg', 'invalid')}"}}, status_code=422)

    return app


#: the key refusals are counted under, by path
_ENTRIES = {"/v1/classify": "http_classify", "/v1/train": "http_train", "/v1/classes": "http_classes", "/v1/view": "http_view", "/v1/view/events": "http_view", "/v1/view/scan": "http_view"}


def http_entry(path: str) -> str:
    """The key a refusal of a request to ``path`` is counted under."""
    return _ENTRIES.get(path, "http")


def serve(settings: GatewaySettings) -> None:
    """Run the gateway until SIGINT or SIGTERM (uvicorn handles both)."""
    from service.server import http_server

    http_server(create_app(settings), settings).run()
