"""Local learners: one classifier per LSH code and stacking fold (the paper's section 4.1.2).

A table holds, for every populated code (a *slot*; slot 0 is the global model that serves
codes with no data), ``folds + 1`` learners: learner ``f < folds`` is trained on the code's
points that are *not* in fold f, so it can label fold f's points without having seen them;
learner ``folds`` (the *full* learner) is trained on all of them and labels new data.

Every table turns rows into class *scores* of shape (n, n_classes): vote fractions for
majority and k-NN, decision values for the linear SVM. All learned state is plain arrays
(see ``state``), so tables travel as msgpack snapshots and never as pickles.
"""

from __future__ import annotations

import numpy as np

from stacklsh.batchsvm import MAX_EPOCHS, TOL, fit_svms, thinning_keeps
from stacklsh.jit import get_num_threads, njit, prange
from stacklsh.rowscore import scale_row, score_row
from stacklsh.sgd import hinge_sgd_pass

FULL = -1  # fold index meaning "the full learner"

#: the intercept of a retired class (:meth:`LinearTable.retire_class`), as a batch fit's classes
#: absent from the final classifier's rows: far below any score a live class gets
RETIRED_INTERCEPT = -10.0


def ball_counts(codes: np.ndarray, masks: np.ndarray, n_codes: int) -> np.ndarray:
    """How many rows of ``codes`` lie in the Hamming ball (``masks``) of each of ``n_codes``
    codes: each code's own count summed over its ball, never the (row, ball code) pairs.

    Examples
    --------
    >>> ball_counts(np.array([0, 0, 3]), np.array([0, 1, 2]), 4).tolist()  # 1 = 0 ^ 1, 2 = 0 ^ 2 = 3 ^ 1
    [2, 3, 3, 1]
    """
    own = np.bincount(np.asarray(codes, np.int64), minlength=n_codes)
    every = np.arange(n_codes)
    return sum(own[every ^ m] for m in np.asarray(masks, np.int64)).astype(np.int64)


def assign_slots(counts: np.ndarray, min_points: int):
    """Slot of every code with at least ``min_points`` rows in its ball (``counts``, by code;
    slot 0: global)."""
    slot_of_code = np.full(len(counts), 0, dtype=np.int64)
    populated = np.flatnonzero(counts >= min_points)
    slot_of_code[populated] = np.arange(1, len(populated) + 1)
    return slot_of_code, populated


def learner_index(slots: np.ndarray, folds: np.ndarray | None, n_folds: int) -> np.ndarray:
    """Flat index ``slot * (n_folds + 1) + fold`` of the learner for each row (FULL -> n_folds)."""
    if folds is None:
        f = np.full(len(slots), n_folds, dtype=np.int64)
    else:
        f = np.where(folds < 0, n_folds, folds).astype(np.int64)
    return slots.astype(np.int64) * (n_folds + 1) + f


def slot_groups(codes, masks, slot_of_code, with_global=True):
    """The rows each slot learns: the global slot 0 every row, a populated slot the rows of its
    ball. Returns (slots, starts, rows): slot ``slots[g]`` learns ``rows[starts[g]:starts[g +
    1]]``, in row order; the slots in increasing order, each once."""
    codes = np.ascontiguousarray(codes, dtype=np.int64)
    masks = np.ascontiguousarray(masks, dtype=np.int64)
    slot_of_code = np.ascontiguousarray(slot_of_code, dtype=np.int64)
    # c ^ m <= c | m: every ball code within the table, or the kernel would read past it
    if len(codes) and (min(codes.min(), masks.min(initial=0)) < 0 or (codes | np.bitwise_or.reduce(masks)).max() >= len(slot_of_code)):
        raise ValueError(f"codes and masks must lie in 0..{len(slot_of_code) - 1}")
    return _slot_groups(codes, masks, slot_of_code, with_global)


@njit(cache=True, nogil=True)
def _slot_groups(codes, masks, slot_of_code, with_global):
    # a counting sort of the (row, ball code) pairs by the code's slot, rows in order within a
    # slot: two passes over the pairs, with neither a sort nor a temporary of them (argsorting
    # them took 4x as long)
    n = len(codes)
    counts = np.zeros(slot_of_code.max() + 1 if len(slot_of_code) else 1, np.int64)
    for i in range(n):
        for m in masks:
            counts[slot_of_code[codes[i] ^ m]] += 1
    counts[0] = n if with_global else 0  # slot 0 above counted the unpopulated codes: the global slot takes every row once
    n_groups = 0
    for c in counts:
        n_groups += c > 0
    group_slot = np.empty(n_groups, np.int64)
    starts = np.empty(n_groups + 1, np.int64)
    at = np.empty(len(counts), np.int64)
    g, total = 0, 0
    for slot in range(len(counts)):
        if counts[slot] > 0:
            group_slot[g], starts[g], at[slot] = slot, total, total
            total += counts[slot]
            g += 1
    starts[n_groups] = total
    rows = np.empty(total, np.int64)
    for i in range(n):
        if with_global:
            rows[at[0]] = i
            at[0] += 1
        for m in masks:
            slot = slot_of_code[codes[i] ^ m]
            if slot > 0:
                rows[at[slot]] = i
                at[slot] += 1
    return group_slot, starts, rows


def thinned_slot_groups(codes, masks, slot_of_code, y, row_fold, n_classes: int, n_folds: int, class_rows: int, seed: int, with_global=True):
    """:func:`slot_groups`, each group's classes then thinned to about ``class_rows`` rows
    as :func:`~stacklsh.batchsvm.thin_groups` thins them (the same rows, in the same order),
    without the groups' whole rows ever written: a batch fit's balls hold each row as often as
    they have codes (37 at Hamming radius 2; 0.6 GB of row numbers for 2M rows).

    Returns (slots, starts, rows, weights, counts): ``slots``, ``starts`` and the kept
    ``rows`` as :func:`slot_groups` gives them; ``weights[g, c]`` what each kept row of
    group ``g``'s class ``c`` stands for (``count / kept``, 1 where nothing was thinned);
    ``counts[g, f, c]`` the rows of class ``c`` of the group's learner ``f`` before the
    thinning (fold learner ``f < n_folds``: those outside fold ``f``; ``n_folds``: all), what
    :func:`~stacklsh.batchsvm.fit_svms` takes as ``thinned``.
    """
    codes = np.ascontiguousarray(codes, dtype=np.int64)
    masks = np.ascontiguousarray(masks, dtype=np.int64)
    slot_of_code = np.ascontiguousarray(slot_of_code, dtype=np.int64)
    y = np.ascontiguousarray(y, dtype=np.int64)
    row_fold = np.zeros(len(codes), np.int64) if row_fold is None or not n_folds else np.ascontiguousarray(row_fold, dtype=np.int64)
    if len(codes) and (min(codes.min(), masks.min(initial=0)) < 0 or (codes | np.bitwise_or.reduce(masks)).max() >= len(slot_of_code)):
        raise ValueError(f"codes and masks must lie in 0..{len(slot_of_code) - 1}")
    if y.shape != codes.shape or row_fold.shape != codes.shape:
        raise ValueError(f"one label and one fold a row: {len(codes)} codes, {len(y)} labels, {len(row_fold)} folds")
    if len(y) and (y.min() < 0 or y.max() >= n_classes or row_fold.min() < 0 or row_fold.max() >= max(n_folds, 1)):
        raise ValueError(f"labels must lie in 0..{n_classes - 1} and folds in 0..{max(n_folds, 1) - 1}")
    if class_rows < 1:
        raise ValueError(f"class_rows must be >= 1, got {class_rows!r}")
    return _thinned_slot_groups(codes, masks, slot_of_code, y, row_fold, n_classes, n_folds, class_rows, seed, with_global, get_num_threads())


@njit(cache=True, nogil=True, inline="always")
def _thin_chunk(k, lo, hi, codes, masks, slot_of_code, group_of_slot, counts, y, seed, class_rows, with_global, fill, kept, rows, at):
    # chunk k's (row, group) pairs that the thinning keeps: counted in kept[k, group, class],
    # or with ``fill`` written at at[k, group] on
    for i in range(lo, hi):
        c = y[i]
        for j in range(-1 if with_global else 0, len(masks)):
            s = 0 if j < 0 else slot_of_code[codes[i] ^ masks[j]]
            if (j < 0 or s > 0) and thinning_keeps(seed, group_of_slot[s], i, counts[s, c], class_rows):
                g = group_of_slot[s]
                if fill:
                    rows[at[k, g]] = i
                    at[k, g] += 1
                else:
                    kept[k, g, c] += 1


@njit(cache=True, parallel=True, nogil=True)
def _thinned_slot_groups(codes, masks, slot_of_code, y, row_fold, n_classes, n_folds, class_rows, seed, with_global, n_chunks):
    # three passes over the (row, ball code) pairs, each over chunks of rows in parallel: the
    # slots' rows of each class (and fold), the rows each chunk keeps of each group, and the
    # kept rows written where their chunk's share of the group starts: rows in order within a group
    n = len(codes)
    n_slots = slot_of_code.max() + 1 if len(slot_of_code) else 1
    folds = max(n_folds, 1)
    bounds = np.empty(n_chunks + 1, np.int64)
    for k in range(n_chunks + 1):
        bounds[k] = n * k // n_chunks
    part = np.zeros((n_chunks, n_slots, folds, n_classes), np.int64)  # rows of each slot, fold and class
    for k in prange(n_chunks):
        for i in range(bounds[k], bounds[k + 1]):
            c, f = y[i], row_fold[i]
            if with_global:
                part[k, 0, f, c] += 1
            for m in masks:
                s = slot_of_code[codes[i] ^ m]
                if s > 0:
                    part[k, s, f, c] += 1
    by_fold = part.sum(axis=0)
    counts = by_fold.sum(axis=1)  # (slot, class)
    group_of_slot = np.full(n_slots, -1, np.int64)
    n_groups = 0
    for s in range(n_slots):
        if counts[s].sum() > 0:
            group_of_slot[s] = n_groups
            n_groups += 1
    group_slot = np.empty(n_groups, np.int64)
    learner_counts = np.zeros((n_groups, n_folds + 1, n_classes), np.int64)
    for s in range(n_slots):
        g = group_of_slot[s]
        if g >= 0:
            group_slot[g] = s
            for c in range(n_classes):
                learner_counts[g, n_folds, c] = counts[s, c]
                for f in range(n_folds):
                    learner_counts[g, f, c] = counts[s, c] - by_fold[s, f, c]
    kept = np.zeros((n_chunks, n_groups, n_classes), np.int64)
    rows = np.empty(0, np.int64)
    at = np.empty((n_chunks, n_groups), np.int64)
    for k in prange(n_chunks):
        _thin_chunk(k, bounds[k], bounds[k + 1], codes, masks, slot_of_code, group_of_slot, counts, y, seed, class_rows, with_global, False, kept, rows, at)
    starts = np.zeros(n_groups + 1, np.int64)
    total = 0
    for g in range(n_groups):
        starts[g] = total
        for k in range(n_chunks):
            at[k, g] = total
            total += kept[k, g].sum()
    starts[n_groups] = total
    rows = np.empty(total, np.int64)
    for k in prange(n_chunks):
        _thin_chunk(k, bounds[k], bounds[k + 1], codes, masks, slot_of_code, group_of_slot, counts, y, seed, class_rows, with_global, True, kept, rows, at)
    kept_by_group = kept.sum(axis=0)
    weights = np.ones((n_groups, n_classes))
    for g in range(n_groups):
        for c in range(n_classes):
            if kept_by_group[g, c] > 0:
                weights[g, c] = learner_counts[g, n_folds, c] / kept_by_group[g, c]
    return group_slot, starts, rows, weights, learner_counts


def _groups(codes, masks, slot_of_code):
    """[(slot, rows)] for the global slot 0 (every row) and every populated slot of the balls."""
    slots, starts, rows = slot_groups(codes, masks, slot_of_code)
    return [(int(s), rows[a:b]) for s, a, b in zip(slots, starts[:-1], starts[1:], strict=True)]


@njit(cache=True, parallel=True, nogil=True, fastmath=True)
def _linear_scores(X, idx, coef, intercept):
    # fastmath lets the dot products reassociate, so they run in SIMD lanes (5x here)
    n, d = X.shape
    c = coef.shape[1]
    out = np.empty((n, c), dtype=np.float32)
    for i in prange(n):
        w = coef[idx[i]]
        for k in range(c):
            s = intercept[idx[i], k]
            for j in range(d):
                s += w[k, j] * X[i, j]
            out[i, k] = s
    return out


@njit(cache=True, parallel=True, nogil=True, fastmath=True)
def _fused_scores(F, mean, inv_scale, hyperplanes, learner_of_code, coef, intercept, extra_coef):
    # one pass over the wide feature rows, each standardised into a small buffer that stays in
    # cache: the code, the local learner's scores, and (when the final classifier reads the
    # point's own features) their term of the final scores
    n, d = F.shape
    c = coef.shape[1]
    scores = np.empty((n, c), dtype=np.float32)
    extra = np.zeros((n, extra_coef.shape[0]), dtype=np.float32)
    chunk = 1024
    for first in prange((n + chunk - 1) // chunk):
        x = np.empty(d, dtype=np.float32)
        for i in range(first * chunk, min((first + 1) * chunk, n)):
            scale_row(F[i], mean, inv_scale, x)
            score_row(x, hyperplanes, learner_of_code, coef, intercept, extra_coef, scores, extra, i)
    return scores, extra


class LinearTable:
    """One linear SVM (one-vs-rest) per code and fold: liblinear's problem solved in bulk in
    batch (:mod:`stacklsh.batchsvm`), SGD online.

    Parameters
    ----------
    n_classes : int
    folds : int
        Stacking folds k (0: no fold learners, only the full one).
    C : float
        liblinear's C for batch fits.
    alpha : float
        L2 regularisation of online fits (hinge-loss SGD, :mod:`stacklsh.sgd`).
    class_weight : None or "balanced"
    n_jobs : int
        Threads for batch fits.
    max_epochs, fold_epochs, tol : int, int or None, float
        When a batch fit's full and fold learners stop (:func:`~stacklsh.batchsvm.fit_svms`;
        ``fold_epochs`` None: ``max_epochs``).
    class_rows : int or None
        Most rows of a class a code's batch learners solve on, the rest stood for by weight
        (:func:`~stacklsh.batchsvm.fit_svms`); None: every row.
    average_window : int
        The online learners' served weights: the mean of their iterates' last this many
        samples (``hinge_sgd_pass``'s ``window``); 0: of their whole past.
    """

    kind = "svm"

    def __init__(self, n_classes, folds, *, C=0.1, alpha=1e-4, class_weight=None, n_jobs=1, max_epochs=MAX_EPOCHS, fold_epochs=None, tol=TOL, class_rows=None,
                 average_window=0, **_):
        self.n_classes = n_classes
        self.average_window = average_window
        self.alpha = alpha
        self.folds = folds
        self.C = C
        self.class_weight = class_weight
        self.n_jobs = n_jobs
        self.max_epochs, self.fold_epochs = max_epochs, fold_epochs
        self.tol = tol
        self.class_rows = class_rows

    # -- fitting ---------------------------------------------------------------------------
    def allocate(self, n_slots, n_features):
        """Zero learners for ``n_slots`` slots of rows of ``n_features`` (learners that saw nothing)."""
        per = self.folds + 1
        self.coef_ = np.zeros((n_slots * per, self.n_classes, n_features), dtype=np.float32)
        self.intercept_ = np.full((n_slots * per, self.n_classes), -1.0, dtype=np.float32)
        self.n_seen_ = np.zeros(n_slots * per, dtype=np.int64)

    def fit(self, X, y, folds, codes, masks, slot_of_code, n_slots):
        """Batch fit every learner on rows ``X`` of own ``codes``, sent to the Hamming ball ``masks``."""
        self.allocate(n_slots, X.shape[1])
        if self.class_rows is None:
            group_slot, starts, rows = slot_groups(codes, masks, slot_of_code)
            thinned = None
        else:
            # seed 0: the draw fit_svms's own thinning takes by default
            group_slot, starts, rows, *thinned = thinned_slot_groups(codes, masks, slot_of_code, y, folds, self.n_classes, self.folds, self.class_rows, seed=0)
        coef, intercept, n_seen = fit_svms(
            X, y, starts, rows, self.n_classes, self.C, row_fold=folds if self.folds else None, n_folds=self.folds,
            class_weight=self.class_weight, tol=self.tol, max_epochs=self.max_epochs, fold_epochs=self.fold_epochs, n_threads=self.n_jobs, thinned=thinned,
        )
        per = self.folds + 1
        index = (group_slot[:, None] * per + np.arange(per)).ravel()  # a slot's learners in the table's order
        self.coef_[index] = coef.reshape(len(index), self.n_classes, -1)
        self.intercept_[index], self.n_seen_[index] = intercept.reshape(len(index), -1), n_seen.ravel()
        return self

    def partial_fit(self, X, y, folds, codes, masks, slot_of_code, n_slots, *, seed=0, with_global=True):
        """One online pass (hinge-loss SGD, :mod:`stacklsh.sgd`) over a batch, every learner at once.

        Rows reach each learner in a shuffled order (seeded by ``seed``). ``with_global=False``
        leaves the global slot alone (a fleet shard that does not own it).
        """
        if not hasattr(self, "coef_"):
            self.allocate(n_slots, X.shape[1])
        self._grow(n_slots)
        # each slot's rows in one shuffled order (slot_groups keeps row order within a slot)
        shuffled = np.random.default_rng(seed).permutation(len(X))
        group_slot, group_starts, ranks = slot_groups(codes[shuffled], masks, slot_of_code, with_global=with_global)
        if not hasattr(self, "sgd_coef_"):  # go on from the batch solution (or the fresh zeros)
            self.sgd_coef_, self.sgd_intercept_ = self.coef_.copy(), self.intercept_.copy()
        hinge_sgd_pass(
            self.sgd_coef_, self.sgd_intercept_, self.coef_, self.intercept_, self.n_seen_, X, y, folds,
            group_slot, group_starts, shuffled[ranks], self.folds, self.alpha, window=self.average_window,
        )
        return self

    # -- a live class table ----------------------------------------------------------------
    def add_class(self, origin: int = -1):
        """One class more, last, in every learner: a copy of class ``origin`` (a split), or
        for -1 one that knows nothing (zero weights, the intercept of "surely not" that a
        learner's unseen classes have). It goes on at its learner's pace, as a class that was
        there all along and had no rows until now: its served weights are the mean of the
        learner's iterates, those from before it included. A class that stepped and averaged
        on its own, as a fresh one, would learn its first clouds' mix of classes, not the
        world's, and outscore the others (on Oakland: given 3-8x as many of a test cloud's
        points as it has). With ``average_window`` (a fleet's code learners) that mean is of
        the learner's recent iterates, so a learner with a long past also predicts the class
        after the clouds that carry it."""
        if not hasattr(self, "coef_"):
            self.n_classes += 1
            return self

        def widened(a, fill):
            column = a[:, origin:origin + 1].copy() if origin >= 0 else np.full_like(a[:, :1], fill)
            return np.concatenate([a, column], axis=1)

        self.coef_, self.intercept_ = widened(self.coef_, 0.0), widened(self.intercept_, -1.0)
        if hasattr(self, "sgd_coef_"):
            self.sgd_coef_, self.sgd_intercept_ = widened(self.sgd_coef_, 0.0), widened(self.sgd_intercept_, -1.0)
        self.n_classes += 1
        return self

    def retire_class(self, index: int):
        """Class ``index`` never predicted again: zero weights and an intercept far below any
        score in every learner, which the hinge's steps on other classes' rows never raise."""
        if hasattr(self, "coef_"):
            for coef, intercept in [(self.coef_, self.intercept_)] + ([(self.sgd_coef_, self.sgd_intercept_)] if hasattr(self, "sgd_coef_") else []):
                coef[:, index] = 0.0
                intercept[:, index] = RETIRED_INTERCEPT
        return self

    def _grow(self, n_slots):
        per = self.folds + 1
        missing = n_slots * per - len(self.n_seen_)
        if missing > 0:
            d = self.coef_.shape[2]
            self.coef_ = np.concatenate([self.coef_, np.zeros((missing, self.n_classes, d), np.float32)])
            self.intercept_ = np.concatenate([self.intercept_, np.full((missing, self.n_classes), -1.0, np.float32)])
            self.n_seen_ = np.concatenate([self.n_seen_, np.zeros(missing, np.int64)])
            if hasattr(self, "sgd_coef_"):
                self.sgd_coef_ = np.concatenate([self.sgd_coef_, np.zeros((missing, self.n_classes, d), np.float32)])
                self.sgd_intercept_ = np.concatenate([self.sgd_intercept_, np.full((missing, self.n_classes), -1.0, np.float32)])

    # -- scoring ---------------------------------------------------------------------------
    def scores(self, X, slots, folds=None):
        """Scores of every row by the learner of its slot and fold (``None``: full learners)."""
        idx = self._serving(learner_index(slots, folds, self.folds))
        return _linear_scores(np.ascontiguousarray(X, dtype=np.float32), idx, self.coef_, self.intercept_)

    def _serving(self, idx):
        # a learner that saw nothing defers to the global learner of the same fold
        empty = self.n_seen_[idx] == 0
        idx[empty] = idx[empty] % (self.folds + 1)
        return idx

    def fused_scores(self, F, mean, inv_scale, hyperplanes, slot_of_code, extra_coef=None):
        """Scores of the full learners straight from unscaled features ``F``: standardise
        (``(F - mean) * inv_scale``), hash, and score each row in one pass, never writing the
        standardised rows. Returns the scores and ``Xs @ extra_coef.T`` (zero columns when
        ``extra_coef`` is None). The same labels as :meth:`scores` on the standardised rows."""
        return _fused_scores(np.ascontiguousarray(F, dtype=np.float32), *self.row_scorer(mean, inv_scale, hyperplanes, slot_of_code, extra_coef))

    def row_scorer(self, mean, inv_scale, hyperplanes, slot_of_code, extra_coef=None):
        """What :func:`stacklsh.rowscore.score_row` needs to score a row by the full learners,
        after :func:`~stacklsh.rowscore.scale_row`: (mean, inv_scale, hyperplanes,
        learner_of_code, coef, intercept, extra_coef), contiguous float32 and int64."""
        d = self.coef_.shape[2]
        learner_of_code = self._serving(learner_index(slot_of_code, None, self.folds))
        extra_coef = np.zeros((0, d), np.float32) if extra_coef is None else np.ascontiguousarray(extra_coef, np.float32)
        return (
            np.ascontiguousarray(mean, np.float32), np.ascontiguousarray(inv_scale, np.float32),
            np.ascontiguousarray(hyperplanes, np.float32).reshape(-1, d), learner_of_code, self.coef_, self.intercept_, extra_coef,
        )

    def state(self):
        state = {"coef": self.coef_, "intercept": self.intercept_, "n_seen": self.n_seen_}
        if hasattr(self, "sgd_coef_"):  # what online learning goes on from
            state.update(sgd_coef=self.sgd_coef_, sgd_intercept=self.sgd_intercept_)
        return state

    def load_state(self, state):
        self.coef_ = np.array(state["coef"], dtype=np.float32)
        self.intercept_ = np.array(state["intercept"], dtype=np.float32)
        self.n_seen_ = np.array(state["n_seen"], dtype=np.int64)
        if "sgd_coef" in state:
            self.sgd_coef_ = np.array(state["sgd_coef"], dtype=np.float32)
            self.sgd_intercept_ = np.array(state["sgd_intercept"], dtype=np.float32)
        return self


class MajorityTable:
    """Class counts per code and fold; scores are the count fractions."""

    kind = "majority"

    def __init__(self, n_classes, folds, **_):
        self.n_classes = n_classes
        self.folds = folds

    def _count(self, y, folds, codes, masks, slot_of_code, n_slots):
        per = self.folds + 1
        counts = np.zeros((n_slots, per, self.n_classes), dtype=np.float64)
        for slot, members in _groups(codes, masks, slot_of_code):
            counts[slot, per - 1] += np.bincount(y[members], minlength=self.n_classes)
            for f in range(self.folds):
                counts[slot, f] += np.bincount(y[members[folds[members] != f]], minlength=self.n_classes)
        return counts.reshape(n_slots * per, self.n_classes)

    def fit(self, X, y, folds, codes, masks, slot_of_code, n_slots):
        self.counts_ = self._count(y, folds, codes, masks, slot_of_code, n_slots)
        return self

    def partial_fit(self, X, y, folds, codes, masks, slot_of_code, n_slots, *, seed=0):
        new = self._count(y, folds, codes, masks, slot_of_code, n_slots)
        if hasattr(self, "counts_"):
            old = self.counts_
            new[: len(old)] += old
        self.counts_ = new
        return self

    def scores(self, X, slots, folds=None):
        idx = learner_index(slots, folds, self.folds)
        counts = self.counts_[idx]
        total = counts.sum(axis=1)
        empty = total == 0
        counts[empty] = self.counts_[idx[empty] % (self.folds + 1)]
        return (counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)).astype(np.float32)

    def state(self):
        return {"counts": self.counts_}

    def load_state(self, state):
        self.counts_ = np.asarray(state["counts"], dtype=np.float64)
        return self


class KNNTable:
    """Exact k-nearest neighbours (Euclidean, brute force) among the rows of each code.

    The table keeps the training rows once, plus for every slot the indices of its rows.
    Learner (slot, f) searches the slot's rows outside fold f; the full learner all of them.
    """

    kind = "knn"

    def __init__(self, n_classes, folds, *, k=5, **_):
        self.n_classes = n_classes
        self.folds = folds
        self.k = k

    def fit(self, X, y, folds, codes, masks, slot_of_code, n_slots):
        self.X_ = np.ascontiguousarray(X, dtype=np.float32)
        self.y_ = np.asarray(y, dtype=np.int64)
        self.fold_ = np.asarray(folds, dtype=np.int64)
        self.code_ = np.asarray(codes, dtype=np.int64)
        self._index(masks, slot_of_code, n_slots)
        return self

    def _index(self, masks, slot_of_code, n_slots):
        # slots follow code order in a batch fit, not after online growth: concatenate by slot
        groups = sorted(_groups(self.code_, masks, slot_of_code), key=lambda g: g[0])
        self.members_ = np.concatenate([m for _, m in groups])
        sizes = np.zeros(n_slots, np.int64)
        for slot, m in groups:
            sizes[slot] = len(m)
        self.offsets_ = np.concatenate([[0], np.cumsum(sizes)])

    def partial_fit(self, X, y, folds, codes, masks, slot_of_code, n_slots, *, seed=0):
        """Learning is remembering: append the rows and index them again."""
        if not hasattr(self, "X_"):
            return self.fit(X, y, folds, codes, masks, slot_of_code, n_slots)
        self.X_ = np.vstack([self.X_, np.asarray(X, dtype=np.float32)])
        self.y_ = np.concatenate([self.y_, y])
        self.fold_ = np.concatenate([self.fold_, folds])
        self.code_ = np.concatenate([self.code_, codes])
        self._index(masks, slot_of_code, n_slots)
        return self

    def scores(self, X, slots, folds=None):
        X = np.ascontiguousarray(X, dtype=np.float32)
        out = np.zeros((len(X), self.n_classes), dtype=np.float32)
        fold_of_query = np.full(len(X), -1, np.int64) if folds is None else np.asarray(folds, np.int64)
        key = slots.astype(np.int64) * (self.folds + 2) + (fold_of_query + 1)
        order = np.argsort(key, kind="stable")
        cut = np.flatnonzero(np.diff(key[order])) + 1
        for group in np.split(order, cut):
            if len(group) == 0:
                continue
            slot, fold = int(slots[group[0]]), int(fold_of_query[group[0]])
            cand = self.members_[self.offsets_[slot]:self.offsets_[slot + 1]]
            if fold >= 0:
                cand = cand[self.fold_[cand] != fold]
            if len(cand) == 0:
                cand = self.members_[self.offsets_[0]:self.offsets_[1]]
                if fold >= 0:
                    cand = cand[self.fold_[cand] != fold]
            out[group] = self._vote(X[group], cand)
        return out

    def _vote(self, Q, cand, chunk=4096):
        k = min(self.k, len(cand))
        R = self.X_[cand]
        r2 = (R * R).sum(axis=1)
        votes = np.zeros((len(Q), self.n_classes), dtype=np.float32)
        for start in range(0, len(Q), chunk):
            q = Q[start:start + chunk]
            d = r2[None, :] - 2.0 * (q @ R.T)
            nearest = np.argpartition(d, k - 1, axis=1)[:, :k] if k < len(cand) else np.broadcast_to(np.arange(len(cand)), (len(q), len(cand)))
            labels = self.y_[cand[nearest]]
            for c in range(self.n_classes):
                votes[start:start + chunk, c] = (labels == c).sum(axis=1)
        return votes / k

    def state(self):
        return {"X": self.X_, "y": self.y_, "fold": self.fold_, "code": self.code_, "members": self.members_, "offsets": self.offsets_}

    def load_state(self, state):
        self.X_ = np.asarray(state["X"], dtype=np.float32)
        self.y_ = np.asarray(state["y"], dtype=np.int64)
        self.fold_ = np.asarray(state["fold"], dtype=np.int64)
        self.code_ = np.asarray(state["code"], dtype=np.int64)
        self.members_ = np.asarray(state["members"], dtype=np.int64)
        self.offsets_ = np.asarray(state["offsets"], dtype=np.int64)
        return self


TABLES = {"svm": LinearTable, "majority": MajorityTable, "knn": KNNTable}
