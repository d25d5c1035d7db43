"""Online learning: the one method that :meth:`StackedLSHClassifier.partial_fit
<stacklsh.model.StackedLSHClassifier.partial_fit>` and the fleet's learners share.

A labelled cloud becomes :class:`TrainingRows` (the estimator's ``training_rows``): the
standardised features of every point, its code, its stacking fold (:func:`point_folds`, from
the point's coordinates, so every process computes the same fold for the same point) and the
mask of the labelled points. Then:

- :class:`CodeLearners` learn the rows of the codes they own: shard ``i`` of ``n`` owns the
  codes ``c`` with ``c % n == i``, each with ``folds + 1`` linear learners that take the rows
  whose Hamming ball reaches the code; shard 0 also owns the global learner, which every
  labelled row trains once. The estimator learns as shard 0 of 1; a fleet spreads the shards
  over learner processes.
- :func:`serving_table` turns the learners of every shard into the table that labels
  clouds: a code serves once its full learner has seen ``min_code_points`` rows, the global
  learner serves the rest.
- A :class:`ContextLearner` learns the final (stacked) classifier from the out-of-fold
  context rows of the same cloud (the estimator's ``context_rows``), standardised by running
  moments of every row it has seen.

An *encoding* (:class:`~stacklsh.encoding.Encoding`, see :meth:`StackedLSHClassifier.encoding
<stacklsh.model.StackedLSHClassifier.encoding>`) fixes how a cloud becomes codes; learners are
built on one and tagged with its ``id``. Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stacklsh.arrays import all_finite, rows_outside
from stacklsh.attributes import attribute_bounds
from stacklsh.encoding import Encoding
from stacklsh.featureset import BOUND_SLACK, FeatureConfig, feature_bounds
from stacklsh.local import RETIRED_INTERCEPT, LinearTable
from stacklsh.replay import ReplaySample, replay_count
from stacklsh.sgd import AVERAGE_WINDOW, fold_moments, moments_scaling, single_learner_pass

#: The greatest local score a context row may carry. A linear learner's score of features
#: within their bounds stays in the tens (Oakland: below 40); rows past this were not made
#: by a model.
SCORE_BOUND = 1e4


class RowsRefused(ValueError):
    """Rows that a learner will not learn; ``reason`` labels the refusal in the metrics
    (width, labels, folds, code, nan, out_of_range)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def row_bounds(encoding: Encoding) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of a training row of ``encoding`` (float32, one per feature): the bounds
    every feature of its set has by construction (:func:`~stacklsh.featureset.feature_bounds`),
    then its attributes' (:func:`~stacklsh.attributes.attribute_bounds`), standardised by its
    scaling."""
    lo, hi = feature_bounds(FeatureConfig.named(encoding.params["features"], encoding.params.get("scale", 1.0)))
    attribute_lo, attribute_hi = attribute_bounds(encoding.params.get("attributes", ()), encoding.params.get("attribute_scales", ()))
    lo, hi = np.r_[lo, np.asarray(attribute_lo) - BOUND_SLACK], np.r_[hi, np.asarray(attribute_hi) + BOUND_SLACK]
    mean, scale = encoding.feature_mean, encoding.feature_scale.astype(np.float64)
    return ((lo - mean) / scale).astype(np.float32), ((hi - mean) / scale).astype(np.float32)


def context_blocks(params: dict) -> int:
    """How many blocks of one column per class a context row of an encoding of ``params``
    holds: the local scores, then the label shares of each cube and column."""
    return 1 + len(params["context_radii"]) + len(params["context_columns"])


def context_row_bounds(encoding: Encoding) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of a context row of ``encoding``, in the order of the estimator's context
    rows: the point's local scores (within :data:`SCORE_BOUND`), the label shares of each
    cube and column (0..1), then, with ``context_with_features``, the point's row
    (:func:`row_bounds`)."""
    params, c = encoding.params, encoding.n_classes
    shares = context_blocks(params) - 1  # the blocks after the local scores'
    lo = [np.full(c, -SCORE_BOUND), np.full(c * shares, -BOUND_SLACK)]
    hi = [np.full(c, SCORE_BOUND), np.full(c * shares, 1.0 + BOUND_SLACK)]
    if params.get("context_with_features"):
        flo, fhi = row_bounds(encoding)
        lo.append(flo)
        hi.append(fhi)
    return np.concatenate(lo).astype(np.float32), np.concatenate(hi).astype(np.float32)


def check_labels(y: np.ndarray, n_classes: int, retired: np.ndarray | None = None) -> None:
    """:class:`RowsRefused` unless every label is a class index below ``n_classes`` and none
    of a class ``retired`` (class indices)."""
    if len(y) and (y.max() >= n_classes or y.min() < 0):
        raise RowsRefused("labels", f"labels must be class indices in 0..{n_classes - 1}")
    if retired is not None and len(retired) and len(y) and np.isin(y, retired).any():
        raise RowsRefused("labels", f"labels of a retired class ({', '.join(map(str, retired))})")


def _context_columns(encoding: Encoding, n_classes: int) -> int:
    """The width of a context row of ``encoding`` had it ``n_classes`` classes."""
    return n_classes * context_blocks(encoding.params) + (encoding.n_point_features if encoding.params.get("context_with_features") else 0)


def _class_change_step(learner, encoding: Encoding):
    """The one change that takes ``learner``'s encoding to ``encoding`` (checked), and the
    table before it."""
    changes = encoding.changes_since(learner.encoding)
    if changes is None or len(changes) != 1:
        raise ValueError("the encoding is not this learner's changed by one class change")
    return changes[0], learner.encoding.class_table()


def check_within(X: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str) -> None:
    """:class:`RowsRefused` unless every value of rows ``X`` is finite and within ``lo`` .. ``hi``."""
    if X.ndim != 2 or X.shape[1] != len(lo):
        raise RowsRefused("width", f"{what} must be n x {len(lo)}, got {list(X.shape)}")
    if rows_outside(X, lo, hi) == 0:  # one pass over the rows; the reason only when it fails
        return
    if not all_finite(X):
        raise RowsRefused("nan", f"{what} hold NaN or infinite values")
    outside = ~((X >= lo) & (X <= hi)).all(axis=1)
    if outside.any():
        j = int(np.flatnonzero(((X < lo) | (X > hi)).any(axis=0))[0])
        raise RowsRefused("out_of_range", f"{int(outside.sum())} of {len(X)} {what} lie outside what the features can be "
                          f"(column {j}: {lo[j]:.4g} .. {hi[j]:.4g})")


def _code_per_row(codes, n: int) -> np.ndarray:
    """Codes given one per row, or one for all, as one int64 code per row of ``n``."""
    return np.broadcast_to(np.asarray(codes, np.int64), (n,))


def point_folds(points: np.ndarray, folds: int, seed: int = 0) -> np.ndarray:
    """Stacking fold of every point from its coordinates (1 cm), not its position in a message.

    A point streamed again, in another tile or pass, keeps its fold, so a fold learner never
    meets, out of fold, a point it has learned; and a batch fit, ``partial_fit`` and a fleet
    give the same point the same fold.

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


@dataclass
class TrainingRows:
    """What a labelled cloud gives the learners: for every point its standardised features
    ``X`` (float32), its ``code``, its stacking ``fold``, and whether it is labelled."""

    X: np.ndarray
    codes: np.ndarray
    folds: np.ndarray
    labelled: np.ndarray


def _learners_per_code(params: dict) -> int:
    # an unstacked model never asks for out-of-fold scores: its full learner alone
    return params["folds"] + 1 if params.get("stacked", True) else 1


#: The fields of a shard part with its SGD iterates that hold its replay sample's rows
#: (beside ``replay_seen`` and ``replay_draws``), in the order of the sample's columns.
REPLAY_FIELDS = ("replay_codes", "replay_rows", "replay_labels", "replay_folds")


class CodeLearners:
    """The code learners of shard ``shard`` of ``shards`` (and the global one on shard 0)."""

    def __init__(self, encoding: Encoding, shard: int = 0, shards: int = 1):
        if not 0 <= shard < shards:
            raise ValueError(f"shard {shard} of {shards}")
        params = encoding.params
        self.encoding, self.shard, self.shards = encoding, shard, shards
        self.per_code = _learners_per_code(params)
        self.masks = np.array(encoding.masks)  # writable, as the kernels are compiled for
        n_codes = 1 << params["bits"]
        self.codes = np.arange(shard, n_codes, shards, dtype=np.int64)
        self.slot_of_code = np.zeros(n_codes, np.int64)
        self.slot_of_code[self.codes] = np.arange(1, len(self.codes) + 1)
        # served: the mean of each learner's recent iterates, not of its whole past (AVERAGE_WINDOW)
        self.table = LinearTable(encoding.n_classes, self.per_code - 1, alpha=params["online_alpha"], average_window=AVERAGE_WINDOW)
        self.table.allocate(len(self.codes) + 1, encoding.n_point_features)
        self.points_learned = 0
        self.rows_replayed = 0  # steps on rows of the replay sample, beside the points learned
        self.version = 0
        self.updates = 0
        self._bounds = None  # row_bounds, made when first needed
        self._retired = encoding.retired
        # an even sample of the rows learned, a share of which each batch learns again (an
        # encoding from before the replay has no share: it replays nothing)
        self.replay_share = params.get("online_replay", 0.0)
        self.replay = ReplaySample(seed=[params["random_state"], shard])

    def change_classes(self, encoding: Encoding) -> None:
        """Go on on ``encoding``, this learner's own after one class change
        (:meth:`Encoding.with_class_change <stacklsh.encoding.Encoding.with_class_change>`):
        a class added or split off joins every learner
        (:meth:`~stacklsh.local.LinearTable.add_class`), a removed one is retired, a renamed
        one keeps its weights; every other class keeps what it learned. ValueError for an
        encoding that is not one change away."""
        change, before = _class_change_step(self, encoding)
        origin = change.origin(before)
        if origin is not None:
            self.table.add_class(origin)
            # the sample holds a world without the class (its points were geometry, or the
            # parent's): replayed, it would teach the learners the class is never there
            self.replay.clear()
        elif change.op == "remove":
            retired = before.index(change.name)
            self.table.retire_class(retired)
            self.replay.keep(lambda codes, X, y, folds: y != retired)
        self.encoding, self._retired = encoding, encoding.retired

    @property
    def owns_global(self) -> bool:
        return self.shard == 0

    def wanted(self, code: int) -> bool:
        """Whether rows of own code ``code`` reach any learner of this shard."""
        if self.owns_global:
            return True
        return bool((self.slot_of_code[(code ^ self.masks) & (len(self.slot_of_code) - 1)] > 0).any())

    def check(self, codes, X: np.ndarray, y: np.ndarray, folds: np.ndarray) -> np.ndarray:
        """:class:`RowsRefused` unless labelled rows of own codes ``codes`` (one per row, or
        one for all) are rows of this encoding: n x features, finite and within
        :func:`row_bounds`, labels below its class count, folds below its fold count, codes
        in range. Returns the codes, one per row."""
        n_codes = len(self.slot_of_code)
        codes = _code_per_row(codes, len(y))
        if len(codes) and (codes.min() < 0 or codes.max() >= n_codes):
            raise RowsRefused("code", f"codes must lie in 0..{n_codes - 1}")
        c, n_folds = self.encoding.n_classes, self.encoding.params["folds"]
        if len(y) != len(X) or len(folds) != len(X):
            raise RowsRefused("width", f"{len(X)} rows with {len(y)} labels and {len(folds)} folds")
        check_labels(y, c, self._retired)
        if len(y) and (folds.max() >= n_folds or folds.min() < 0):
            raise RowsRefused("folds", f"folds must be in 0..{n_folds - 1}")
        if self._bounds is None:
            self._bounds = row_bounds(self.encoding)
        check_within(X, *self._bounds, "rows")
        return codes

    def learn(self, codes, X: np.ndarray, y: np.ndarray, folds: np.ndarray, *, checked: bool = False) -> int:
        """One SGD pass over labelled rows of own codes ``codes`` (one per row, or one for
        all); returns the learner updates made. Rows of many clouds may learn in one call.
        Rows that :meth:`check` refuses raise :class:`RowsRefused` and teach nothing;
        ``checked``: every row has passed :meth:`check` already (a fleet learner checks each
        message on its own), so it is not checked again."""
        codes = _code_per_row(codes, len(y)) if checked else self.check(codes, X, y, folds)
        before = int(self.table.n_seen_.sum())
        past = self.replay.draw(replay_count(len(y), len(self.replay), self.replay_share))  # drawn before the new rows join
        if self.replay_share:
            self.replay.add(codes, X, y, folds)
        batches = [(codes, X, y, folds)]
        if past and len(past[0]):
            batches.append(past)  # after the new rows: replayed rows are steps, not points learned
            self.rows_replayed += len(past[0])
        for k, (c, rows, labels, row_folds) in enumerate(batches):
            seed = [self.shard, self.updates] if k == 0 else [self.shard, self.updates, k]
            self.table.partial_fit(
                np.ascontiguousarray(rows, np.float32), np.asarray(labels, np.int64), np.asarray(row_folds, np.int64), np.ascontiguousarray(c),
                self.masks, self.slot_of_code, len(self.codes) + 1, seed=seed, with_global=self.owns_global,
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
            "part": "shard", "encoding": self.encoding.id, "shard": self.shard, "shards": self.shards,
            "version": self.version, "points_learned": self.points_learned, "rows_replayed": self.rows_replayed, "updates": self.updates,
            "coef": t.coef_, "intercept": t.intercept_, "n_seen": t.n_seen_,
        }
        if with_sgd and hasattr(t, "sgd_coef_"):
            doc.update(sgd_coef=t.sgd_coef_, sgd_intercept=t.sgd_intercept_)
        if with_sgd and self.replay.seen:
            codes, X, y, folds = self.replay.held()
            doc.update(replay_seen=self.replay.seen, replay_draws=self.replay.draws, replay_codes=codes, replay_rows=X, replay_labels=y, replay_folds=folds)
        return doc

    @classmethod
    def from_part(cls, encoding: Encoding, doc: dict) -> CodeLearners:
        """Learners resumed from a part of this encoding (checked by the caller)."""
        self = cls(encoding, doc["shard"], doc["shards"])
        state = {"coef": doc["coef"], "intercept": doc["intercept"], "n_seen": doc["n_seen"]}
        if "sgd_coef" in doc:
            state.update(sgd_coef=doc["sgd_coef"], sgd_intercept=doc["sgd_intercept"])
        self.table.load_state(state)
        self.points_learned, self.version, self.updates = doc["points_learned"], doc["version"], doc.get("updates", 0)
        self.rows_replayed = doc.get("rows_replayed", 0)
        if "replay_seen" in doc:
            self.replay.restore(doc["replay_seen"], doc["replay_draws"], [doc[k] for k in REPLAY_FIELDS])
        return self

    @classmethod
    def from_table(cls, encoding: Encoding, table, slot_of_code: np.ndarray, points_learned: int, shard: int = 0, shards: int = 1) -> CodeLearners:
        """This shard's learners cut out of a fitted model's table (``slot_of_code``: its slot
        of every code, 0 for the global learner), to go on learning from a batch fit."""
        self = cls(encoding, shard, shards)
        per = self.per_code
        for local_slot, code in enumerate(self.codes, start=1):
            slot = slot_of_code[code]
            if slot > 0:
                self._copy(table, slot * per, local_slot * per, per)
        if self.owns_global:
            self._copy(table, 0, 0, per)
            self.points_learned = int(points_learned)
        self.version = 1
        return self

    def _copy(self, src, src_start, dst_start, n):
        t = self.table
        t.coef_[dst_start:dst_start + n] = src.coef_[src_start:src_start + n]
        t.intercept_[dst_start:dst_start + n] = src.intercept_[src_start:src_start + n]
        t.n_seen_[dst_start:dst_start + n] = src.n_seen_[src_start:src_start + n]


def serving_table(encoding: Encoding, shards: dict):
    """The table that labels clouds, from the parts ``{i: part}`` of the shards of one
    encoding (shard 0 among them): every code whose full learner has seen
    ``min_code_points`` rows gets a slot, in shard then code order; the others are served by
    the global learner (slot 0).

    Returns ``(table, slot_of_code, code_counts, points_learned)``.
    """
    params = encoding.params
    n = shards[0]["shards"]
    per = _learners_per_code(params)
    c, d = encoding.n_classes, encoding.n_point_features
    n_codes = 1 << params["bits"]
    slot_of_code = np.zeros(n_codes, np.int64)
    code_counts = np.zeros(n_codes, np.int64)
    coef, intercept, n_seen = [shards[0]["coef"][:per]], [shards[0]["intercept"][:per]], [shards[0]["n_seen"][:per]]
    next_slot = 1
    for i in sorted(shards):
        part = shards[i]
        codes = np.arange(i, n_codes, n, dtype=np.int64)
        full = part["n_seen"].reshape(-1, per)[1:, per - 1]
        code_counts[codes] = full
        for local_slot in np.flatnonzero(full >= params["min_code_points"]) + 1:
            slot_of_code[codes[local_slot - 1]] = next_slot
            rows = slice(local_slot * per, (local_slot + 1) * per)
            coef.append(part["coef"][rows])
            intercept.append(part["intercept"][rows])
            n_seen.append(part["n_seen"][rows])
            next_slot += 1
    table = LinearTable(c, per - 1, C=params["C"], alpha=params["online_alpha"])
    table.load_state({"coef": np.concatenate(coef).reshape(-1, c, d), "intercept": np.concatenate(intercept), "n_seen": np.concatenate(n_seen)})
    return table, slot_of_code, code_counts, int(shards[0]["points_learned"])


def served_intercept(context: dict) -> np.ndarray:
    """The final intercept a context part serves: a class that no context row has carried yet
    gets :data:`~stacklsh.local.RETIRED_INTERCEPT`, never predicted, as a batch fit's class
    absent from the final classifier's rows. Its hinge steps on the other classes' rows only
    push its scores under -1, and where every class learned scores lower (a point unlike any
    row) it would win (a fleet learning KITTI predicted a bicycle it had never been shown)."""
    intercept = np.asarray(context["intercept"], np.float32)
    if "class_rows" not in context:
        return intercept
    return np.where(np.asarray(context["class_rows"]) > 0, intercept, np.float32(RETIRED_INTERCEPT)).astype(np.float32)


class ContextLearner:
    """The final classifier of the stack, learning online from context rows."""

    def __init__(self, encoding: Encoding):
        self.encoding = encoding
        self.alpha, self.seed = encoding.params["final_alpha"], encoding.params["random_state"]
        self.state: dict | None = None
        self.moments: np.ndarray | None = None
        self.rows_learned = 0
        self.version = 0
        self._bounds = None  # context_row_bounds, made when first needed
        # rows learned of each class (None: not counted, every class served as learned): a
        # class no row has carried yet is not predicted (:func:`served_intercept`)
        self.class_rows: np.ndarray | None = None

    def check(self, rows: np.ndarray, y: np.ndarray) -> None:
        """:class:`RowsRefused` unless ``rows`` are context rows of this encoding (n x its
        width, within :func:`context_row_bounds`) with ``y`` class indices below its count."""
        if len(y) != len(rows):
            raise RowsRefused("width", f"{len(rows)} context rows with {len(y)} labels")
        check_labels(y, self.encoding.n_classes, self.encoding.retired)
        if self._bounds is None:
            self._bounds = context_row_bounds(self.encoding)
        check_within(rows, *self._bounds, "context rows")

    def learn(self, rows: np.ndarray, y: np.ndarray, *, overwrite: bool = False, checked: bool = False) -> None:
        """One SGD pass over context ``rows`` and their labels ``y``. ``overwrite``: the rows
        (float32, writable) may be standardised in place, saving a copy of the batch. Rows
        that :meth:`check` refuses raise :class:`RowsRefused` and teach nothing; ``checked``:
        every row has passed :meth:`check` already, so it is not checked again."""
        if not checked:
            self.check(rows, y)
        if len(y) == 0:  # nothing to learn: a learner that has seen no rows has no part yet
            return
        c = self.encoding.n_classes
        if self.state is None:
            k = rows.shape[1]
            zeros = np.zeros((c, k), np.float32)
            self.state = {"coef": zeros, "intercept": np.zeros(c, np.float32), "sgd_coef": zeros.copy(), "sgd_intercept": np.zeros(c, np.float32), "steps": 0}
            self.moments = np.zeros((3, k))
            self.class_rows = np.zeros(c, np.int64)
        mean, scale = fold_moments(self.moments, rows)
        # in float32 throughout: float64 temporaries of a wide batch cost more than the SGD
        in_place = overwrite and rows.dtype == np.float32 and rows.flags.writeable and rows.flags.c_contiguous
        scaled = np.subtract(rows, mean.astype(np.float32), dtype=np.float32, out=rows if in_place else None)
        scaled *= (1.0 / scale).astype(np.float32)
        single_learner_pass(self.state, scaled, y.astype(np.int64), self.alpha, [self.seed, self.rows_learned])
        self.rows_learned += len(y)
        if self.class_rows is not None:
            self.class_rows += np.bincount(y, minlength=c)[:c]

    def change_classes(self, encoding: Encoding) -> None:
        """Go on on ``encoding``, this learner's own after one class change (as
        :meth:`CodeLearners.change_classes`). A context row holds a block of one column per
        class (the local scores, the label shares of each neighbourhood), and a new class gets
        a column at the end of every block, standardised as if it had its block's spread
        until its own rows outweigh that. A class split off starts as a copy of its parent's
        row, its columns weighed 0 (a copy of its parent's would count the parent's local
        score twice): the two tie, and the parent, first, wins until they learn apart. An
        added class starts as a typical class of the stack: its row weighs its own columns
        as the other classes weigh theirs on average, and the others' as they weigh each
        other's, and every other class weighs its columns so too, its intercept the mean of
        theirs; so it is predicted where the local learners see it, once they do. It learns
        at the pace of the others, as the local learners' new class does. A removed class is
        retired: never predicted, its columns left as they are."""
        change, before = _class_change_step(self, encoding)
        origin, previous = change.origin(before), self.encoding
        self.encoding, self._bounds = encoding, None
        if self.state is None:
            return
        state, c = self.state, len(before)
        if change.op == "remove":
            i = before.index(change.name)
            for coef, intercept in (("coef", "intercept"), ("sgd_coef", "sgd_intercept")):
                state[coef][i] = 0.0
                state[intercept][i] = RETIRED_INTERCEPT
            return
        if origin is None:  # a rename
            return
        if self.class_rows is not None:  # an added class, or one split off, has carried no row yet
            self.class_rows = np.r_[self.class_rows, 0]
        k = state["coef"].shape[1]
        if k != _context_columns(previous, c):
            raise ValueError(f"a context row of {k} columns is not one of {c} classes")
        blocks = context_blocks(previous.params)
        old_of_new = []  # for each column of the wider row: the column it was, -1 for a new one of zeros
        for b in range(blocks):
            old_of_new += [b * c + j for j in range(c)] + [-1]
        old_of_new += list(range(blocks * c, k))  # the point's own features, after the blocks

        def widen_columns(a, fill=0.0):
            out = np.full((*a.shape[:-1], len(old_of_new)), fill, a.dtype)
            have = np.array(old_of_new) >= 0
            out[..., have] = a[..., np.array(old_of_new)[have]]
            return out

        for coef, intercept in (("coef", "intercept"), ("sgd_coef", "sgd_intercept")):
            old = state[coef]
            wide = widen_columns(old)
            row = wide[origin:origin + 1] if origin >= 0 else np.zeros((1, wide.shape[1]), np.float32)
            if origin < 0:  # a typical class: block by block, the mean weight on a class's own column and on the others'
                for b in range(blocks):
                    square = old[:, b * c:(b + 1) * c].astype(np.float64)
                    own, others = np.trace(square) / c, (square.sum() - np.trace(square)) / (c * c - c)
                    new = b * (c + 1) + c
                    row[0, b * (c + 1):new], row[0, new] = others, own
                    wide[:, new] = others
            state[coef] = np.ascontiguousarray(np.concatenate([wide, row]), np.float32)
            state[intercept] = np.r_[state[intercept], state[intercept][origin] if origin >= 0 else state[intercept].mean()].astype(np.float32)
        # a new column's moments start as a column of its block's spread (mean 0), weighed as
        # the rows seen: its first values (the local learners do not know the class yet) are
        # no sample of what it will be, and a scale taken from them alone (a share almost
        # always 0) would blow its later values up a hundredfold
        old_moments, n = self.moments, self.moments[0, 0]
        self.moments = widen_columns(old_moments)
        mean, scale = moments_scaling(old_moments)
        for b in range(blocks):
            spread = float(np.mean(scale[b * c:(b + 1) * c].astype(np.float64) ** 2))
            self.moments[:, b * (c + 1) + c] = (n, 0.0, n * spread)

    def part(self, *, with_sgd: bool = False) -> dict | None:
        """The context part (``None`` before the first rows); ``with_sgd`` adds the iterates."""
        if self.state is None:
            return None
        doc = {
            "part": "context", "encoding": self.encoding.id, "version": self.version, "rows_learned": self.rows_learned,
            "moments": self.moments, "coef": self.state["coef"], "intercept": self.state["intercept"], "steps": self.state["steps"],
        }
        if self.class_rows is not None:
            doc["class_rows"] = self.class_rows.copy()
        if with_sgd:
            doc.update(sgd_coef=self.state["sgd_coef"], sgd_intercept=self.state["sgd_intercept"])
        return doc

    @classmethod
    def from_part(cls, encoding: Encoding, doc: dict) -> ContextLearner:
        """A learner resumed from a context part of this encoding (checked by the caller)."""
        self = cls(encoding)
        self.moments = np.array(doc["moments"], np.float64)
        coef, intercept = np.array(doc["coef"], np.float32), np.array(doc["intercept"], np.float32)
        self.state = {
            "coef": coef, "intercept": intercept, "steps": int(doc["steps"]),
            "sgd_coef": np.array(doc.get("sgd_coef", coef), np.float32), "sgd_intercept": np.array(doc.get("sgd_intercept", intercept), np.float32),
        }
        self.rows_learned, self.version = doc["rows_learned"], doc["version"]
        self.class_rows = np.array(doc["class_rows"], np.int64) if "class_rows" in doc else None
        return self

    @classmethod
    def from_weights(cls, encoding: Encoding, coef, intercept, moments, rows_learned: int) -> ContextLearner:
        """A learner that goes on from a fitted final classifier and its row moments."""
        self = cls(encoding)
        self.moments = np.array(moments, np.float64)
        coef, intercept = np.array(coef, np.float32), np.array(intercept, np.float32)
        self.state = {"coef": coef, "intercept": intercept, "sgd_coef": coef.copy(), "sgd_intercept": intercept.copy(), "steps": int(rows_learned)}
        self.rows_learned, self.version = int(rows_learned), 1
        return self

