"""The bus's messages: msgpack maps with typed arrays, checked on the way in.

Everything that arrives may be hostile or broken, so :func:`decode_cloud` and friends accept
only the fields of the contract, only numeric dtypes whose byte count matches the shape,
finite coordinates and a bounded size; anything else raises :class:`MessageError`, whose
``reason`` is the label the rejection is counted under.

A cloud: ``{"frame": str, "seq": int, "stamp": float, "points": f32 N x 3, "labels": u1 N}``
(labels only when training; 255 = geometry only). Labels: ``{"frame", "seq", "labels": u1 N,
"model_version": int, "latency_ms": float, "status": str}`` (:data:`SCAN_STATUSES`) and
optionally ``"proba"`` (f16 N x C).
An array: ``{"dtype": "<f4", "shape": [N, 3], "data": <bytes>}``. Arrays, dtypes and size
limits are those of :mod:`stacklsh.codec`; its errors reach callers as :class:`MessageError`.

A scan may also be a CDR-encoded ROS 2 ``sensor_msgs/msg/PointCloud2`` (what
zenoh-bridge-ros2dds and rmw_zenoh put on the bus): :func:`decode_scan` tells the two apart by
the first bytes (a CDR encapsulation header is ``00 01`` little endian or ``00 00`` big endian;
a msgpack map starts with ``0x8X``, ``0xde`` or ``0xdf``) and :func:`decode_pointcloud2` reads
x, y, z (float32 or float64, at the offsets its fields name, any ``point_step``/``row_step``,
either byte order, organised or not). Points with a NaN or infinite coordinate (the holes of
an organised cloud) are not labelled, and answered with 255, so the labels keep the message's
``height x width`` order. :func:`encode_pointcloud2_labels` is the answer as a PointCloud2
(x, y, z float32 and a uint8 ``label``).
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stacklsh import codec
from stacklsh.arrays import column_ranges
from stacklsh.attributes import ATTRIBUTES, fields_read
from stacklsh.classes import UNLABELLED
from stacklsh.codec import CodecError, encode_array, pack

#: the most points one cloud may carry (a Velodyne HDL-64E turn is about 130k)
MAX_POINTS = 2_000_000
#: the largest message the workers decode
MAX_MESSAGE_BYTES = 256 << 20

CLOUD_FIELDS = {"frame", "seq", "stamp", "points", "labels"}
CLOUD_REQUIRED = {"frame", "seq", "points"}


class MessageError(CodecError):
    """A message that breaks the contract; ``reason`` labels the rejection in the metrics."""

    def __init__(self, reason: str, message: str):
        super().__init__(message, reason)


@contextmanager
def _as_message_error() -> Iterator[None]:
    """The codec's errors as :class:`MessageError`, with their reason."""
    try:
        yield
    except CodecError as exc:
        raise MessageError(exc.reason, str(exc)) from None


@dataclass
class Cloud:
    frame: str
    seq: int
    stamp: float
    points: np.ndarray  # float32 (n, 3)
    labels: np.ndarray | None = None  # uint8 (n,), 255 = geometry only
    ros: RosSource | None = None  # set when the cloud came as a PointCloud2
    #: per-point attributes of a PointCloud2 (``PointCloud.fields``' names), one value a point
    fields: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class RosSource:
    """What the answer to a PointCloud2 needs: its header, its shape, every point (NaN ones
    too) and which of them are in :attr:`Cloud.points`."""

    header: Any  # std_msgs/msg/Header (rosbags)
    height: int
    width: int
    xyz: np.ndarray  # float32 (height * width, 3)
    keep: np.ndarray  # bool (height * width,): finite, so labelled

    def full_labels(self, labels: np.ndarray) -> np.ndarray:
        """The labels of the kept points spread over all ``height * width`` (255 elsewhere)."""
        out = np.full(len(self.keep), 255, np.uint8)
        out[self.keep] = labels
        return out


def unpack(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """The msgpack map of a message (:class:`MessageError` if it is not one)."""
    with _as_message_error():
        return codec.unpack(data, max_bytes, what="message")


def read_array(m, name: str, kinds: str, ndim: int) -> np.ndarray:
    """An array from its map: a dtype of :data:`stacklsh.codec.ALLOWED_DTYPES` of one of
    ``kinds`` ("f", "u", "i"), ``ndim`` dimensions, and exactly the bytes its shape needs
    (a read-only view of them)."""
    with _as_message_error():
        return codec.decode_array(m, name, kind=kinds, ndim=ndim, copy=False)


def decode_cloud(data: bytes, *, require_labels: bool = False, max_points: int = MAX_POINTS) -> Cloud:
    """A checked :class:`Cloud` from a message (or an already unpacked map)."""
    doc = unpack(data) if isinstance(data, bytes | bytearray | memoryview) else data
    if not isinstance(doc, dict):
        raise MessageError("schema", "a cloud must be a map")
    unknown = set(doc) - CLOUD_FIELDS
    if unknown:
        raise MessageError("unknown_field", f"unknown fields {sorted(map(str, unknown))}; a cloud has {sorted(CLOUD_FIELDS)}")
    missing = CLOUD_REQUIRED - set(doc)
    if missing:
        raise MessageError("schema", f"missing fields {sorted(missing)}")
    frame, seq, stamp = doc["frame"], doc["seq"], doc.get("stamp", 0.0)
    if not isinstance(frame, str) or not 0 < len(frame) <= 256:
        raise MessageError("schema", "frame must be a non-empty string of at most 256 characters")
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise MessageError("schema", f"seq must be an integer, got {type(seq).__name__}")
    if not isinstance(stamp, int | float) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise MessageError("schema", "stamp must be a finite number (seconds)")
    points = read_array(doc["points"], "points", "f", 2)
    if points.shape[1] != 3:
        raise MessageError("shape", f"points must have shape [N, 3], got {list(points.shape)}")
    if len(points) == 0:
        raise MessageError("shape", "the cloud has no points")
    if len(points) > max_points:
        raise MessageError("too_large", f"{len(points):,} points is over the limit of {max_points:,} per cloud")
    points = points.astype(np.float32)
    if not np.isfinite(points).all():
        raise MessageError("nan", f"{int((~np.isfinite(points)).any(axis=1).sum())} points have NaN or infinite coordinates")
    labels = None
    if doc.get("labels") is not None:
        labels = read_array(doc["labels"], "labels", "u", 1)
        if labels.shape != (len(points),):
            raise MessageError("shape", f"labels must have shape [{len(points)}], got {list(labels.shape)}")
        if labels.max() > 255:  # a wider dtype than u1: casting would wrap 256 to 0
            raise MessageError("shape", "labels must be integers in 0..255")
        labels = labels.astype(np.uint8)
    elif require_labels:
        raise MessageError("schema", "a training cloud needs labels")
    return Cloud(frame, seq, float(stamp), points, labels)


def check_cloud_fits(cloud: Cloud, n_classes: int, max_extent: float | None = None, class_names=None, retired=()) -> None:
    """:class:`MessageError` for what the fleet would drop: a cloud wider than ``max_extent``
    (m, any axis: its model's voxel grids number no more), labels outside a class table of
    ``n_classes`` (``class_names`` name them in the message) or of a class ``retired``
    (removed from the table: indices)."""
    if max_extent is not None:
        lo, hi = column_ranges(cloud.points)  # np.ptp(axis=0) took 7.7 ms of a 100k request
        extent = hi - lo
        axis = int(extent.argmax())
        if float(extent[axis]) >= max_extent:
            raise MessageError("extent", f"points: the cloud spans {float(extent[axis]):,.0f} m along {'xyz'[axis]}; "
                               f"the model's finest voxel grid spans {max_extent:,.0f} m at most: send it in pieces")
    if cloud.labels is not None:
        wrong = cloud.labels[(cloud.labels >= n_classes) & (cloud.labels != UNLABELLED)]
        if len(wrong):
            names = ", ".join(f"{i} {name}" for i, name in enumerate(class_names)) if class_names else f"0..{n_classes - 1}"
            raise MessageError("label", f"labels: {len(wrong):,} of them (e.g. {int(wrong[0])}) are not classes of the fleet's table "
                               f"({names}; {UNLABELLED}: not labelled)")
        if len(retired):
            removed = cloud.labels[np.isin(cloud.labels, retired)]
            if len(removed):
                name = f" ({class_names[int(removed[0])]})" if class_names else ""
                raise MessageError("label", f"labels: {len(removed):,} of them are of class {int(removed[0])}{name}, which was removed from "
                                   f"the fleet's table: label its points {UNLABELLED} (not labelled) or as another class")


def encode_cloud(frame: str, seq: int, points, labels=None, stamp: float = 0.0) -> bytes:
    doc = {"frame": frame, "seq": int(seq), "stamp": float(stamp), "points": encode_array(np.asarray(points, np.float32))}
    if labels is not None:
        doc["labels"] = encode_array(np.asarray(labels, np.uint8))
    return pack(doc)


#: what became of a scan, in its answer: labelled, or not (every label 255) because the fleet
#: has no model yet, a newer scan took its place in a full queue, it waited past its age
#: limit, or it cannot be labelled (a cloud too wide, say)
SCAN_STATUSES = ("labelled", "no_model", "dropped", "too_old", "refused")


def encode_labels(frame: str, seq: int, labels, model_version: int, latency_ms: float, proba=None, status: str = "labelled") -> bytes:
    if status not in SCAN_STATUSES:
        raise ValueError(f"unknown scan status {status!r}")
    doc = {
        "frame": frame, "seq": int(seq), "labels": encode_array(np.asarray(labels, np.uint8)),
        "model_version": int(model_version), "latency_ms": float(latency_ms), "status": status,
    }
    if proba is not None:
        doc["proba"] = encode_array(np.asarray(proba, np.float16))
    return pack(doc)


def decode_labels(data: bytes) -> dict:
    """The labels map with its arrays decoded (for clients and tests)."""
    doc = unpack(data)
    doc["labels"] = read_array(doc["labels"], "labels", "u", 1)
    if "proba" in doc:
        doc["proba"] = read_array(doc["proba"], "proba", "f", 2)
    return doc


# -- ROS 2 PointCloud2 (CDR) --------------------------------------------------------------------
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: PointField datatypes: code -> (numpy type, bytes)
POINTFIELD_TYPES = {1: ("i1", 1), 2: ("u1", 1), 3: ("i2", 2), 4: ("u2", 2), 5: ("i4", 4), 6: ("u4", 4), 7: ("f4", 4), 8: ("f8", 8)}
#: the datatypes x, y and z may have: FLOAT32, FLOAT64
COORDINATE_TYPES = (7, 8)
#: a PointCloud2 with no frame_id gets this frame
DEFAULT_ROS_FRAME = "pointcloud2"


@functools.cache
def typestore():
    """The ROS 2 message types (rosbags' Humble store: PointCloud2 is the same in every distro)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def is_cdr(data) -> bool:
    """Whether ``data`` starts with a CDR encapsulation header (``00 00`` or ``00 01``): never
    a msgpack map, whose first byte is 0x80..0x8f, 0xde or 0xdf."""
    head = bytes(data[:4])
    return len(head) == 4 and head[0] == 0 and head[1] in (0, 1)


def decode_scan(data, *, max_points: int = MAX_POINTS) -> Cloud:
    """A scan: a msgpack cloud (:func:`decode_cloud`) or a CDR PointCloud2 (:func:`decode_pointcloud2`)."""
    if is_cdr(data):
        return decode_pointcloud2(data, max_points=max_points)
    return decode_cloud(data, max_points=max_points)


def ros_seq(sec: int, nanosec: int, data) -> int:
    """The seq of a PointCloud2 (ROS 2 headers have none): its stamp in nanoseconds, or, for a
    zero stamp, the CRC-32 of the message, so every hasher gives one message the same seq."""
    ns = int(sec) * 1_000_000_000 + int(nanosec)
    return ns if ns > 0 else zlib.crc32(bytes(data))


def decode_pointcloud2(data, *, max_points: int = MAX_POINTS) -> Cloud:
    """A checked :class:`Cloud` from a CDR-encoded ``sensor_msgs/msg/PointCloud2``.

    frame = ``header.frame_id`` (:data:`DEFAULT_ROS_FRAME` when empty), stamp = ``header.stamp``
    in seconds, seq = :func:`ros_seq`. Points with a non-finite coordinate are left out of
    :attr:`Cloud.points`; :attr:`Cloud.ros` keeps them for the answer.
    """
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError("too_large", f"a message of {len(data):,} bytes is over the limit of {MAX_MESSAGE_BYTES:,}")
    try:
        msg = typestore().deserialize_cdr(bytes(data), POINTCLOUD2)
    except Exception as exc:  # noqa: BLE001 - hostile bytes fail in many ways inside the deserialiser
        raise MessageError("cdr", f"not a CDR sensor_msgs/msg/PointCloud2: {type(exc).__name__}: {exc}") from None
    height, width, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    n = height * width
    if n == 0:
        raise MessageError("shape", f"the cloud has no points (height {height}, width {width})")
    if n > max_points:
        raise MessageError("too_large", f"{n:,} points is over the limit of {max_points:,} per cloud")
    fields = {f.name: f for f in msg.fields}
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise MessageError("fields", f"a PointCloud2 needs fields x, y and z; it lacks {', '.join(missing)} (it has {sorted(fields)})")
    order = ">" if msg.is_bigendian else "<"
    formats, offsets = [], []
    for axis in "xyz":
        f = fields[axis]
        if f.datatype not in COORDINATE_TYPES:
            known = POINTFIELD_TYPES.get(f.datatype)
            what = f"datatype {f.datatype} ({known[0]})" if known else f"unknown datatype {f.datatype}"
            raise MessageError("datatype", f"field {axis} has {what}; x, y and z must be FLOAT32 (7) or FLOAT64 (8)")
        kind, size = POINTFIELD_TYPES[f.datatype]
        if f.offset + size > step:
            raise MessageError("fields", f"field {axis} at offset {f.offset} ({size} bytes) does not fit in point_step {step}")
        formats.append(order + kind)
        offsets.append(int(f.offset))
    if row_step < width * step:
        raise MessageError("shape", f"row_step {row_step} is less than width x point_step = {width} x {step}")
    need = (height - 1) * row_step + width * step
    raw = msg.data
    if len(raw) < need:
        raise MessageError("truncated", f"data has {len(raw):,} bytes; height {height} x width {width} x point_step {step} (row_step {row_step}) needs {need:,}")
    itemsize = max(o + np.dtype(f).itemsize for o, f in zip(offsets, formats, strict=True))
    dt = np.dtype({"names": ["x", "y", "z"], "formats": formats, "offsets": offsets, "itemsize": itemsize})
    buffer = np.asarray(raw, np.uint8)
    grid = np.ndarray((height, width), dtype=dt, buffer=buffer, strides=(row_step, step))
    xyz = np.empty((n, 3), np.float32)
    for i, axis in enumerate("xyz"):
        xyz[:, i] = grid[axis].reshape(-1)
    keep = np.isfinite(xyz).all(axis=1)
    if not keep.any():
        raise MessageError("nan", f"every one of the {n:,} points has a NaN or infinite coordinate")
    stamp = msg.header.stamp
    frame = msg.header.frame_id or DEFAULT_ROS_FRAME
    if len(frame) > 256:
        raise MessageError("schema", "frame_id must have at most 256 characters")
    points = xyz if keep.all() else xyz[keep]
    attributes = {name: values if keep.all() else values[keep] for name, values in _pointcloud2_attributes(fields, buffer, order, height, width, row_step, step).items()}
    return Cloud(frame, ros_seq(stamp.sec, stamp.nanosec, data), stamp.sec + stamp.nanosec * 1e-9, points,
                 ros=RosSource(msg.header, height, width, xyz, keep), fields=attributes)


def _pointcloud2_attributes(fields: dict, raw: np.ndarray, order: str, height: int, width: int, row_step: int, step: int) -> dict[str, np.ndarray]:
    """The per-point attributes of a PointCloud2's fields, under ``PointCloud.fields``' names:
    each field of :func:`stacklsh.attributes.fields_read`'s names (``intensity``, ``red``,
    ...) of one value a point and a known datatype, and a packed ``rgb`` or ``rgba`` (as PCL
    packs it, 0x00RRGGBB in the bits of a FLOAT32 or UINT32) as ``red``, ``green``,
    ``blue``. Fields that do not fit in ``point_step`` are left out."""
    def column(f):
        kind, size = POINTFIELD_TYPES.get(f.datatype, (None, 0))
        if kind is None or int(f.count) != 1 or f.offset + size > step:
            return None
        dt = np.dtype({"names": ["v"], "formats": [order + kind], "offsets": [int(f.offset)], "itemsize": step})
        return np.ndarray((height, width), dtype=dt, buffer=raw, strides=(row_step, step))["v"].reshape(-1).copy()

    out = {}
    packed = fields.get("rgb") or fields.get("rgba")
    if packed is not None and packed.datatype in (6, 7):
        bits = column(packed)
        if bits is not None:
            bits = bits.astype(np.float32).view(np.uint32) if bits.dtype.kind == "f" else bits.astype(np.uint32)
            for name, shift in (("red", 16), ("green", 8), ("blue", 0)):
                out[name] = ((bits >> shift) & 0xFF).astype(np.uint8)
    for name in fields_read(tuple(ATTRIBUTES)):
        values = column(fields[name]) if name in fields else None
        if values is not None:
            out[name] = values
    return out


def encode_pointcloud2(header, xyz, *, height: int = 1, width: int | None = None, labels=None, little_endian: bool = True) -> bytes:
    """A CDR PointCloud2 of x, y, z float32 (and a uint8 ``label`` when given), point_step 16."""
    ts = typestore()
    PointCloud2, PointField = ts.types[POINTCLOUD2], ts.types["sensor_msgs/msg/PointField"]
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    width = len(xyz) // height if width is None else width
    order = "<" if little_endian else ">"
    names, formats, offsets = ["x", "y", "z"], [order + "f4"] * 3, [0, 4, 8]
    fields = [PointField(name=a, offset=o, datatype=7, count=1) for a, o in zip("xyz", offsets, strict=True)]
    if labels is not None:
        names.append("label"), formats.append("u1"), offsets.append(12)
        fields.append(PointField(name="label", offset=12, datatype=2, count=1))
    rows = np.zeros(len(xyz), np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 16}))
    for i, a in enumerate("xyz"):
        rows[a] = xyz[:, i]
    if labels is not None:
        rows["label"] = np.asarray(labels, np.uint8)
    msg = PointCloud2(
        header=header, height=height, width=width, fields=fields, is_bigendian=not little_endian, point_step=16,
        row_step=16 * width, data=rows.view(np.uint8).reshape(-1), is_dense=bool(np.isfinite(xyz).all()),
    )
    return bytes(ts.serialize_cdr(msg, POINTCLOUD2, little_endian=little_endian))


def ros_header(frame: str, stamp: float):
    """A std_msgs/msg/Header of ``frame`` at ``stamp`` seconds."""
    ts = typestore()
    sec = int(stamp)
    return ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9)) % 1_000_000_000), frame_id=frame)


def encode_pointcloud2_labels(cloud: Cloud, labels) -> bytes:
    """The labels of a scan as a PointCloud2 (x, y, z float32, label uint8): for a PointCloud2
    scan, every one of its points in its order and shape (255 where it had NaN), with its
    header; for a msgpack scan, its points with a header of its frame and stamp."""
    labels = np.asarray(labels, np.uint8)
    if cloud.ros is not None:
        r = cloud.ros
        return encode_pointcloud2(r.header, r.xyz, height=r.height, width=r.width, labels=labels)
    return encode_pointcloud2(ros_header(cloud.frame, cloud.stamp), cloud.points, labels=labels)
