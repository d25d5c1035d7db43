"""Clouds from HTTP bodies: msgpack, JSON, raw float32, or a LAS/LAZ, PLY or PCD file (kept
to answer with itself), read within the size limit."""

from __future__ import annotations

import asyncio
import base64
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect, Request

from service.schemas import LAS, LAZ, MSGPACK, PCD, PLY
from service.settings import GatewaySettings
from stacklsh.classes import OAKLAND_TABLE
from stacklsh.codec import encode_array
from stacklsh.io import (
    CloudFormatError,
    TooManyPoints,
    centred_float32,
    las_bytes_with_classes,
    pcd_bytes,
    ply_bytes,
    read_las_bytes,
    read_pcd_bytes,
    read_ply_bytes,
)
from worker.messages import Cloud, MessageError, decode_cloud

#: the file bodies ``POST /v1/classify`` answers in kind
FILE_TYPES = (LAS, LAZ, PLY, PCD)
#: the content types of a cloud (``_decode``), beside the files of FILE_TYPES
CLOUD_TYPES = (MSGPACK, "application/x-msgpack", "application/json", "application/octet-stream")


def cloud_from_json(doc) -> dict:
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
            arr = np.asarray(doc[name], dtype=np.float64) if name == "points" else np.asarray(doc[name])
        except (TypeError, ValueError, OverflowError):
            raise MessageError("schema", f"{name} must be a list of numbers") from None
        if name == "labels" and arr.size and arr.dtype.kind not in "iu":  # floats would be truncated, 2**70 is an object
            raise MessageError("schema", "labels must be a list of integers (class indices, 255: not labelled)")
        if name == "points" and (arr.ndim != 2 or arr.shape[1:] != (3,)):
            raise MessageError("shape", f"points must be a list of [x, y, z], got shape {list(arr.shape)}")
        if name == "labels" and (arr.ndim != 1 or (arr.size and (arr.min() < 0 or arr.max() > 255))):
            raise MessageError("shape", "labels must be a list of integers in 0..255")
        with np.errstate(over="ignore"):  # a coordinate float32 cannot hold becomes inf, refused as such by decode_cloud
            out[name] = encode_array(arr.astype(dtype))
    return out


def _fits_msgpack(cloud: Cloud) -> Cloud:
    """A JSON cloud whose frame and seq msgpack can carry (the bus and the answers need them)."""
    if not -(1 << 63) <= cloud.seq < 1 << 64:
        raise MessageError("schema", "seq must fit in 64 bits")
    try:
        cloud.frame.encode("utf-8")
    except UnicodeEncodeError:
        raise MessageError("schema", "frame must be valid Unicode (no lone surrogates)") from None
    return cloud


async def read_body(request: Request, limit: int, timeout_s: float = math.inf) -> bytes:
    """The body, refused (``too_large``) from its Content-Length or once past ``limit``
    bytes, and (``body_timeout``) when it has not all come within ``timeout_s``."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise MessageError("too_large", f"body of {int(declared):,} bytes is over the {limit:,} byte limit")
    body = bytearray()
    try:
        async with asyncio.timeout(timeout_s if math.isfinite(timeout_s) else None):
            async for chunk in request.stream():
                body += chunk
                if len(body) > limit:
                    raise MessageError("too_large", f"body is over the {limit:,} byte limit")
    except TimeoutError:
        raise MessageError("body_timeout", f"the body did not all come within {timeout_s:g} s ({len(body):,} bytes came)") from None
    except ClientDisconnect:
        raise MessageError("disconnected", f"the client went away after {len(body):,} bytes of its body") from None
    return bytes(body)


@dataclass(frozen=True)
class FileBody:
    """A LAS/LAZ, PLY or PCD body, kept to answer with the same kind of file, its points labelled."""

    media_type: str
    cloud: Any  # the PointCloud read: float64 points as in the file, and a PLY's or PCD's rows without a return (PointCloud.rows)
    las: Any = None  # the laspy.LasData of a LAS/LAZ body

    def answer(self, labels: np.ndarray, table=None) -> tuple[bytes, str, str | None]:
        """``(file, media type, note)``: a LAS/LAZ body with its classification set to the
        codes ``table`` (the model's class table; default Oakland's) writes for ``labels``
        (the rest of the file kept; the note says when the point format had to change to
        hold a code), a PLY or PCD body as :func:`stacklsh.io.ply_bytes` or
        :func:`stacklsh.io.pcd_bytes` writes its points and labels."""
        if self.las is None:
            # its rows without a return in their places, label 255
            points, labels = self.cloud.on_file_rows(self.cloud.points, np.nan), self.cloud.on_file_rows(np.asarray(labels), 255)
            if self.media_type == PCD:
                return pcd_bytes(points, labels), PCD, None
            return ply_bytes(points, labels), PLY, None
        before = self.las.point_format.id
        data, moved_to = las_bytes_with_classes(self.las, labels, table=table)
        note = None
        if moved_to is not None:
            t = OAKLAND_TABLE if table is None else table
            wide = ", ".join(f"{t.names[i]} ({t.writes[i]})" for i in np.unique(labels) if i < len(t) and t.writes[i] > 31)
            note = (f"point format {before} holds classes 0-31 only: the file was moved to point format {moved_to} "
                    f"(LAS 1.4) to hold the codes of {wide}")
        return data, LAZ if self.las.header.are_points_compressed else LAS, note


def read_file_body(body: bytes, kind: str, settings: GatewaySettings, frame: str, seq: int) -> tuple[Cloud, FileBody]:
    """The cloud of a LAS/LAZ, PLY or PCD body (blocking: run it in a thread) and the file to answer with."""
    try:
        if kind == PLY:
            cloud, las = read_ply_bytes(body, "body.ply", max_points=settings.max_points), None
        elif kind == PCD:
            cloud, las = read_pcd_bytes(body, "body.pcd", max_points=settings.max_points), None
        else:
            cloud, las = read_las_bytes(body, "body.laz" if kind == LAZ else "body.las", max_points=settings.max_points)
    except TooManyPoints as exc:
        raise MessageError("too_large", f"{exc.count:,} points is over the limit of {exc.limit:,} per cloud") from None
    except CloudFormatError as exc:
        raise MessageError("bad_file", str(exc)) from None
    points, _centre = centred_float32(cloud)  # float32 without losing georeferenced digits; on the lattice (8 m), labels do not depend on it
    return Cloud(frame, seq, 0.0, points), FileBody(kind, cloud, las)


async def read_cloud(
    request: Request, settings: GatewaySettings, *, require_labels: bool, frame: str = "http", seq: int = 0, files: bool = False,
) -> tuple[Cloud, FileBody | None]:
    """The checked cloud of a request, and with ``files`` the LAS/LAZ, PLY or PCD file it came in
    (None for the other bodies); ``frame`` and ``seq`` name a raw float32 or file body."""
    kind = request.headers.get("content-type", MSGPACK).split(";")[0].strip().lower()
    if kind not in CLOUD_TYPES and not (files and kind in FILE_TYPES):  # refused from the headers: no body read for nothing
        listed = f"{MSGPACK}, application/json, application/octet-stream, {LAS}, {LAZ}, {PLY} or {PCD}" if files else f"{MSGPACK}, application/json or application/octet-stream"
        raise MessageError("content_type", f"unsupported content type {kind!r}: use {listed}")
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
    if files and kind in FILE_TYPES:
        return await run_in_threadpool(read_file_body, body, kind, settings, frame, seq)
    return _decode(body, kind, settings, require_labels=require_labels, frame=frame, seq=seq, files=files), None


def _decode(body: bytes, kind: str, settings: GatewaySettings, *, require_labels: bool, frame: str, seq: int, files: bool) -> Cloud:
    if kind in (MSGPACK, "application/x-msgpack"):
        return decode_cloud(body, require_labels=require_labels, max_points=settings.max_points)
    if kind == "application/json":
        try:
            doc = json.loads(body)
        except ValueError as exc:
            raise MessageError("not_json", f"not JSON: {exc}") from None
        except RecursionError:  # the parser's stack, not ours: arrays or objects nested thousands deep
            raise MessageError("too_deep", "not a cloud: the JSON nests too deeply (a cloud nests three levels)") from None
        return _fits_msgpack(decode_cloud(cloud_from_json(doc), require_labels=require_labels, max_points=settings.max_points))
    if kind == "application/octet-stream":
        if require_labels:
            raise MessageError("schema", "raw float32 bodies carry no labels: train with msgpack or JSON")
        if len(body) % 12:
            raise MessageError("shape", f"a raw body is float32 N x 3: {len(body)} bytes is not a multiple of 12")
        doc = {"frame": frame, "seq": seq, "points": {"dtype": "<f4", "shape": [len(body) // 12, 3], "data": body}}
        return decode_cloud(doc, max_points=settings.max_points)
    raise AssertionError(f"read_cloud refuses content type {kind!r} before its body is read")
