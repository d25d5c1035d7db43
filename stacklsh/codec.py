"""The one codec of the project: numeric arrays and the msgpack documents that carry them.

Model snapshots, model parts, learner state files and bus messages all travel as msgpack
maps; anything read may be hostile, so decoding builds arrays only from the dtypes of
:data:`ALLOWED_DTYPES`, checks every array's byte count against its shape, bounds the size
of what it unpacks, and never unpickles.

An array is the map ``{"dtype": "<f4", "shape": [n, 3], "data": <bytes>}`` (little endian).
A document names its arrays where they are (a bus message's ``"points"``) or tags them as
``{"__array__": <array map>}``: :func:`pack` writes every ndarray so and :func:`unpack`
decodes every tagged map back, at any depth.

Every fault is a :class:`CodecError` whose ``reason`` names its kind, the label under which
the workers count a rejection.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

#: dtypes an encoded array may carry
ALLOWED_DTYPES = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8", "|b1"})
#: the most dimensions an array may have
MAX_NDIM = 8
#: the largest array a document may hold
MAX_ARRAY_BYTES = 1 << 31
#: the largest document :func:`unpack` reads unless told less
MAX_DOCUMENT_BYTES = 1 << 32
#: the key of a tagged array
ARRAY_TAG = "__array__"


class CodecError(ValueError):
    """Bytes or a map that do not decode; ``reason`` labels the kind of fault.

    Reasons: ``"too_large"``, ``"not_msgpack"``, ``"schema"``, ``"dtype"``, ``"shape"``,
    and ``"malformed"`` for the rest.
    """

    def __init__(self, message: str, reason: str = "malformed"):
        super().__init__(message)
        self.reason = reason


def encode_array(a, copy: bool = True) -> dict:
    """The msgpack map of an array.

    ``copy=False``: "data" is a memoryview of the array's memory (msgpack packs it as bin),
    not a bytes copy: for a map packed at once, while the array is alive and unchanged.

    Examples
    --------
    >>> encode_array(np.arange(3, dtype=np.uint8))
    {'dtype': '|u1', 'shape': [3], 'data': b'\\x00\\x01\\x02'}
    """
    a = np.asarray(a)
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    flat = np.ascontiguousarray(a).reshape(-1)  # not of ``a``: ascontiguousarray makes a 0-d array 1-d
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": flat.tobytes() if copy else memoryview(flat).cast("B")}


def decode_array(m, name: str = "array", *, kind: str | None = None, ndim: int | None = None, copy: bool = True) -> np.ndarray:
    """An array from its map, checked; :class:`CodecError` if malformed.

    ``kind``: the numpy kinds allowed (``"f"``, ``"u"``, ``"iu"``...) among
    :data:`ALLOWED_DTYPES`; ``ndim``: the exact number of dimensions. ``copy=False``
    returns a read-only view of ``m["data"]``.

    Examples
    --------
    >>> decode_array(encode_array(np.eye(2, dtype=np.float32))).tolist()
    [[1.0, 0.0], [0.0, 1.0]]
    >>> decode_array(encode_array(np.arange(2)), "labels", kind="u")
    Traceback (most recent call last):
    ...
    stacklsh.codec.CodecError: labels: dtype '<i8' is not allowed (kinds 'u')
    """
    if not isinstance(m, dict) or m.keys() != {"dtype", "shape", "data"}:
        raise CodecError(f"{name}: expected a map with exactly dtype, shape and data", "schema")
    dtype, shape, data = m["dtype"], m["shape"], m["data"]
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES or (kind is not None and np.dtype(dtype).kind not in kind):
        kinds = f" (kinds {kind!r})" if kind is not None else ""
        raise CodecError(f"{name}: dtype {dtype!r} is not allowed{kinds}", "dtype")
    if (
        not isinstance(shape, list)
        or (len(shape) != ndim if ndim is not None else len(shape) > MAX_NDIM)
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        dims = f"{ndim}" if ndim is not None else f"at most {MAX_NDIM}"
        raise CodecError(f"{name}: shape {shape!r} is not {dims} non-negative integers", "shape")
    if not isinstance(data, bytes):
        raise CodecError(f"{name}: data must be bytes, got {type(data).__name__}", "schema")
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if expected > MAX_ARRAY_BYTES:
        raise CodecError(f"{name}: shape {shape} of {dtype} is over the {MAX_ARRAY_BYTES:,} byte limit", "too_large")
    if expected != len(data):
        raise CodecError(f"{name}: {len(data):,} bytes do not make shape {shape} of {dtype}", "shape")
    try:
        a = np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as exc:  # an empty array of a shape numpy cannot make, e.g. 2**63 x 0
        raise CodecError(f"{name}: shape {shape} cannot be made: {exc}", "shape") from None
    return a.copy() if copy else a


def _tagged(v):
    """msgpack's hook for what it cannot pack itself: arrays tagged, numpy scalars as numbers."""
    if isinstance(v, np.ndarray):
        return {ARRAY_TAG: encode_array(v, copy=False)}  # packed at once, while ``v`` is alive
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"cannot pack {type(v).__name__}")


def pack(doc) -> bytes:
    """msgpack of a document: ndarrays (at any depth) as tagged array maps, numpy scalars as
    numbers, tuples as lists.

    Examples
    --------
    >>> unpack(pack({"n": np.int64(3), "a": np.arange(2.0)}))
    {'n': 3, 'a': array([0., 1.])}
    """
    return msgpack.packb(doc, use_bin_type=True, default=_tagged)


def unpack(data, max_bytes: int = MAX_DOCUMENT_BYTES, *, what: str = "document") -> dict:
    """The map that :func:`pack` packed, its tagged arrays decoded (writable copies).

    :class:`CodecError` for more than ``max_bytes`` bytes, bytes that are not msgpack, a
    document that is not a map, or a malformed array; ``what`` names the document in the
    messages.

    Examples
    --------
    >>> unpack(pack({"a": 1}), max_bytes=3)
    Traceback (most recent call last):
    ...
    stacklsh.codec.CodecError: document of 4 bytes is over the 3 byte limit
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"not a msgpack {what}: {type(data).__name__}, not bytes", "not_msgpack")
    if len(data) > max_bytes:
        raise CodecError(f"{what} of {len(data):,} bytes is over the {max_bytes:,} byte limit", "too_large")
    try:
        doc = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=min(max_bytes, MAX_ARRAY_BYTES))
    except Exception as exc:  # msgpack raises several unrelated types for broken input
        raise CodecError(f"not a msgpack {what}: {str(exc) or type(exc).__name__}", "not_msgpack") from None  # StackError (too deep) has no message
    if not isinstance(doc, dict):
        raise CodecError(f"expected a msgpack map, got {type(doc).__name__}", "schema")
    _decode_tagged(doc)
    return doc


def _decode_tagged(doc: dict) -> None:
    """Replace every tagged array map in ``doc`` by its array (iterative: hostile nesting
    cannot exhaust the stack)."""
    stack = [doc]
    while stack:
        node = stack.pop()
        for k, v in list(node.items() if isinstance(node, dict) else enumerate(node)):
            if isinstance(v, dict):
                if v.keys() == {ARRAY_TAG}:
                    node[k] = decode_array(v[ARRAY_TAG], str(k))
                else:
                    stack.append(v)
            elif isinstance(v, list):
                stack.append(v)
