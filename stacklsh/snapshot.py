"""Model snapshots as msgpack: plain maps of numbers, strings and typed arrays, never pickles.

Anything on the bus or on disk may be hostile, so decoding builds arrays only from a short
list of numeric dtypes, checks every array's byte count against its shape, and rejects an
unknown format or a newer version with a clear error.

An array travels as ``{"dtype": "<f4", "shape": [n, 3], "data": <bytes>}`` (little endian),
the same encoding as the bus messages.
"""

from __future__ import annotations

import msgpack
import numpy as np

from stacklsh.features import FEATURE_REVISIONS, check_revision

FORMAT = "stacklsh-model"
VERSION = 1

#: dtypes an encoded array may carry
ALLOWED_DTYPES = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8", "|b1"})
#: the largest array a snapshot may hold
MAX_ARRAY_BYTES = 1 << 31

_FITTED = (
    "classes_", "n_features_in_", "n_point_features_", "feature_mean_", "feature_scale_", "hyperplanes_",
    "masks_", "code_counts_", "slot_of_code_", "n_slots_", "points_learned_",
)
_STACKED = ("context_moments_", "context_mean_", "context_scale_", "final_coef_", "final_intercept_")


class SnapshotError(ValueError):
    """A snapshot that cannot be decoded: wrong format, version, or a malformed array."""


def encode_array(a: np.ndarray, *, copy: bool = True) -> dict:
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


def decode_array(m, name: str = "array") -> np.ndarray:
    """An array from its msgpack map, checked; :class:`SnapshotError` if malformed.

    Examples
    --------
    >>> decode_array(encode_array(np.eye(2, dtype=np.float32))).tolist()
    [[1.0, 0.0], [0.0, 1.0]]
    """
    if not isinstance(m, dict) or set(m) != {"dtype", "shape", "data"}:
        raise SnapshotError(f"{name}: expected a map with dtype, shape and data")
    dtype, shape, data = m["dtype"], m["shape"], m["data"]
    if dtype not in ALLOWED_DTYPES:
        raise SnapshotError(f"{name}: dtype {dtype!r} is not allowed")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape) or len(shape) > 8:
        raise SnapshotError(f"{name}: bad shape {shape!r}")
    if not isinstance(data, bytes):
        raise SnapshotError(f"{name}: data must be bytes")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if expected != len(data) or expected > MAX_ARRAY_BYTES:
        raise SnapshotError(f"{name}: {len(data)} bytes do not make shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _encode_value(v):
    if isinstance(v, np.ndarray):
        return {"__array__": encode_array(v)}
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return list(v)
    return v


def _decode_value(v, name):
    if isinstance(v, dict) and set(v) == {"__array__"}:
        return decode_array(v["__array__"], name)
    return v


def model_to_bytes(model) -> bytes:
    """Serialise a fitted :class:`~stacklsh.model.StackedLSHClassifier`."""
    from sklearn.utils.validation import check_is_fitted

    check_is_fitted(model)
    fitted = {k: _encode_value(getattr(model, k)) for k in _FITTED}
    if model.stacked:
        fitted.update({k: _encode_value(getattr(model, k)) for k in _STACKED})
    table = {k: _encode_value(v) for k, v in model.table_.state().items()}
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "feature_revision": FEATURE_REVISIONS[model.features],
        "params": {k: _encode_value(v) for k, v in model.get_params().items()},
        "fitted": fitted,
        "table": {"kind": model.table_.kind, "state": table},
    }
    return msgpack.packb(doc, use_bin_type=True)


def model_from_bytes(data: bytes):
    """A fitted model from :func:`model_to_bytes` output; :class:`SnapshotError` if invalid."""
    from stacklsh.model import StackedLSHClassifier

    try:
        doc = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=MAX_ARRAY_BYTES)
    except Exception as exc:  # msgpack raises several unrelated types
        raise SnapshotError(f"not a msgpack snapshot: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise SnapshotError(f"not a {FORMAT} snapshot")
    if not isinstance(doc.get("version"), int) or doc["version"] > VERSION:
        raise SnapshotError(f"snapshot version {doc.get('version')!r} is newer than this reader ({VERSION})")
    try:
        params = dict(doc["params"])
        if isinstance(params.get("context_radii"), list):
            params["context_radii"] = tuple(params["context_radii"])
        model = StackedLSHClassifier(**params)
        model.validate_params()
        try:
            check_revision(model.features, doc.get("feature_revision", 1))  # snapshots before revisions: 1
        except ValueError as exc:
            raise SnapshotError(str(exc)) from None
        keys = _FITTED + (_STACKED if model.stacked else ())
        for k in keys:
            setattr(model, k, _decode_value(doc["fitted"][k], k))
        if doc["table"]["kind"] != model.local:
            raise SnapshotError(f"table kind {doc['table']['kind']!r} does not match local={model.local!r}")
        state = {k: _decode_value(v, k) for k, v in doc["table"]["state"].items()}
        model.table_ = model._make_table().load_state(state)
    except SnapshotError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise SnapshotError(f"malformed snapshot: {exc!r}") from None
    return model
