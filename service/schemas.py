"""What the gateway answers (response models) and the request bodies it declares."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

MSGPACK = "application/msgpack"
LAS = "application/vnd.las"
LAZ = "application/vnd.laszip"
PLY = "application/x-ply"
PCD = "application/x-pcd"


# -- answers ------------------------------------------------------------------------------------
class Problem(BaseModel):
    """Why a request was refused."""

    reason: str = Field(description="a short code: unauthorised, no_model, too_large, content_type, not_json, not_msgpack, schema, shape, dtype, nan, "
                                    "bad_cloud, bad_file, extent, label, too_deep, busy, body_timeout, invalid_query, ...", examples=["shape"])
    message: str = Field(description="what is wrong, for a person", examples=["points must have shape [N, 3], got [10, 2]"])


class ErrorAnswer(BaseModel):
    """A refused request."""

    detail: Problem


class Timings(BaseModel):
    decode_ms: float = Field(description="reading and checking the body")
    model_ms: float = Field(description="labelling the points")


class ClassifyResult(BaseModel):
    """The labels of a cloud, one per point in order (255: no class)."""

    frame: str
    seq: int
    model_version: int
    latency_ms: float
    timings: Timings
    labels: list[Annotated[int, Field(ge=0, le=255)]]
    proba: list[list[float]] | None = Field(default=None, description="N x classes, with ?proba=true only")


class TrainAccepted(BaseModel):
    """A labelled cloud committed to the training log: acknowledged."""

    accepted: int = Field(description="labelled points (label != 255)")
    points: int
    key: str = Field(description="the training log's key the cloud went to", examples=["pcc/log/append/http"])
    lsn: int = Field(description="the cloud's place in the training log")
    duplicate: bool = Field(description="the log held a cloud of this frame and seq already: it is learned once")


class PartAge(BaseModel):
    version: int
    age_s: float


class ClassEntry(BaseModel):
    name: str
    reads: list[int]
    writes: int | None
    retired: bool = Field(default=False, description="removed from the table: never predicted; its index stays")


class ClassTableDoc(BaseModel):
    classes: list[ClassEntry]
    ignore: list[int]


class ClassChangeRequest(BaseModel):
    """A change of the live class table (``stacklsh classes``): no class moves its index."""

    model_config = ConfigDict(extra="forbid")

    op: Literal["add", "split", "rename", "remove"] = Field(description="add: a new class, last; split: a new class, last, takes some of a class's "
                                                                        "codes and starts as a copy of it; rename; remove: never predicted again, its codes ignored")
    name: str = Field(description="the new class (add), else the class split, renamed or removed", examples=["car"])
    to: str | None = Field(default=None, description="rename: the new name; split: the new class's name")
    reads: list[int] = Field(default_factory=list, description="add, split: the codes the new class reads", examples=[[10]])
    writes: int | None = Field(default=None, description="add, split: the code written for the new class (default: the first it reads)")
    encoding: str | None = Field(default=None, description="the encoding id (hex, GET /v1/classes) of the table this change is for: "
                                                           "409 if the table changed since; none: whatever the table is now")


class ClassTableAnswer(BaseModel):
    """The fleet's class table, as its context learner holds it."""

    encoding: str = Field(description="the id (hex) of the encoding that carries this table")
    class_table: ClassTableDoc
    class_changes: list[dict] = Field(description="the changes made since the fleet started, in order")
    made: str | None = Field(default=None, description="the change this answer made, in words")


class LearnerLag(BaseModel):
    through: int = Field(description="every entry of the training log up to this lsn is learned")
    points_behind: int = Field(description="labelled points of the log this learner has not learned yet")
    seconds_behind: float = Field(description="age of the oldest entry it has not learned (0: caught up)")
    reported: bool = Field(description="whether the log has heard from this learner since it started")


class WorkerState(BaseModel):
    role: str
    state: Literal["answering", "silent", "gone"] = Field(description="answering: its status came within 3 s; silent: its liveliness token is up "
                                                                      "but it has not answered for longer (stopped, hung); gone: its token went away (dead, cut off)")
    silent_s: float = Field(description="seconds since it last answered (since it was first seen, if it never did)")
    pid: int | None = Field(default=None, description="its process id, as its last status answer said")
    host: str | None = Field(default=None, description="its host name, as its last status answer said")


class ModelInfo(BaseModel):
    """The live model; the encoding's parameters appear once an encoding part has arrived."""

    version: int
    ready: bool
    encoding: str | None = Field(description="the encoding id in hex, None before the first part")
    bits: int | None = None
    hamming_radius: int | None = None
    folds: int | None = None
    features: str | None = None
    scale: float | None = Field(default=None, description="what every length of the features and the context is multiplied by (1: Oakland's; a fleet of --scale auto takes it from its first labelled cloud)")
    online_replay: float | None = Field(default=None, description="the share of each labelled batch the code learners learn again from an even sample of their past (0: none)")
    n_classes: int | None = None
    codes_populated: int
    points_learned: int = Field(description="labelled points the model has learned, each once (with a published model's, learned in batch)")
    points_acknowledged: int | None = Field(default=None, description="labelled points in the training log: acknowledged to their senders (None: no log answered)")
    rows_replayed: int | None = Field(default=None, description="rows the code learners learned again from their replay samples, beside the points learned")
    learners: dict[str, LearnerLag] | None = Field(default=None, description="each learner's lag behind the training log (None: no log answered)")
    workers: dict[str, WorkerState] | None = Field(default=None, description="every worker of the fleet the gateway has seen ({role}/{id}), and whether it answers")
    stacked: bool
    parts: dict[str, PartAge] = Field(description="shard/<i> and context: version and age of each part")
    classes: list[str] = Field(description="the name of each class, by index: labels are indices into it")
    class_table: ClassTableDoc = Field(description="each class's name and the codes it reads (from files) and writes, and the codes read as not labelled")


class ViewClass(BaseModel):
    name: str
    colour: str = Field(description="RGB hex, as the viewer draws it", examples=["#2ca02c"])


class ViewSensor(BaseModel):
    """The latest labelled cloud of a sensor (or of a file shown with POST /v1/classify?show=)."""

    id: int = Field(description="a later cloud has a larger id")
    sensor: str
    source: Literal["bus", "file"] = Field(description="bus: a scan and its labels message; file: POST /v1/classify?show=")
    frame: str
    seq: int
    model_version: int
    latency_ms: float = Field(description="the labels message's latency (its hasher's; for a file, the gateway's)")
    age_s: float = Field(description="seconds since its labels came")
    points: int = Field(description="points of the labels message")
    shown: int = Field(description="points drawn: every point, or view_points of them drawn evenly")
    counts: list[int] = Field(description="points of each class (by index) in the labels message")
    unlabelled: int = Field(description="points labelled 255 (a PointCloud2's NaN points)")


class ViewLatency(BaseModel):
    window_s: float
    scans: int = Field(description="scans labelled in the window")
    p50_ms: float | None = Field(description="None without a scan in the window")
    p99_ms: float | None


class ViewState(BaseModel):
    """What the viewer shows: the classes, the latest cloud of each sensor, the scan latency."""

    version: int = Field(description="grows with every cloud the viewer takes")
    live: bool = Field(description="the gateway follows the scans and labels on the bus (setting view)")
    view_points: int = Field(description="the most points drawn of a cloud")
    classes: list[ViewClass]
    unlabelled_colour: str
    sensors: list[ViewSensor]
    latency: ViewLatency = Field(description="the scans labelled in the last minute")


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    ready: Literal[True] = True
    model_version: int


class NotReady(BaseModel):
    ready: Literal[False] = False
    reason: str


_DESCRIPTIONS = {
    400: "a malformed body (bad_file: a corrupt or truncated LAS/LAZ, PLY or PCD file; extent: a cloud wider than the model's "
         "voxel grids span; label: a label outside the fleet's class table; bad_change: a class change the table cannot take): "
         "the message names the field",
    401: "no valid bearer token (when STACKLSH_API_TOKEN is set)",
    408: "the body did not all come within body_timeout_s (the connection is closed)",
    413: "a body over max_body_bytes or a cloud over max_points",
    415: "a content type other than the declared ones",
    404: "no such sensor in the viewer (none of its scans has been labelled, or it was forgotten)",
    409: "the class table is not the one the request was for (conflict: read it again), or the fleet has no model yet (no_model)",
    422: "a query parameter out of its range (reason invalid_query: the message names it)",
    429: "the points in flight are at max_points_in_flight: retry after Retry-After seconds",
    503: "no model assembled yet (classify), no training log answered in time (train: not acknowledged, retry), no context learner "
         "answered or it could not save (classes: unchanged, retry)",
}

#: the answers that carry a header a client acts on
_HEADERS = {
    429: {"Retry-After": {"description": "seconds to wait before retrying", "schema": {"type": "integer"}}},
    503: {"Retry-After": {"description": "seconds to wait before retrying", "schema": {"type": "integer"}}},
    401: {"WWW-Authenticate": {"description": "Bearer", "schema": {"type": "string"}}},
}


def errors(*codes: int) -> dict:
    """``responses=`` for the given status codes, each an :class:`ErrorAnswer`."""
    return {code: {"model": ErrorAnswer, "description": _DESCRIPTIONS[code], **({"headers": _HEADERS[code]} if code in _HEADERS else {})}
            for code in codes}


# -- request bodies -----------------------------------------------------------------------------
class ArrayBase64(BaseModel):
    """An array as in msgpack, its little-endian bytes in base64."""

    model_config = ConfigDict(extra="forbid")

    dtype: str = Field(examples=["<f4"])
    shape: list[Annotated[int, Field(ge=0)]]
    data: str = Field(json_schema_extra={"contentEncoding": "base64"})


class ArrayBytes(BaseModel):
    """An array: dtype, shape and its little-endian bytes."""

    model_config = ConfigDict(extra="forbid")

    dtype: str = Field(examples=["<f4"])
    shape: list[Annotated[int, Field(ge=0)]]
    data: bytes


Point = Annotated[list[float], Field(min_length=3, max_length=3)]
Seq = Annotated[int, Field(ge=-(1 << 63), le=(1 << 64) - 1)]
Label = Annotated[int, Field(ge=0, le=255)]


class CloudJSON(BaseModel):
    """A cloud in JSON: points as [[x, y, z], ...] or an array map; labels (255: unlabelled) likewise."""

    model_config = ConfigDict(extra="forbid")

    frame: str = Field(min_length=1, max_length=256)
    seq: Seq
    stamp: float = 0.0
    points: Annotated[list[Point], Field(min_length=1)] | ArrayBase64
    labels: list[Label] | ArrayBase64 | None = None


class LabelledCloudJSON(CloudJSON):
    labels: list[Label] | ArrayBase64


class CloudMsgpack(BaseModel):
    """A cloud in msgpack, as on the bus."""

    model_config = ConfigDict(extra="forbid")

    frame: str = Field(min_length=1, max_length=256)
    seq: Seq
    stamp: float = 0.0
    points: ArrayBytes
    labels: ArrayBytes | None = None


class LabelledCloudMsgpack(CloudMsgpack):
    labels: ArrayBytes


def inline_schema(model: type[BaseModel]) -> dict:
    """The JSON schema of ``model`` with its ``$defs`` inlined (for ``openapi_extra``)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def resolve(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return resolve(defs[node["$ref"].rsplit("/", 1)[-1]])
            return {k: resolve(v) for k, v in node.items()}
        if isinstance(node, list):
            return [resolve(v) for v in node]
        return node

    return resolve(schema)


RAW_POINTS = {"type": "string", "format": "binary", "description": "float32 N x 3, little-endian, x y z per point (?frame= and ?seq= name it)"}


#: the file bodies of ``POST /v1/classify``, each answered with the same kind of file
FILES = {
    LAS: {"type": "string", "format": "binary", "description": "a LAS file (1.0-1.4, any point format); answered with the same file, its classification set to ASPRS codes"},
    LAZ: {"type": "string", "format": "binary", "description": "a LAZ file; answered as LAZ, like a LAS file"},
    PLY: {"type": "string", "format": "binary", "description": "a PLY file (ascii or binary); answered with a binary PLY of double x, y, z and a uchar label (the class index)"},
    PCD: {"type": "string", "format": "binary", "description": "a PCD v0.7 file (ascii, binary or binary_compressed); answered with a binary PCD of "
                                                               "double x, y, z and a uint32 label (the class index, as PCL's PointXYZL)"},
}


def request_body(*, labelled: bool) -> dict:
    """``openapi_extra`` declaring the bodies a route reads itself (the handler reads the raw body)."""
    example = {"frame": "scan", "seq": 1, "points": [[0.0, 0.0, 0.0], [1.0, 0.5, 0.2], [0.5, 1.0, 2.0]]}
    if labelled:
        example["labels"] = [3, 3, 255]
    content = {
        MSGPACK: {"schema": inline_schema(LabelledCloudMsgpack if labelled else CloudMsgpack)},
        "application/json": {"schema": inline_schema(LabelledCloudJSON if labelled else CloudJSON), "example": example},
    }
    if not labelled:
        content["application/octet-stream"] = {"schema": RAW_POINTS}
        content.update({media: {"schema": schema} for media, schema in FILES.items()})
    return {"requestBody": {"required": True, "content": content}}
