"""Clouds from HTTP bodies: msgpack, JSON or raw float32, read within the size limit."""

from __future__ import annotations

import base64
import json

import numpy as np
from starlette.requests import Request

from service.schemas import MSGPACK
from service.settings import GatewaySettings
from stacklsh.codec import encode_array
from worker.messages import Cloud, MessageError, decode_cloud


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
            arr = np.asarray(doc[name], dtype=np.float64 if name == "points" else np.int64)
        except (TypeError, ValueError, OverflowError):
            raise MessageError("schema", f"{name} must be a list of numbers") from None
        if name == "points" and (arr.ndim != 2 or arr.shape[1:] != (3,)):
            raise MessageError("shape", f"points must be a list of [x, y, z], got shape {list(arr.shape)}")
        if name == "labels" and (arr.ndim != 1 or (arr.size and (arr.min() < 0 or arr.max() > 255))):
            raise MessageError("shape", "labels must be a list of integers in 0..255")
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


async def read_body(request: Request, limit: int) -> bytes:
    """The body, refused (``too_large``) from its Content-Length or once past ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise MessageError("too_large", f"body of {int(declared):,} bytes is over the {limit:,} byte limit")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise MessageError("too_large", f"body is over the {limit:,} byte limit")
    return bytes(body)


async def read_cloud(request: Request, settings: GatewaySettings, *, require_labels: bool, frame: str = "http", seq: int = 0) -> Cloud:
    """The checked cloud of a request; ``frame`` and ``seq`` name a raw float32 body."""
    body = await read_body(request, settings.max_body_bytes)
    kind = request.headers.get("content-type", MSGPACK).split(";")[0].strip().lower()
    if kind in (MSGPACK, "application/x-msgpack"):
        return decode_cloud(body, require_labels=require_labels, max_points=settings.max_points)
    if kind == "application/json":
        try:
            doc = json.loads(body)
        except ValueError as exc:
            raise MessageError("not_json", f"not JSON: {exc}") from None
        return _fits_msgpack(decode_cloud(cloud_from_json(doc), require_labels=require_labels, max_points=settings.max_points))
    if kind == "application/octet-stream":
        if require_labels:
            raise MessageError("schema", "raw float32 bodies carry no labels: train with msgpack or JSON")
        if len(body) % 12:
            raise MessageError("shape", f"a raw body is float32 N x 3: {len(body)} bytes is not a multiple of 12")
        doc = {"frame": frame, "seq": seq, "points": {"dtype": "<f4", "shape": [len(body) // 12, 3], "data": body}}
        return decode_cloud(doc, max_points=settings.max_points)
    raise MessageError("content_type", f"unsupported content type {kind!r}: use {MSGPACK}, application/json or application/octet-stream")
