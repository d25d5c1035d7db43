"""The model in parts, as a fleet holds it: one *encoding*, one *shard* per code learner, one
*context* part; and the assembly of a :class:`~stacklsh.model.StackedLSHClassifier` from them.

- The encoding fixes how a cloud becomes codes: the estimator's parameters, the feature
  scaling, the hyperplanes and the Hamming ball. It never changes once a fleet has one (codes
  must not move); its ``id`` (a digest of its content) tags every other part built on it.
- Shard i of n owns the codes ``c`` with ``c % n == i``: for each, the ``folds + 1`` linear
  learners of :class:`~stacklsh.local.LinearTable`, learning online from the rows whose
  Hamming ball reaches the code. Shard 0 also owns the global learner, which every labelled
  row trains once, so its row count is the fleet's ``points_learned``.
- The context part is the final (stacked) classifier and the running moments of its rows.

A part is a plain map of numbers and arrays (see :func:`pack_part`): it travels as msgpack
and is checked against the encoding before it is used, since the bus may carry anything.
Pure: arrays in, arrays out.
"""

from __future__ import annotations

import hashlib

import numpy as np

from stacklsh.arrays import all_finite
from stacklsh.classes import UNLABELLED
from stacklsh.codec import pack, unpack
from stacklsh.features import FEATURE_REVISIONS, check_revision
from stacklsh.local import FULL, LinearTable
from stacklsh.snapshot import SnapshotError
from stacklsh.sgd import fold_moments, single_learner_pass

#: the estimator's attributes an encoding fixes
_ENCODING_ARRAYS = ("feature_mean", "feature_scale", "hyperplanes", "masks")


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


# -- the encoding ---------------------------------------------------------------------------
def _digest(doc: dict) -> int:
    h = hashlib.blake2b(digest_size=8)
    h.update(repr(sorted(doc["params"].items())).encode())
    for k in _ENCODING_ARRAYS:
        h.update(np.ascontiguousarray(doc[k]).tobytes())
    return int.from_bytes(h.digest(), "little") >> 1  # a non-negative int64


def encoding_of(model) -> dict:
    """The encoding part of a fitted (or just initialised) model."""
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in model.get_params().items()}
    doc = {
        "part": "encoding", "version": 1, "params": params, "n_classes": len(model.classes_),
        "n_point_features": int(model.n_point_features_), "feature_revision": FEATURE_REVISIONS[model.features],
        "feature_mean": np.asarray(model.feature_mean_, np.float64), "feature_scale": np.asarray(model.feature_scale_, np.float32),
        "hyperplanes": np.asarray(model.hyperplanes_, np.float32), "masks": np.asarray(model.masks_, np.int64),
    }
    doc["id"] = _digest(doc)
    return doc


def new_encoding(params: dict, point_features: np.ndarray, n_classes: int) -> dict:
    """A fresh encoding for estimator ``params``, scaled from a first cloud's features."""
    model = estimator_for(params)
    model.classes_ = np.arange(n_classes)
    model._init_encoding(np.asarray(point_features, np.float32))
    return encoding_of(model)


def estimator_for(params: dict):
    """A fresh estimator of ``params`` that a fleet can learn (stacked linear SVMs), checked."""
    from stacklsh.model import StackedLSHClassifier

    params = dict(params)
    if isinstance(params.get("context_radii"), list):
        params["context_radii"] = tuple(params["context_radii"])
    try:
        model = StackedLSHClassifier(**params)
        model._validate_params()
    except (TypeError, ValueError) as exc:
        raise SnapshotError(f"encoding: bad estimator parameters: {exc}") from None
    if model.local != "svm" or not model.stacked:
        raise SnapshotError("a fleet learns stacked linear SVMs (local='svm', stacked=True) only")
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
    if _digest(doc) != doc["id"]:
        raise SnapshotError("encoding: id does not match its content")
    return doc


def model_from_encoding(encoding: dict):
    """An estimator that can compute features and codes (not yet classify) for ``encoding``."""
    model = estimator_for(encoding["params"])
    model.classes_ = np.arange(encoding["n_classes"])
    model.n_features_in_ = 3
    model.n_point_features_ = encoding["n_point_features"]
    model.feature_mean_ = np.asarray(encoding["feature_mean"], np.float64)
    model.feature_scale_ = np.asarray(encoding["feature_scale"], np.float32)
    model.hyperplanes_ = np.asarray(encoding["hyperplanes"], np.float32)
    model.masks_ = np.asarray(encoding["masks"], np.int64)
    return model


def point_folds(points: np.ndarray, folds: int, seed: int = 0) -> np.ndarray:
    """Stacking fold of every point from its coordinates (1 cm), not its message.

    A point streamed again, in another tile or pass, keeps its fold, so a fold learner never
    meets, out of fold, a point it has learned.

    Examples
    --------
    >>> p = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    >>> bool((point_folds(p, 5) == point_folds(p[::-1], 5)[::-1]).all())
    True
    """
    q = np.floor(np.asarray(points, np.float64) * 100.0).astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):  # the multiplications wrap around (mod 2**64) on purpose
        h = np.full(len(q), np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(1), dtype=np.uint64)
        for j in range(3):  # a splitmix64 step per coordinate
            h = (h ^ q[:, j]) * np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(31)
            h *= np.uint64(0x94D049BB133111EB)
            h ^= h >> np.uint64(29)
    return (h % np.uint64(folds)).astype(np.int64)


# -- shards ---------------------------------------------------------------------------------
class ShardLearner:
    """The code learners of shard ``shard`` of ``shards`` (and the global one on shard 0)."""

    def __init__(self, encoding: dict, shard: int, shards: int):
        if not 0 <= shard < shards:
            raise ValueError(f"shard {shard} of {shards}")
        self.encoding, self.shard, self.shards = encoding, shard, shards
        model = model_from_encoding(encoding)
        self.folds, self.alpha, self.masks = model.folds, model.online_alpha, model.masks_
        n_codes = 1 << model.bits
        self.codes = np.arange(shard, n_codes, shards, dtype=np.int64)
        self.slot_of_code = np.zeros(n_codes, np.int64)
        self.slot_of_code[self.codes] = np.arange(1, len(self.codes) + 1)
        self.table = LinearTable(encoding["n_classes"], self.folds, alpha=self.alpha)
        self.table._allocate(len(self.codes) + 1, encoding["n_point_features"])
        self.points_learned = 0
        self.version = 0
        self.updates = 0

    @property
    def owns_global(self) -> bool:
        return self.shard == 0

    def wanted(self, code: int) -> bool:
        """Whether rows of own code ``code`` reach any learner of this shard."""
        if self.owns_global:
            return True
        return bool((self.slot_of_code[(code ^ self.masks) & (len(self.slot_of_code) - 1)] > 0).any())

    def learn(self, codes, X: np.ndarray, y: np.ndarray, folds: np.ndarray) -> int:
        """Learn rows of own codes ``codes`` (one per row, or one for all); returns the learner
        updates made. Rows of several messages learn in one call: one kernel launch for all."""
        n_codes = len(self.slot_of_code)
        codes = np.broadcast_to(np.asarray(codes, np.int64), (len(y),))
        if len(codes) and (codes.min() < 0 or codes.max() >= n_codes):
            raise ValueError(f"codes must lie in 0..{n_codes - 1}")
        d, c = self.encoding["n_point_features"], self.encoding["n_classes"]
        if X.ndim != 2 or X.shape[1] != d or len(y) != len(X) or len(folds) != len(X):
            raise ValueError(f"rows must be n x {d} with n labels and n folds")
        if len(y) and (y.max() >= c or y.min() < 0 or folds.max() >= self.folds or folds.min() < 0):
            raise ValueError(f"labels must be in 0..{c - 1} and folds in 0..{self.folds - 1}")
        if not all_finite(X):
            raise ValueError("rows hold NaN or infinite values")
        before = int(self.table.n_seen_.sum())
        self.table.partial_fit(
            np.ascontiguousarray(X, np.float32), np.asarray(y, np.int64), np.asarray(folds, np.int64), np.ascontiguousarray(codes),
            self.masks, self.slot_of_code, len(self.codes) + 1, seed=[self.shard, self.updates], with_global=self.owns_global,
        )
        if self.owns_global:
            self.points_learned += len(y)
        made = int(self.table.n_seen_.sum()) - before
        self.updates += made
        return made

    def part(self, *, with_sgd: bool = False) -> dict:
        """The shard's part (served weights); ``with_sgd`` adds what learning goes on from."""
        t = self.table
        doc = {
            "part": "shard", "encoding": self.encoding["id"], "shard": self.shard, "shards": self.shards,
            "version": self.version, "points_learned": self.points_learned, "updates": self.updates,
            "coef": t.coef_, "intercept": t.intercept_, "n_seen": t.n_seen_,
        }
        if with_sgd and hasattr(t, "sgd_coef_"):
            doc.update(sgd_coef=t.sgd_coef_, sgd_intercept=t.sgd_intercept_)
        return doc

    @classmethod
    def from_part(cls, encoding: dict, doc: dict) -> ShardLearner:
        check_shard(encoding, doc)
        self = cls(encoding, doc["shard"], doc["shards"])
        state = {"coef": doc["coef"], "intercept": doc["intercept"], "n_seen": doc["n_seen"]}
        if "sgd_coef" in doc:
            _need(doc, "sgd_coef", "array", doc["coef"].shape)
            _need(doc, "sgd_intercept", "array", doc["intercept"].shape)
            state.update(sgd_coef=doc["sgd_coef"], sgd_intercept=doc["sgd_intercept"])
        self.table.load_state(state)
        self.points_learned, self.version, self.updates = doc["points_learned"], doc["version"], doc.get("updates", 0)
        return self

    @classmethod
    def from_model(cls, model, shard: int, shards: int) -> ShardLearner:
        """This shard's learners cut out of a batch-trained model (to bootstrap a fleet)."""
        self = cls(encoding_of(model), shard, shards)
        per = self.folds + 1
        src = model.table_
        for local_slot, code in enumerate(self.codes, start=1):
            slot = model.slot_of_code_[code]
            if slot > 0:
                self._copy(src, slot * per, local_slot * per, per)
        if self.owns_global:
            self._copy(src, 0, 0, per)
            self.points_learned = int(model.points_learned_)
        self.version = 1
        return self

    def _copy(self, src, src_start, dst_start, n):
        t = self.table
        t.coef_[dst_start:dst_start + n] = src.coef_[src_start:src_start + n]
        t.intercept_[dst_start:dst_start + n] = src.intercept_[src_start:src_start + n]
        t.n_seen_[dst_start:dst_start + n] = src.n_seen_[src_start:src_start + n]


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
    model = model_from_encoding(encoding)
    n_learners = (len(range(shard, 1 << model.bits, shards)) + 1) * (model.folds + 1)
    c, d = encoding["n_classes"], encoding["n_point_features"]
    _need(doc, "coef", "array", (n_learners, c, d))
    _need(doc, "intercept", "array", (n_learners, c))
    _need(doc, "n_seen", "array", (n_learners,))
    return doc


# -- the context (the final classifier) -----------------------------------------------------
class ContextLearner:
    """The final classifier of the stack, learning online from context rows."""

    def __init__(self, encoding: dict):
        self.encoding = encoding
        model = model_from_encoding(encoding)
        self.alpha, self.seed = model.final_alpha, model.random_state
        self.state: dict | None = None
        self.moments: np.ndarray | None = None
        self.rows_learned = 0
        self.version = 0

    def learn(self, rows: np.ndarray, y: np.ndarray, *, overwrite: bool = False) -> None:
        """One SGD pass over context ``rows`` and their labels ``y``. ``overwrite``: the rows
        (float32, writable) may be standardised in place, saving a copy of the batch."""
        c = self.encoding["n_classes"]
        if rows.ndim != 2 or len(y) != len(rows) or (len(y) and (y.max() >= c or y.min() < 0)):
            raise ValueError(f"context rows must be n x k with n labels below {c}")
        if not all_finite(rows):
            raise ValueError("context rows hold NaN or infinite values")
        if self.state is None:
            k = rows.shape[1]
            zeros = np.zeros((c, k), np.float32)
            self.state = {"coef": zeros, "intercept": np.zeros(c, np.float32), "sgd_coef": zeros.copy(), "sgd_intercept": np.zeros(c, np.float32), "steps": 0}
            self.moments = np.zeros((3, k))
        elif rows.shape[1] != self.moments.shape[1]:
            raise ValueError(f"context rows of {rows.shape[1]} columns, the stacker has {self.moments.shape[1]}")
        mean, scale = fold_moments(self.moments, rows)
        # in float32 throughout: float64 temporaries of a wide batch cost more than the SGD
        in_place = overwrite and rows.dtype == np.float32 and rows.flags.writeable and rows.flags.c_contiguous
        scaled = np.subtract(rows, mean.astype(np.float32), dtype=np.float32, out=rows if in_place else None)
        scaled *= (1.0 / scale).astype(np.float32)
        single_learner_pass(self.state, scaled, y.astype(np.int64), self.alpha, [self.seed, self.rows_learned])
        self.rows_learned += len(y)

    def part(self, *, with_sgd: bool = False) -> dict | None:
        if self.state is None:
            return None
        doc = {
            "part": "context", "encoding": self.encoding["id"], "version": self.version, "rows_learned": self.rows_learned,
            "moments": self.moments, "coef": self.state["coef"], "intercept": self.state["intercept"], "steps": self.state["steps"],
        }
        if with_sgd:
            doc.update(sgd_coef=self.state["sgd_coef"], sgd_intercept=self.state["sgd_intercept"])
        return doc

    @classmethod
    def from_part(cls, encoding: dict, doc: dict) -> ContextLearner:
        check_context(encoding, doc)
        self = cls(encoding)
        self.moments = np.array(doc["moments"], np.float64)
        coef, intercept = np.array(doc["coef"], np.float32), np.array(doc["intercept"], np.float32)
        self.state = {
            "coef": coef, "intercept": intercept, "steps": int(doc["steps"]),
            "sgd_coef": np.array(doc.get("sgd_coef", coef), np.float32), "sgd_intercept": np.array(doc.get("sgd_intercept", intercept), np.float32),
        }
        self.rows_learned, self.version = doc["rows_learned"], doc["version"]
        return self

    @classmethod
    def from_model(cls, model) -> ContextLearner:
        self = cls(encoding_of(model))
        moments = getattr(model, "context_moments_", None)
        if moments is None:  # a model that never kept moments: rebuild them from mean and scale
            n = float(model.points_learned_)
            moments = np.vstack([np.full_like(model.context_mean_, n), model.context_mean_ * n, (model.context_scale_**2 + model.context_mean_**2) * n])
        self.moments = np.array(moments, np.float64)
        coef, intercept = np.array(model.final_coef_, np.float32), np.array(model.final_intercept_, np.float32)
        self.state = {"coef": coef, "intercept": intercept, "sgd_coef": coef.copy(), "sgd_intercept": intercept.copy(), "steps": int(model.points_learned_)}
        self.rows_learned, self.version = int(model.points_learned_), 1
        return self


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
    return doc


# -- assembly -------------------------------------------------------------------------------
def assemble(encoding: dict, shards: dict, context: dict | None = None):
    """A model that labels clouds, from an encoding, shard parts ``{i: part}`` and an optional
    context part; ``None`` until shard 0 (the global learner) is there. Without a context
    part the model labels by its local learners alone (``stacked`` is False).

    Returns ``(model, version)``; the version is the sum of the parts' versions, so every
    process that holds the same parts calls its model by the same number.
    """
    if 0 not in shards:
        return None, 0
    n = shards[0]["shards"]
    shards = {i: p for i, p in shards.items() if p["shards"] == n}
    model = model_from_encoding(encoding)
    per = model.folds + 1
    c, d = encoding["n_classes"], encoding["n_point_features"]
    n_codes = 1 << model.bits
    slot_of_code = np.zeros(n_codes, np.int64)
    code_counts = np.zeros(n_codes, np.int64)
    coef, intercept, n_seen = [shards[0]["coef"][:per]], [shards[0]["intercept"][:per]], [shards[0]["n_seen"][:per]]
    next_slot = 1
    for i in sorted(shards):
        part = shards[i]
        codes = np.arange(i, n_codes, n, dtype=np.int64)
        full = part["n_seen"].reshape(-1, per)[1:, per - 1]
        code_counts[codes] = full
        for local_slot in np.flatnonzero(full >= model.min_code_points) + 1:
            slot_of_code[codes[local_slot - 1]] = next_slot
            rows = slice(local_slot * per, (local_slot + 1) * per)
            coef.append(part["coef"][rows])
            intercept.append(part["intercept"][rows])
            n_seen.append(part["n_seen"][rows])
            next_slot += 1
    table = LinearTable(c, model.folds, C=model.C, alpha=model.online_alpha)
    table.load_state({"coef": np.concatenate(coef).reshape(-1, c, d), "intercept": np.concatenate(intercept), "n_seen": np.concatenate(n_seen)})
    model.table_, model.slot_of_code_, model.code_counts_, model.n_slots_ = table, slot_of_code, code_counts, next_slot
    model.points_learned_ = int(shards[0]["points_learned"])
    version = int(encoding["version"]) + sum(int(p["version"]) for p in shards.values())
    if context is not None:
        model.context_moments_ = context["moments"]
        count = max(float(context["moments"][0, 0]), 1.0)
        mean = context["moments"][1] / count
        std = np.sqrt(np.maximum(context["moments"][2] / count - mean**2, 0.0))
        model.context_mean_, model.context_scale_ = mean, np.where(std > 1e-6, std, 1.0).astype(np.float32)
        model.final_coef_, model.final_intercept_ = context["coef"], context["intercept"]
        version += int(context["version"])
    else:
        model.stacked = False
    return model, version


def split(model) -> tuple[dict, ContextLearner]:
    """The encoding and context learner of a batch-trained model (shards: :meth:`ShardLearner.from_model`)."""
    return encoding_of(model), ContextLearner.from_model(model)


# -- what a hasher computes for the learners ------------------------------------------------
def training_rows(model, points: np.ndarray, labels: np.ndarray, point_features=None, *, overwrite_features: bool = False):
    """Everything a labelled cloud gives the learners, from a model with an encoding.

    Returns ``(Xs, codes, folds, train)``: standardised features of every point, their codes,
    the fold of every point (:func:`point_folds`) and the mask of the labelled ones.
    ``overwrite_features``: standardise ``point_features`` (float32) in place, when the
    caller has no further use for them (a wide cloud's copy costs more than the arithmetic).
    """
    F = model.compute_features(points)[0] if point_features is None else point_features
    Xs = model._scaled(F, inplace=point_features is None or (overwrite_features and F.dtype == np.float32))
    codes = model._codes(Xs)
    folds = point_folds(points, model.folds, model.random_state)
    train = labels != UNLABELLED
    return Xs, codes, folds, train


def context_rows(model, points, Xs, codes, folds, train):
    """Out-of-fold context rows of the labelled points, with the learners of ``model``."""
    point_folds_ = np.where(train, folds, FULL)
    scores = model.table_.scores(Xs, model.slot_of_code_[codes], point_folds_)
    return model._context(np.asarray(points, np.float64), scores, Xs, train)
