"""The model in parts, as a fleet holds it: one *encoding*, one *shard* of code learners per
learner process, one *context* part; their checks, and the assembly of a labelling
:class:`~stacklsh.stacked.StackedLSH` from them (the method without scikit-learn's bases: a
fleet's processes never import scikit-learn).

- The encoding (:meth:`StackedLSH.encoding <stacklsh.stacked.StackedLSH.encoding>`) fixes
  how a cloud becomes codes. It never changes once a fleet has one (codes must not move); its
  ``id`` tags every other part.
- A shard part is the state of :class:`~stacklsh.online.CodeLearners` (shard i of n); a
  context part that of a :class:`~stacklsh.online.ContextLearner`. Both learn by the one
  online method of :mod:`stacklsh.online`, the one ``partial_fit`` uses.

A part is a plain map of numbers and arrays (see :func:`pack_part`): it travels as msgpack
and is checked against the encoding before it is used, since the bus may carry anything.
Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

from stacklsh.arrays import all_finite
from stacklsh.codec import pack, unpack
from stacklsh.featureset import check_revision
from stacklsh.online import CodeLearners, ContextLearner, encoding_id
from stacklsh.snapshot import SnapshotError
from stacklsh.stacked import StackedLSH


# -- the wire form --------------------------------------------------------------------------
def pack_part(doc: dict) -> bytes:
    """msgpack of a part: arrays as tagged ``{"dtype", "shape", "data"}`` maps (:func:`stacklsh.codec.pack`)."""
    return pack(doc)


def unpack_part(data: bytes) -> dict:
    """A part from :func:`pack_part` output; :class:`SnapshotError` if it is not one."""
    doc = unpack(data, what="part")
    if doc.get("part") not in ("encoding", "shard", "context"):
        raise SnapshotError("not a model part (no part: encoding | shard | context)")
    return doc


def _need(doc, key, kind=None, shape=None):
    if key not in doc:
        raise SnapshotError(f"{doc.get('part')} part: missing {key!r}")
    v = doc[key]
    if kind == "array":
        if not isinstance(v, np.ndarray) or (shape is not None and v.shape != tuple(shape)):
            got = v.shape if isinstance(v, np.ndarray) else type(v).__name__
            raise SnapshotError(f"{doc.get('part')} part: {key!r} must be an array of shape {shape}, got {got}")
    elif kind is not None and (not isinstance(v, kind) or isinstance(v, bool)):
        raise SnapshotError(f"{doc.get('part')} part: {key!r} must be {kind.__name__}")
    return v


def _finite(doc, *keys):
    for key in keys:
        if not all_finite(np.asarray(doc[key])):
            raise SnapshotError(f"{doc.get('part')} part: {key!r} holds NaN or infinite values", "nan")


# -- the encoding ---------------------------------------------------------------------------
def new_encoding(params: dict, point_features: np.ndarray, n_classes: int) -> dict:
    """A fresh encoding for estimator ``params``, scaled from a first cloud's features."""
    model = estimator_for(params)
    model.classes_ = np.arange(n_classes)
    return model.init_encoding(point_features).encoding()


def estimator_for(params: dict) -> StackedLSH:
    """A fresh model of estimator ``params`` that a fleet can learn (stacked linear SVMs), checked."""
    params = StackedLSH.params_from_doc(params)
    try:
        model = StackedLSH(**params)
        model.validate_params()
    except (TypeError, ValueError) as exc:
        raise SnapshotError(f"encoding: bad estimator parameters: {exc}") from None
    if model.local != "svm" or not model.stacked:
        raise SnapshotError("a fleet learns stacked linear SVMs (local='svm', stacked=True) only")
    if model._auto():
        # a fleet fixes its encoding from one cloud's features, before it learns any label
        raise SnapshotError("a fleet's bits and hamming_radius are ints: 'auto' is chosen by a batch fit (the encoding of the model it fits records the ints chosen)")
    return model


def check_encoding(doc: dict) -> dict:
    """``doc`` if it is a consistent encoding part, else :class:`SnapshotError`."""
    if doc.get("part") != "encoding":
        raise SnapshotError("not an encoding part")
    params = _need(doc, "params", dict)
    model = estimator_for(params)
    try:
        check_revision(model.features, doc.get("feature_revision", 1))  # encodings before revisions: 1
    except ValueError as exc:
        raise SnapshotError(f"encoding: {exc}") from None
    d = _need(doc, "n_point_features", int)
    _need(doc, "n_classes", int)
    _need(doc, "id", int)
    _need(doc, "version", int)
    _need(doc, "feature_mean", "array", (d,))
    _need(doc, "feature_scale", "array", (d,))
    _need(doc, "hyperplanes", "array", (model.bits, d))
    _need(doc, "masks", "array")
    if not 2 <= doc["n_classes"] <= 255 or d <= 0:
        raise SnapshotError("encoding: n_classes must be 2..255 and n_point_features positive")
    _finite(doc, "feature_mean", "feature_scale", "hyperplanes")
    if not (doc["feature_scale"] > 0).all():
        raise SnapshotError("encoding: feature_scale must be positive")
    if encoding_id(doc) != doc["id"]:
        raise SnapshotError("encoding: id does not match its content")
    return doc


def model_from_encoding(encoding: dict) -> StackedLSH:
    """A fleet model that computes the features and codes of a checked ``encoding``."""
    estimator_for(encoding["params"])  # a fleet's kind of estimator, or SnapshotError
    return StackedLSH.from_encoding(encoding)


# -- shards ---------------------------------------------------------------------------------
def shard_learners(encoding: dict, doc: dict) -> CodeLearners:
    """Code learners resumed from shard part ``doc``, checked against ``encoding``."""
    check_shard(encoding, doc)
    if "sgd_coef" in doc:
        _need(doc, "sgd_coef", "array", doc["coef"].shape)
        _need(doc, "sgd_intercept", "array", doc["intercept"].shape)
    return CodeLearners.from_part(encoding, doc)


def check_shard(encoding: dict, doc: dict) -> dict:
    """``doc`` if it is a shard part consistent with ``encoding``, else :class:`SnapshotError`."""
    if doc.get("part") != "shard":
        raise SnapshotError("not a shard part")
    if _need(doc, "encoding", int) != encoding["id"]:
        raise SnapshotError("shard part built on another encoding")
    shards = _need(doc, "shards", int)
    shard = _need(doc, "shard", int)
    if not 0 <= shard < shards <= 4096:
        raise SnapshotError(f"shard part: shard {shard} of {shards}")
    for k in ("version", "points_learned"):
        _need(doc, k, int)
    params = encoding["params"]
    n_learners = (len(range(shard, 1 << params["bits"], shards)) + 1) * (params["folds"] + 1)
    c, d = encoding["n_classes"], encoding["n_point_features"]
    _need(doc, "coef", "array", (n_learners, c, d))
    _need(doc, "intercept", "array", (n_learners, c))
    _need(doc, "n_seen", "array", (n_learners,))
    _finite(doc, "coef", "intercept")
    if doc["points_learned"] < 0 or doc["version"] < 0 or (doc["n_seen"] < 0).any():
        raise SnapshotError("shard part: negative counts")
    return doc


# -- the context (the final classifier) -----------------------------------------------------
def context_learner(encoding: dict, doc: dict) -> ContextLearner:
    """A context learner resumed from context part ``doc``, checked against ``encoding``."""
    return ContextLearner.from_part(encoding, check_context(encoding, doc))


def check_context(encoding: dict, doc: dict) -> dict:
    if doc.get("part") != "context":
        raise SnapshotError("not a context part")
    if _need(doc, "encoding", int) != encoding["id"]:
        raise SnapshotError("context part built on another encoding")
    for k in ("version", "rows_learned", "steps"):
        _need(doc, k, int)
    moments = _need(doc, "moments", "array")
    if moments.ndim != 2 or moments.shape[0] != 3:
        raise SnapshotError("context part: moments must be 3 x k")
    k, c = moments.shape[1], encoding["n_classes"]
    _need(doc, "coef", "array", (c, k))
    _need(doc, "intercept", "array", (c,))
    _finite(doc, "moments", "coef", "intercept")
    if doc["rows_learned"] < 0 or doc["version"] < 0:
        raise SnapshotError("context part: negative counts")
    return doc


# -- assembly -------------------------------------------------------------------------------
def assemble(encoding: dict, shards: dict, context: dict | None = None):
    """A model that labels clouds, from an encoding, checked shard parts ``{i: part}`` and an
    optional context part; ``None`` until shard 0 (the global learner) is there. Without a
    context part the model labels by its local learners alone.

    Returns ``(model, version)``; the version is the sum of the parts' versions, so every
    process that holds the same parts calls its model by the same number.
    """
    if 0 not in shards:
        return None, 0
    n = shards[0]["shards"]
    shards = {i: p for i, p in shards.items() if p["shards"] == n}
    model = model_from_encoding(encoding).serve_parts(shards, context)
    version = int(encoding["version"]) + sum(int(p["version"]) for p in shards.values())
    if context is not None:
        version += int(context["version"])
    return model, version
