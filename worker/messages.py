"""The bus's messages: msgpack maps with typed arrays, checked on the way in.

Everything that arrives may be hostile or broken, so :func:`decode_cloud` and friends accept
only the fields of the contract, only numeric dtypes whose byte count matches the shape,
finite coordinates and a bounded size; anything else raises :class:`MessageError`, whose
``reason`` is the label the rejection is counted under.

A cloud: ``{"frame": str, "seq": int, "stamp": float, "points": f32 N x 3, "labels": u1 N}``
(labels only when training; 255 = geometry only). Labels: ``{"frame", "seq", "labels": u1 N,
"model_version": int, "latency_ms": float}`` and optionally ``"proba"`` (f16 N x C).
An array: ``{"dtype": "<f4", "shape": [N, 3], "data": <bytes>}``. Arrays, dtypes and size
limits are those of :mod:`stacklsh.codec`; its errors reach callers as :class:`MessageError`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from stacklsh import codec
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


def encode_cloud(frame: str, seq: int, points, labels=None, stamp: float = 0.0) -> bytes:
    doc = {"frame": frame, "seq": int(seq), "stamp": float(stamp), "points": encode_array(np.asarray(points, np.float32))}
    if labels is not None:
        doc["labels"] = encode_array(np.asarray(labels, np.uint8))
    return pack(doc)


def encode_labels(frame: str, seq: int, labels, model_version: int, latency_ms: float, proba=None) -> bytes:
    doc = {
        "frame": frame, "seq": int(seq), "labels": encode_array(np.asarray(labels, np.uint8)),
        "model_version": int(model_version), "latency_ms": float(latency_ms),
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
