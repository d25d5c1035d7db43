"""The gateway's runtime and its FastAPI dependencies (auth, the live model, the cloud of a body)."""

from __future__ import annotations

import hmac
import threading
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Annotated, Any

import zenoh
from fastapi import Depends, HTTPException, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from service.bodies import FileBody, read_cloud
from service.settings import GatewaySettings
from service.view import Viewer
from stacklsh.classes import OAKLAND_TABLE
from stacklsh.featureset import FEATURE_SETS
from stacklsh.parts import estimator_for
from stacklsh.stacked import StackedLSH
from worker.assembly import Assembler
from worker.bus import Keys, Stats
from worker.messages import Cloud, MessageError, check_cloud_fits
from worker.metrics import Metrics
from worker.roster import Roster
from worker.runtime import return_freed_memory

#: seconds a client refused for the point budget is asked to wait (Retry-After)
RETRY_AFTER_S = 1
#: the widest cloud any named feature set can take: the limit before the fleet has an encoding
_NARROWEST_EXTENT = min(StackedLSH(features=f).max_extent for f in FEATURE_SETS)


def class_table(info: dict, started_with: dict | None = None) -> dict:
    """The fleet's class table, from its encoding; before there is one, the table the fleet
    was started with (``started_with``), else Oakland's; Oakland's for an encoding that
    carries none, ``class_<i>`` for a class count without a table."""
    table = info.pop("class_table", None)
    n = info.get("n_classes")
    if table is None and n is None and started_with is not None:
        return started_with
    if table is None and n is not None and n != len(OAKLAND_TABLE):
        return {"classes": [{"name": f"class_{i}", "reads": [], "writes": None} for i in range(n)], "ignore": []}
    return table or OAKLAND_TABLE.to_doc()


class PointBudget:
    """The points of the bodies in flight, held against a limit (thread-safe)."""

    def __init__(self, limit: int, metrics: Metrics):
        self.limit, self.metrics = limit, metrics
        self.held = 0
        self._lock = threading.Lock()

    def take(self, n: int) -> bool:
        with self._lock:
            if self.held + n > self.limit:
                return False
            self.held += n
        self.metrics.queue.labels("gateway", "points_in_flight").set(self.held)
        return True

    def give(self, n: int) -> None:
        with self._lock:
            self.held -= n
        self.metrics.queue.labels("gateway", "points_in_flight").set(self.held)


@dataclass
class Gateway:
    """What the routes share: settings, bus keys, metrics, the live model, the fleet's roster,
    the bus session."""

    settings: GatewaySettings
    keys: Keys
    metrics: Metrics
    stats: Stats
    assembler: Assembler
    viewer: Viewer
    roster: Roster
    session: zenoh.Session | None = None  # set by the lifespan
    class_table: dict | None = None  # the table the fleet was started with (settings.classes), until its encoding says
    budget: PointBudget = field(init=False)
    labelling: ThreadPoolExecutor = field(init=False)  # a thread for each cloud or tile being labelled at once
    _extents: dict = field(default_factory=dict, init=False)  # encoding id -> its max extent
    stopping: threading.Event = field(default_factory=threading.Event, init=False)  # set as the server shuts down: streams end

    def __post_init__(self):
        self.budget = PointBudget(self.settings.max_points_in_flight, self.metrics)
        # labelling on threads of its own: their malloc arenas are the only ones that keep a
        # cloud's working set (reuse_freed_memory; return_freed_memory gives a big one's back),
        # and the same OpenMP teams serve every cloud
        self.labelling = ThreadPoolExecutor(self.settings.labelling_slots, thread_name_prefix="labelling")

    def label(self, work):
        """``work()`` on a labelling thread, once one is free (jobs wait in order); its result."""
        return self.labelling.submit(work).result()

    def classes(self) -> dict:
        """The class table labels index into (:func:`class_table` of the fleet's encoding)."""
        enc = self.assembler.encoding
        info = {} if enc is None else {"n_classes": enc.n_classes, "class_table": enc.params.get("class_table")}
        return class_table(info, self.class_table)

    def max_extent(self) -> float:
        """The widest cloud (m, any axis) the fleet's model takes
        (:attr:`~stacklsh.stacked.StackedLSH.max_extent`); before an encoding, the
        narrowest of the named feature sets'."""
        enc = self.assembler.encoding
        if enc is None:
            return _NARROWEST_EXTENT
        if enc.id not in self._extents:
            self._extents[enc.id] = estimator_for(enc.params).max_extent
        return self._extents[enc.id]


async def get_gateway(request: Request) -> Gateway:  # async: a sync dependency costs a thread pool hop a request
    return request.app.state.gateway


GatewayDep = Annotated[Gateway, Depends(get_gateway)]

#: the bearer scheme every guarded route depends on (a test checks that each does)
bearer = HTTPBearer(auto_error=False, description="the token of STACKLSH_API_TOKEN; routes are open while it is unset")


def require_token(entry: str, *, only_if: str | Callable[[Request], bool] | None = None):
    """A dependency refusing (401) requests without the bearer token, when a token is set
    (and, with ``only_if``, when that boolean setting is on, or that test of the request is
    true); refusals count under ``entry``."""

    # async, as it never blocks: a sync dependency waits for a worker thread, and under load a
    # request could wait out its body's deadline before it started reading the body
    async def check(request: Request, gateway: GatewayDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        settings = gateway.settings
        if not settings.api_token:
            return
        if isinstance(only_if, str) and not getattr(settings, only_if) or callable(only_if) and not only_if(request):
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
classes_token = require_token("http_classes")
classify_token = require_token("http_classify", only_if="guard_classify")
#: the viewer's clouds are the fleet's scans: the token guards them, and what classify adds to them (``?show=``)
view_token = require_token("http_view")
show_token = require_token("http_classify", only_if=lambda request: "show" in request.query_params)


#: the status of a refusal by its reason; 400 for the others
_STATUS = {"too_large": 413, "content_type": 415, "body_timeout": 408, "busy": 429, "no_log": 503, "store": 503}


def refuse(stats: Stats, entry: str, exc: MessageError) -> HTTPException:
    """The 4xx for a bad body, counted under ``entry``."""
    stats.reject(entry, exc.reason)
    status = _STATUS.get(exc.reason, 400)
    headers = {"Retry-After": str(RETRY_AFTER_S)} if status in (429, 503) else {"Connection": "close"} if status == 408 else None
    return HTTPException(status_code=status, detail={"reason": exc.reason, "message": str(exc)}, headers=headers)


class Reservation:
    """A request's points held in the budget: a guess from its Content-Length before its
    body is read, the cloud's count once it is decoded."""

    def __init__(self, gateway: Gateway, entry: str, points: int):
        self.gateway, self.entry, self.points = gateway, entry, 0
        self.resize(points)

    def resize(self, points: int) -> None:
        budget = self.gateway.budget
        if points > self.points and not budget.take(points - self.points):
            raise refuse(self.gateway.stats, self.entry, MessageError(
                "busy", f"{budget.held:,} points are in flight and this request needs {points - self.points:,} more: "
                        f"over the gateway's budget of {budget.limit:,} (max_points_in_flight); retry in {RETRY_AFTER_S} s"))
        if points < self.points:
            budget.give(self.points - points)
        self.points = points

    def release(self) -> None:
        self.gateway.budget.give(self.points)
        self.points = 0


def _points_guess(request: Request, settings: GatewaySettings) -> int:
    """The most points a body can hold, from its declared size (12 bytes a point, float32
    x y z: the leanest of the bodies but LAZ and ASCII PLY, which are counted again once
    decoded); the size limit's worth without a Content-Length."""
    declared = request.headers.get("content-length", "")
    size = int(declared) if declared.isdigit() and len(declared) < 20 else settings.max_body_bytes
    return max(1, min(settings.max_points, min(size, settings.max_body_bytes) // 12))


def points_reserved(entry: str):
    """A dependency holding the points of a request's body in the budget (429 with
    Retry-After over it) until its answer is made, then giving back the memory a big one freed."""

    async def reserve(request: Request, gateway: GatewayDep) -> AsyncIterator[Reservation]:
        held = Reservation(gateway, entry, _points_guess(request, gateway.settings))
        try:
            yield held
        finally:
            big = held.points > gateway.settings.tile_points
            held.release()
            if big:
                await run_in_threadpool(return_freed_memory)

    reserve.__name__ = f"points_for_{entry}"
    return reserve


@dataclass(frozen=True)
class Received:
    """A checked cloud, with when its request started and when it was decoded (perf_counter)."""

    cloud: Cloud
    started: float
    decoded: float
    file: FileBody | None = None  # the LAS/LAZ, PLY or PCD file the cloud came in, to answer with


def check_fleet_can_take(gateway: Gateway, cloud: Cloud) -> None:
    """Refuse what the fleet would drop: a cloud wider than its model's voxel grids number,
    labels outside its class table."""
    table = gateway.classes()
    check_cloud_fits(cloud, len(table["classes"]), gateway.max_extent(), [c["name"] for c in table["classes"]])


async def _received(request: Request, gateway: Gateway, entry: str, held: Reservation, **kwargs) -> Received:
    started = time.perf_counter()
    try:
        cloud, file = await read_cloud(request, gateway.settings, **kwargs)
        held.resize(len(cloud.points))
        check_fleet_can_take(gateway, cloud)
    except MessageError as exc:
        raise refuse(gateway.stats, entry, exc) from None
    except ValueError as exc:  # numpy refusing what the checks let through, e.g. a shape of 2**63 x 0
        raise refuse(gateway.stats, entry, MessageError("shape", f"not a cloud: {exc}")) from None
    return Received(cloud, started, time.perf_counter(), file)


#: a seq: what msgpack (the bus, the answers) carries
Seq = Annotated[int, Query(ge=-(1 << 63), le=(1 << 64) - 1, description="the sequence number of a raw float32 or file body")]


async def scan_body(
    request: Request, gateway: GatewayDep, held: Annotated[Reservation, Depends(points_reserved("http_classify"))],
    frame: Annotated[str, Query(min_length=1, max_length=256, description="the frame of a raw float32 or file body")] = "http",
    seq: Seq = 0,
) -> Received:
    """The cloud to label, from a msgpack, JSON, raw float32, LAS/LAZ, PLY or PCD body."""
    return await _received(request, gateway, "http_classify", held, require_labels=False, frame=frame, seq=seq, files=True)


async def labelled_body(request: Request, gateway: GatewayDep, held: Annotated[Reservation, Depends(points_reserved("http_train"))]) -> Received:
    """The labelled cloud to learn, from a msgpack or JSON body."""
    return await _received(request, gateway, "http_train", held, require_labels=True)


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
        raise HTTPException(503, detail={"reason": "no_model", "message": "no model yet: train the fleet or publish a model"},
                            headers={"Retry-After": str(RETRY_AFTER_S)})
    return Live(model, version)


ScanBody = Annotated[Received, Depends(scan_body)]
LabelledBody = Annotated[Received, Depends(labelled_body)]
LiveModel = Annotated[Live, Depends(live_model)]
