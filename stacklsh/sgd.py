"""Online linear SVMs in bulk: one hinge-loss SGD pass over many one-vs-rest learners at once.

scikit-learn's ``SGDClassifier.partial_fit`` costs a Python call per learner and batch; a
table of 256 codes x 6 fold learners made that the whole cost of online learning. Here every
learner is a row of one array, the rows of a batch are grouped by slot (code), and one
compiled kernel, parallel over slots, runs plain SGD for each learner of a slot (its fold
learners and the full one) over the slot's rows:

    w <- (1 - eta * alpha) w + eta * y x   when  y (w . x + b) < 1,   per class (y = +-1)

with scikit-learn's "optimal" step ``eta_t = 1 / (alpha * (t0 + t))`` (``t`` counts the
learner's updates, so a learner resumed from a snapshot goes on where it stopped; ``t0`` at
least ``d / alpha``, so the first steps move a score by about one on standardised rows of d
features, where the heuristic's steps overshoot by hundreds) and the
usual scale trick, so that the decay costs one multiplication per row, not one per weight.
The weights served are the running mean of the iterates (averaged SGD, sampled every
:data:`AVERAGE_EVERY` steps): on Oakland, three passes of plain SGD stop 0.05 below the batch
solver's local accuracy, and the mean closes most of that gap.
"""

from __future__ import annotations

import math

import numpy as np

from stacklsh.arrays import dots_into
from stacklsh.jit import njit, prange, prefetch

#: steps between two samples of the iterate into the average (every step would double the cost)
AVERAGE_EVERY = 4

#: samples of the iterate a code learner's served weights weigh once it has taken more (an
#: exponential window of about AVERAGE_WINDOW * AVERAGE_EVERY steps; ``hinge_sgd_pass``'s
#: ``window``). The mean of a long past moved too slowly for a world that changes: a class
#: added after nine passes over Oakland's training cloud was the label of 8 of am's 1,649
#: vehicle points after learning a cloud of them, 1,345 within this window, and am's old
#: classes held as well (bench.classes_live, in process; the context learner keeps the mean
#: of its whole past, which measured better). The steps still shrink as 1 / t: over a far
#: longer past the iterate itself learns a new class slowly
AVERAGE_WINDOW = 2000

#: how many rows ahead of the one it learns the pass asks the cache for
PREFETCH_AHEAD = 2


def optimal_t0(alpha: float) -> float:
    """The offset of scikit-learn's "optimal" schedule for the hinge loss (Bottou's heuristic)."""
    typw = math.sqrt(1.0 / math.sqrt(alpha))
    return 1.0 / (typw * alpha)  # eta0 = typw: the hinge loss's derivative at -typw is 1


@njit(cache=True, parallel=True, fastmath=True, nogil=True)
def _hinge_pass(coef, intercept, avg_coef, avg_intercept, steps, X, y, row_fold, group_slot, group_starts, group_rows, n_folds, alpha, t0, window):
    # a group is one slot's rows: each row, read once, steps every fold learner of the slot
    # but its own fold's, and the full one, while it is hot in cache (a pass by learner reads
    # each row from memory once per learner, and is bound by memory, not by arithmetic)
    per = n_folds + 1
    n_classes, d = coef.shape[1], coef.shape[2]
    for g in prange(group_slot.shape[0]):
        first = group_slot[g] * per
        scales = np.ones(per)
        ts = steps[first:first + per].copy()
        margins = np.empty(n_classes, np.float32)
        end = group_starts[g + 1]
        for p in range(group_starts[g], end):
            r = group_rows[p]
            if p + PREFETCH_AHEAD < end:  # the rows come in a shuffled order: ask for a later one now
                ahead = group_rows[p + PREFETCH_AHEAD]
                for j in range(0, d, 16):  # one ask per 64-byte line of float32
                    prefetch(X, (ahead, j))
                prefetch(X, (ahead, d - 1))
                prefetch(y, ahead)
                prefetch(row_fold, ahead)
            x = X[r]
            label = y[r]
            own = row_fold[r]
            for f in range(per):
                if f == own and f < n_folds:
                    continue
                L = first + f
                W = coef[L]
                b = intercept[L]
                t = ts[f]
                eta = 1.0 / (alpha * (t0 + t))
                scale = scales[f] * (1.0 - eta * alpha)
                if scale < 1e-6:  # fold the scale back before it underflows
                    for c in range(n_classes):
                        for j in range(d):
                            W[c, j] *= scale
                    scale = 1.0
                # every class's score first, four classes per pass over the row (float32 sums:
                # the rows and weights are float32, and float64 would halve the SIMD lanes)
                dots_into(x, W, margins)
                for c in range(n_classes):
                    sign = 1.0 if label == c else -1.0
                    if sign * (scale * margins[c] + b[c]) < 1.0:
                        step = np.float32(eta * sign / scale)
                        for j in range(d):
                            W[c, j] += step * x[j]
                        b[c] += eta * sign
                t += 1
                # the served weights: the running mean of the iterates, sampled every AVERAGE_EVERY
                # steps, over the last ``window`` samples (exponentially) once there are more
                if t % AVERAGE_EVERY == 0:
                    A = avg_coef[L]
                    a = avg_intercept[L]
                    samples = t // AVERAGE_EVERY
                    mix = 1.0 / (min(samples, window) if window > 0 else samples)
                    mix32, scale32 = np.float32(mix), np.float32(scale)
                    for c in range(n_classes):
                        for j in range(d):
                            A[c, j] += mix32 * (scale32 * W[c, j] - A[c, j])
                        a[c] += mix * (b[c] - a[c])
                scales[f] = scale
                ts[f] = t
        for f in range(per):
            W = coef[first + f]
            for c in range(n_classes):
                for j in range(d):
                    W[c, j] *= scales[f]
            steps[first + f] = ts[f]


def hinge_sgd_pass(coef, intercept, avg_coef, avg_intercept, steps, X, y, row_fold, group_slot, group_starts, group_rows, n_folds, alpha, window=0):
    """One SGD pass, in place, of the learners of the slots ``group_slot`` over their rows.

    Slot ``s`` has ``n_folds + 1`` learners, ``s * (n_folds + 1) + f``: fold learner ``f`` learns
    the slot's rows outside fold ``f``, and the last (the full one) all of them.

    Parameters
    ----------
    coef : float32 ndarray of shape (n_learners, n_classes, d)
        The iterates of SGD.
    intercept : float32 ndarray of shape (n_learners, n_classes)
    avg_coef, avg_intercept : float32 ndarrays of the same shapes
        The running means of the iterates (averaged SGD): the weights to serve.
    steps : int64 ndarray of shape (n_learners,)
        Updates made so far by each learner (the step size follows it).
    X : float32 ndarray of shape (n, d)
    y : int ndarray of shape (n,)
        Class indices 0 .. n_classes - 1.
    row_fold : int ndarray of shape (n,)
        The fold of each row (a negative fold: in no fold, learnt by every learner).
    group_slot, group_starts, group_rows : int ndarrays
        Group ``g`` is slot ``group_slot[g]`` learning rows ``group_rows[group_starts[g]:
        group_starts[g + 1]]``, in that order (shuffle them first). A slot is in one group.
    n_folds : int
    alpha : float
        L2 regularisation (scikit-learn's ``alpha``).
    window : int, default=0
        The served weights are the mean of the iterates (sampled every
        :data:`AVERAGE_EVERY` steps) of a learner's whole past (0), or, once it has taken
        more than ``window`` samples, their exponential mean of weight ``1 / window`` each:
        about the last ``window`` samples (:data:`AVERAGE_WINDOW`).

    Examples
    --------
    >>> X = np.array([[1.0, 0.0], [-1.0, 0.0]] * 50, np.float32)
    >>> y = np.array([1, 0] * 50)
    >>> coef, b, steps = np.zeros((1, 2, 2), np.float32), np.zeros((1, 2), np.float32), np.zeros(1, np.int64)
    >>> avg, avg_b = coef.copy(), b.copy()
    >>> one_group = np.array([0]), np.array([0, 100]), np.arange(100)
    >>> hinge_sgd_pass(coef, b, avg, avg_b, steps, X, y, np.zeros(100, np.int64), *one_group, 0, 1e-3)
    >>> bool(avg[0, 1, 0] > 0 > avg[0, 0, 0]), int(steps[0])
    (True, 100)
    """
    group_slot = np.asarray(group_slot, dtype=np.int64)
    if len(group_slot) == 0:
        return
    per = n_folds + 1
    if group_slot.min() < 0 or (group_slot.max() + 1) * per > coef.shape[0]:
        raise ValueError(f"slots must lie in 0..{coef.shape[0] // per - 1}")
    if len(np.unique(group_slot)) != len(group_slot):
        raise ValueError("a slot may be in one group only (its learners run in one thread)")
    _hinge_pass(
        coef, intercept, avg_coef, avg_intercept, steps, np.ascontiguousarray(X, dtype=np.float32), np.asarray(y, dtype=np.int64),
        np.asarray(row_fold, dtype=np.int64), group_slot, np.asarray(group_starts, dtype=np.int64), np.asarray(group_rows, dtype=np.int64),
        int(n_folds), float(alpha), max(optimal_t0(alpha), X.shape[1] / alpha), int(window),
    )


def fold_moments(moments: np.ndarray, rows: np.ndarray):
    """Add ``rows`` to running moments (count, sum, sum of squares per column; shape (3, k),
    float64, in place) and return the mean and scale (std, 1 where flat) they give now."""
    moments[0] += len(rows)
    moments[1] += rows.sum(axis=0, dtype=np.float64)
    moments[2] += np.einsum("ij,ij->j", rows, rows, dtype=np.float64)
    return moments_scaling(moments)


def moments_scaling(moments: np.ndarray):
    """The mean and scale (std, 1 where flat) of running moments (count, sum, sum of squares)."""
    count = max(float(moments[0, 0]), 1.0)
    mean = moments[1] / count
    std = np.sqrt(np.maximum(moments[2] / count - mean**2, 0.0))
    return mean, np.where(std > 1e-6, std, 1.0).astype(np.float32)


def single_learner_pass(state: dict, X, y, alpha: float, seed) -> None:
    """One averaged-SGD pass of one learner over all of ``X`` (shuffled by ``seed``), in place on
    ``state``: ``coef``/``intercept`` (served means), ``sgd_coef``/``sgd_intercept``, ``steps``."""
    sgd_coef, sgd_intercept = state["sgd_coef"][None].copy(), state["sgd_intercept"][None].copy()
    coef, intercept = state["coef"][None].copy(), state["intercept"][None].copy()
    steps = np.array([state["steps"]], np.int64)
    order = np.random.default_rng(seed).permutation(len(y))
    one_group = np.zeros(1, np.int64), np.array([0, len(y)]), order
    hinge_sgd_pass(sgd_coef, sgd_intercept, coef, intercept, steps, X, y, np.zeros(len(y), np.int64), *one_group, 0, alpha)
    state.update(sgd_coef=sgd_coef[0], sgd_intercept=sgd_intercept[0], coef=coef[0], intercept=intercept[0], steps=int(steps[0]))
