"""The model in parts, as a fleet holds it: one *encoding*, one *shard* of code learners per
learner process, one *context* part; their checks, and the assembly of a labelling
:class:`~stacklsh.stacked.StackedLSH` from them (the method without scikit-learn's bases: a
fleet's processes never import scikit-learn).

- The encoding (:class:`~stacklsh.encoding.Encoding`, a model's
  :meth:`StackedLSH.encoding <stacklsh.stacked.StackedLSH.encoding>`) fixes how a cloud
  becomes codes. It never changes once a fleet has one (codes must not move); its ``id`` tags
  every other part.
- A shard part is the state of :class:`~stacklsh.online.CodeLearners` (shard i of n); a
  context part that of a :class:`~stacklsh.online.ContextLearner`. Both learn by the one
  online method of :mod:`stacklsh.online`, the one ``partial_fit`` uses.

A part is a plain map of numbers and arrays (see :func:`pack_part`; an encoding's is its
``to_doc()``): it travels as msgpack and is checked before it is used (an encoding by
:func:`check_encoding`, the others against their encoding), since the bus may carry anything.
Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

from stacklsh.codec import pack, unpack
from stacklsh.encoding import Encoding, check_finite_fields, part_field
from stacklsh.online import REPLAY_FIELDS, CodeLearners, ContextLearner, RowsRefused
from stacklsh.replay import REPLAY_ROWS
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


# -- the encoding ---------------------------------------------------------------------------
def new_encoding(params: dict, point_features: np.ndarray, n_classes: int) -> Encoding:
    """A fresh encoding for estimator ``params``, scaled from a first cloud's features."""
    model = estimator_for(params)
    model.classes_ = np.arange(n_classes)
    return model.init_encoding(point_features).encoding()


def estimator_for(params: dict) -> StackedLSH:
    """A fresh model of estimator ``params`` that a fleet can learn (stacked linear SVMs), checked."""
    try:
        model = StackedLSH(**StackedLSH.params_from_doc(params))
        model.validate_params()
    except (TypeError, ValueError) as exc:
        raise SnapshotError(f"encoding: bad estimator parameters: {exc}") from None
    if model.local != "svm" or not model.stacked:
        raise SnapshotError("a fleet learns stacked linear SVMs (local='svm', stacked=True) only")
    if model.attributes:
        # a scan or labelled cloud on the bus is x y z (and labels): no per-point attributes
        raise SnapshotError(f"a fleet learns and labels clouds of x y z alone, and this model learned from the per-point attributes "
                            f"{', '.join(model.attributes)}: label files with it (stacklsh classify), or train one with --attributes none")
    if model._auto():
        # a fleet fixes its encoding from one cloud's features, before it learns any label
        raise SnapshotError("a fleet's bits and hamming_radius are ints: 'auto' is chosen by a batch fit (the encoding of the model it fits records the ints chosen)")
    if isinstance(model.scale, str):
        raise SnapshotError("a fleet's scale is a number: 'auto' is measured by a batch fit (the encoding of the model it fits records the scale chosen)")
    return model


def check_encoding(doc: dict) -> Encoding:
    """The encoding of ``doc`` if it is a consistent encoding part
    (:meth:`Encoding.from_doc <stacklsh.encoding.Encoding.from_doc>`) of an estimator a fleet
    learns (:func:`estimator_for`), else :class:`SnapshotError`."""
    if doc.get("part") != "encoding":
        raise SnapshotError("not an encoding part")
    estimator_for(part_field(doc, "params", dict))  # first: the parameters say what the arrays must be
    return Encoding.from_doc(doc)


def model_from_encoding(encoding: Encoding) -> StackedLSH:
    """A fleet model that computes the features and codes of a checked ``encoding``."""
    estimator_for(encoding.params)  # a fleet's kind of estimator, or SnapshotError
    return StackedLSH.from_encoding(encoding)


# -- shards ---------------------------------------------------------------------------------
def shard_learners(encoding: Encoding, doc: dict) -> CodeLearners:
    """Code learners resumed from shard part ``doc``, checked against ``encoding``."""
    check_shard(encoding, doc)
    if "sgd_coef" in doc:
        part_field(doc, "sgd_coef", "array", doc["coef"].shape)
        part_field(doc, "sgd_intercept", "array", doc["intercept"].shape)
    if "replay_seen" in doc:
        check_replay(encoding, doc)
    learners = CodeLearners.from_part(encoding, doc)
    if len(learners.replay):
        try:  # the sample's rows, as the learners check any rows they learn
            learners.check(*learners.replay.held())
        except RowsRefused as exc:
            raise SnapshotError(f"shard part: its replay sample: {exc}", exc.reason) from None
    return learners


def check_replay(encoding: Encoding, doc: dict) -> None:
    """:class:`SnapshotError` unless the replay sample of shard part ``doc`` has counts, and
    arrays of the shapes they hold for ``encoding`` (its rows are checked by the learners
    :func:`shard_learners` makes of it)."""
    seen, draws = part_field(doc, "replay_seen", int), part_field(doc, "replay_draws", int)
    held = min(seen, REPLAY_ROWS) if seen >= 0 else -1
    if held < 0 or draws < 0:
        raise SnapshotError("shard part: negative replay counts")
    for key, shape in zip(REPLAY_FIELDS, [(held,), (held, encoding.n_point_features), (held,), (held,)], strict=True):
        part_field(doc, key, "array", shape)


def check_shard(encoding: Encoding, doc: dict) -> dict:
    """``doc`` if it is a shard part consistent with ``encoding``, else :class:`SnapshotError`."""
    if doc.get("part") != "shard":
        raise SnapshotError("not a shard part")
    if part_field(doc, "encoding", int) != encoding.id:
        raise SnapshotError("shard part built on another encoding")
    shards = part_field(doc, "shards", int)
    shard = part_field(doc, "shard", int)
    if not 0 <= shard < shards <= 4096:
        raise SnapshotError(f"shard part: shard {shard} of {shards}")
    for k in ("version", "points_learned"):
        part_field(doc, k, int)
    if "rows_replayed" in doc and (part_field(doc, "rows_replayed", int) < 0):
        raise SnapshotError("shard part: negative counts")
    params = encoding.params
    n_learners = (len(range(shard, 1 << params["bits"], shards)) + 1) * (params["folds"] + 1)
    c, d = encoding.n_classes, encoding.n_point_features
    part_field(doc, "coef", "array", (n_learners, c, d))
    part_field(doc, "intercept", "array", (n_learners, c))
    part_field(doc, "n_seen", "array", (n_learners,))
    check_finite_fields(doc, "coef", "intercept")
    if doc["points_learned"] < 0 or doc["version"] < 0 or (doc["n_seen"] < 0).any():
        raise SnapshotError("shard part: negative counts")
    return doc


# -- the context (the final classifier) -----------------------------------------------------
def context_learner(encoding: Encoding, doc: dict) -> ContextLearner:
    """A context learner resumed from context part ``doc``, checked against ``encoding``."""
    return ContextLearner.from_part(encoding, check_context(encoding, doc))


def check_context(encoding: Encoding, doc: dict) -> dict:
    if doc.get("part") != "context":
        raise SnapshotError("not a context part")
    if part_field(doc, "encoding", int) != encoding.id:
        raise SnapshotError("context part built on another encoding")
    for k in ("version", "rows_learned", "steps"):
        part_field(doc, k, int)
    moments = part_field(doc, "moments", "array")
    if moments.ndim != 2 or moments.shape[0] != 3:
        raise SnapshotError("context part: moments must be 3 x k")
    k, c = moments.shape[1], encoding.n_classes
    part_field(doc, "coef", "array", (c, k))
    part_field(doc, "intercept", "array", (c,))
    check_finite_fields(doc, "moments", "coef", "intercept")
    if "class_rows" in doc and (part_field(doc, "class_rows", "array", (c,)).dtype.kind not in "iu" or (doc["class_rows"] < 0).any()):
        raise SnapshotError("context part: class_rows must be counts, one a class")
    if doc["rows_learned"] < 0 or doc["version"] < 0:
        raise SnapshotError("context part: negative counts")
    return doc


# -- assembly -------------------------------------------------------------------------------
def assemble(encoding: Encoding, shards: dict, context: dict | None = None):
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
    version = int(encoding.version) + sum(int(p["version"]) for p in shards.values())
    if context is not None:
        version += int(context["version"])
    return model, version
