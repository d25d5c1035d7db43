"""Batch linear SVMs in bulk: liblinear's dual coordinate descent, many learners at once.

A batch fit used to hand each of its learners to scikit-learn's ``LinearSVC``: a Python call,
a float64 copy of the learner's rows and a single-threaded solve per local learner (a table
of 257 codes x 6 folds), then one solve over every labelled row for the final classifier,
whose time grew with rows x classes on one core (two KITTI scans: most of nine minutes).
Here one compiled kernel solves them all, in parallel, from the rows where they lie (a
learner's rows are indices into one array, never copied).

Each learner is one-vs-rest over the classes present in its rows, each class the problem
liblinear's ``LinearSVC`` solves (L2-regularised squared hinge, the intercept a feature of 1,
regularised like the weights):

    min_w  1/2 |w|^2 + sum_i C_i max(0, 1 - y_i (w . x_i + b))^2

by coordinate descent on its dual (Hsieh et al., ICML 2008; liblinear's
``solve_l2r_l1l2_svc``, its shrinking included): a pass visits the rows in a shuffled order
and moves each row's dual variable to its optimum, the others fixed; a variable at 0 whose
margin is safe leaves the active set (most rows of a context are far from most classes'
boundaries, so the passes soon cost a fraction of the rows). A class stops when the
projected gradients of a pass over every row span ``tol`` or less (liblinear's criterion)
or after ``max_epochs`` passes. The classes of a learner step together: each row, read once
a pass, is scored for all those that still need it while it is in cache.

A *group* of rows (a code's Hamming ball) has ``n_folds + 1`` learners: the full one, on
every row, solved first, then fold learner ``f`` on the rows outside fold ``f``, which starts
from the full learner's answer less its fold's rows (their dual variables set to 0): a
feasible point near its optimum, so it needs a few passes where a cold start needs many.

A group's class of more than ``class_rows`` rows is thinned to an even sample of about that
many, each row of it standing for ``count / kept`` rows by its cost (:func:`fit_svms`): the
same problem in expectation, in a time that no longer grows with the rows.

Work items (a group, or a group's single class for one large group: the final classifier)
are spread over ``n_threads`` threads, the largest first, before the kernel starts; every
learner shuffles by a generator of its own, so the answer is the same on any number of
threads.
"""

from __future__ import annotations

import numpy as np

from stacklsh.arrays import dot_one, dots_into
from stacklsh.jit import get_num_threads, njit, prange, prefetch
from stacklsh.sampling import GOLDEN_GAMMA, splitmix64

#: liblinear's stopping tolerance on the span of the projected gradients of a pass (its default
#: for the dual solvers; scikit-learn's 1e-4 solves far past what the labels need)
TOL = 0.1

#: the most passes over a learner's rows: the labels settle long before liblinear's bound on the
#: gradients does (KITTI's context: the same training labels after 20 passes as after 200)
MAX_EPOCHS = 30

#: the most passes of a fold learner of a fit with a pass budget (``learner_passes`` of
#: :class:`~stacklsh.stacked.StackedLSH`), which starts from the full learner's answer less its
#: fold's rows: two passes label as well as the full learner's five (Oakland's test cloud and
#: KITTI's held-out scan within 0.001), the local learners of two KITTI scans in 2/3 the time
FOLD_EPOCHS = 2


def batch_passes(learner_passes: int | None, *, fold: bool = False) -> int:
    """The most passes of a batch fit's learner (``fold``: of a fold learner) under a model's
    ``learner_passes`` (None: :data:`MAX_EPOCHS`).

    >>> batch_passes(None), batch_passes(5), batch_passes(5, fold=True)
    (30, 5, 2)
    """
    if learner_passes is None:
        return MAX_EPOCHS
    return min(learner_passes, FOLD_EPOCHS) if fold else learner_passes


#: how many rows ahead of the one it steps the pass asks the cache for
PREFETCH_AHEAD = 2

#: a bound past any projected gradient: fastmath kernels assume no infinities
_BIG = 1e30


@njit(cache=True, nogil=True, inline="always")
def _next_random(state):
    # xorshift64*: the shuffles' generator, one per learner (not per thread)
    state ^= state >> np.uint64(12)
    state ^= state << np.uint64(25)
    state ^= state >> np.uint64(27)
    return state, state * np.uint64(0x2545F4914F6CDD1D)


@njit(cache=True, nogil=True, fastmath=True)
def _descend(X, y, rows, members, classes, diag, qd, alpha, W, b, tol, max_epochs, state):
    # dual coordinate descent of one learner, its classes in step, over rows[members]:
    # alpha[i, c] is row i's dual variable for class classes[c] against the rest, and W, b
    # hold sum_i alpha y x (so a warm start passes both, consistent). liblinear's shrinking,
    # per row and class: a variable at 0 whose gradient is past the class's largest projected
    # gradient of the pass before leaves the class's active set, until that set has converged,
    # when every row is checked again; a row no class needs leaves the pass.
    n, m, d = len(members), len(classes), X.shape[1]
    order = members.copy()
    margins = np.empty(m, np.float32)
    live = np.ones(m, np.bool_)
    n_live = m
    active = np.zeros((len(alpha), m), np.bool_)
    row_active = np.zeros(len(alpha), np.int64)
    for i in members:
        active[i] = True
        row_active[i] = m
    class_active = np.full(m, n)
    n_rows = n
    pg_max, pg_min = np.empty(m), np.empty(m)
    pg_max_old, pg_min_old = np.full(m, _BIG), np.full(m, -_BIG)
    for _ in range(max_epochs):
        for i in range(n_rows - 1, 0, -1):  # Fisher-Yates
            state, draw = _next_random(state)
            k = np.int64(draw % np.uint64(i + 1))
            order[i], order[k] = order[k], order[i]
        for c in range(m):
            pg_max[c], pg_min[c] = -_BIG, _BIG
        p = 0
        while p < n_rows:
            i = order[p]
            if row_active[i] == 0:  # no class needs it: out of the pass
                n_rows -= 1
                order[p], order[n_rows] = order[n_rows], order[p]
                continue
            if p + PREFETCH_AHEAD < n_rows:  # the rows come in a shuffled order: ask for a later one now
                ahead = rows[order[p + PREFETCH_AHEAD]]
                for j in range(0, d, 16):  # one ask per 64-byte line of float32
                    prefetch(X, (ahead, j))
                prefetch(X, (ahead, d - 1))
            r = rows[i]
            x = X[r]
            label = y[r]
            if 2 * row_active[i] >= m:  # most classes: their scores four at a time
                dots_into(x, W, margins)
            else:
                for c in range(m):
                    if active[i, c]:
                        margins[c] = dot_one(x, W, c)
            for c in range(m):
                if not active[i, c]:
                    continue
                sign = np.float32(1.0) if label == classes[c] else np.float32(-1.0)
                a = alpha[i, c]
                grad = sign * (margins[c] + b[c]) - np.float32(1.0) + diag[i] * a
                if a == 0.0:
                    if grad > pg_max_old[c]:  # shrunk: surely 0 at the optimum
                        active[i, c] = False
                        row_active[i] -= 1
                        class_active[c] -= 1
                        continue
                    projected = min(grad, np.float32(0.0))
                else:
                    projected = grad
                pg_max[c] = max(pg_max[c], projected)
                pg_min[c] = min(pg_min[c], projected)
                if abs(projected) > 1e-12:
                    new = max(a - grad / qd[i], np.float32(0.0))
                    step = (new - a) * sign
                    alpha[i, c] = new
                    for j in range(d):
                        W[c, j] += step * x[j]
                    b[c] += step
            p += 1
        for c in range(m):
            if not live[c]:
                continue
            if pg_max[c] - pg_min[c] > tol:
                pg_max_old[c] = pg_max[c] if pg_max[c] > 0.0 else _BIG
                pg_min_old[c] = pg_min[c] if pg_min[c] < 0.0 else -_BIG
            elif class_active[c] == n:  # converged over every row: done
                live[c] = False
                n_live -= 1
                for i in members:
                    if active[i, c]:
                        active[i, c] = False
                        row_active[i] -= 1
            else:  # converged over its active rows: every row again
                for i in members:
                    if not active[i, c]:
                        active[i, c] = True
                        row_active[i] += 1
                class_active[c] = n
                pg_max_old[c], pg_min_old[c] = _BIG, -_BIG
                n_rows = n
        if n_live == 0:
            break


@njit(cache=True, nogil=True)
def _learner_state(seed, group, learner):
    state = np.uint64(seed) * np.uint64(0x5851F42D4C957F2D) + np.uint64(group * 1000003 + learner + 1)
    return state if state != 0 else np.uint64(1)  # xorshift's one fixed point


@njit(cache=True, nogil=True)
def _solve_group(X, y, group_starts, group_rows, row_fold, learner_C, g, lo, hi, absent, tol, max_epochs, fold_epochs, seed, coef, intercept, n_seen):
    # group g's learners, for its classes lo..hi-1: the full one (last), then each fold learner
    # from the full one's answer
    per, n_classes, d = coef.shape[1], coef.shape[2], coef.shape[3]
    n_folds = per - 1
    rows = group_rows[group_starts[g]:group_starts[g + 1]]
    n = len(rows)
    counts = np.zeros((per, n_classes), np.int64)  # each learner's rows of each class
    for i in range(n):
        label = y[rows[i]]
        counts[n_folds, label] += 1
        for f in range(n_folds):
            if row_fold[rows[i]] != f:
                counts[f, label] += 1
    if lo == 0:
        for f in range(per):
            seen = 0
            for c in range(n_classes):
                seen += counts[f, c]
            n_seen[g, f] = seen
    m = 0
    for c in range(lo, hi):
        if counts[n_folds, c] > 0:
            m += 1
    classes = np.empty(m, np.int64)
    m = 0
    for c in range(lo, hi):
        if counts[n_folds, c] > 0:
            classes[m] = c
            m += 1
    if m > 0:
        sq = np.empty(n, np.float32)  # |x|^2 + 1: the intercept's feature
        for i in range(n):
            x = X[rows[i]]
            s = np.float32(1.0)
            for j in range(d):
                s += x[j] * x[j]
            sq[i] = s
        diag = np.empty(n, np.float32)
        qd = np.empty(n, np.float32)
        W_full = np.zeros((m, d), np.float32)
        b_full = np.zeros(m, np.float32)
        alpha_full = np.zeros((n, m), np.float32)
        for learner in range(n_folds, -1, -1):  # the full learner first
            if learner == n_folds:
                members = np.arange(n)
                W, b, alpha = W_full, b_full, alpha_full
            else:
                members = np.empty(counts[learner].sum(), np.int64)
                k = 0
                for i in range(n):
                    if row_fold[rows[i]] != learner:
                        members[k] = i
                        k += 1
                W, b, alpha = W_full.copy(), b_full.copy(), alpha_full.copy()
                for i in range(n):  # the fold's rows leave the full answer
                    if row_fold[rows[i]] == learner:
                        x = X[rows[i]]
                        label = y[rows[i]]
                        for c in range(m):
                            a = alpha[i, c]
                            if a > 0.0:
                                step = a if label == classes[c] else -a
                                for j in range(d):
                                    W[c, j] -= step * x[j]
                                b[c] -= step
                                alpha[i, c] = 0.0
            if len(members) == 0:
                continue
            for i in range(n):  # the squared hinge's dual: 1 / (2 C_i) on each row's own variable
                diag[i] = 0.5 / learner_C[g, learner, y[rows[i]]]
                qd[i] = sq[i] + diag[i]
            _descend(X, y, rows, members, classes, diag, qd, alpha, W, b, tol, max_epochs if learner == n_folds else fold_epochs, _learner_state(seed, g, learner))
            for c in range(m):
                for j in range(d):
                    coef[g, learner, classes[c], j] = W[c, j]
                intercept[g, learner, classes[c]] = b[c]
    for learner in range(per):  # a class absent from a learner's rows: no weights, "surely not"; one class alone: "surely"
        n_present = 0
        for c in range(n_classes):
            if counts[learner, c] > 0:
                n_present += 1
        for c in range(lo, hi):
            if counts[learner, c] == 0 or n_present < 2:
                for j in range(d):
                    coef[g, learner, c, j] = 0.0
                intercept[g, learner, c] = 1.0 if counts[learner, c] > 0 else absent


@njit(cache=True, parallel=True, nogil=True)
def _solve(X, y, group_starts, group_rows, row_fold, learner_C, item_group, item_lo, item_hi, bucket_starts, absent, tol, max_epochs, fold_epochs, seed, coef, intercept, n_seen):
    # a bucket is one thread's work items, balanced before the call: as many buckets as threads
    for t in prange(bucket_starts.shape[0] - 1):
        for w in range(bucket_starts[t], bucket_starts[t + 1]):
            _solve_group(X, y, group_starts, group_rows, row_fold, learner_C, item_group[w], item_lo[w], item_hi[w],
                         absent, tol, max_epochs, fold_epochs, seed, coef, intercept, n_seen)


def _buckets(costs: np.ndarray, n_buckets: int) -> tuple[np.ndarray, np.ndarray]:
    """Work items by bucket, largest first, each to the least loaded bucket (LPT): the order of
    the items and where each bucket starts in it."""
    load = np.zeros(n_buckets)
    bucket = np.empty(len(costs), np.int64)
    for w in np.argsort(-costs, kind="stable"):
        bucket[w] = b = int(np.argmin(load))
        load[b] += costs[w]
    order = np.argsort(bucket, kind="stable")
    return order, np.searchsorted(bucket[order], np.arange(n_buckets + 1))


@njit(cache=True, inline="always")
def _row_draw(seed, group, row):
    # splitmix64 of the group and the row: a uniform draw in [0, 1), the same on every run
    h = splitmix64((np.uint64(group) << np.uint64(40)) ^ np.uint64(row) ^ (np.uint64(seed) * np.uint64(GOLDEN_GAMMA)))
    return np.float64(h >> np.uint64(11)) / 9007199254740992.0


@njit(cache=True, inline="always")
def thinning_keeps(seed, group, row, count, class_rows):
    """Whether the thinning of :func:`thin_groups` keeps row ``row`` of group ``group``, its
    class holding ``count`` rows there: every row of a class of ``class_rows`` or fewer, else
    each with probability ``class_rows / count`` (a seeded draw of the group and the row)."""
    return count <= class_rows or _row_draw(seed, group, row) * count < class_rows


@njit(cache=True, nogil=True)
def _thin_groups(y, group_starts, group_rows, row_fold, n_classes, n_folds, class_rows, seed):
    n_groups = len(group_starts) - 1
    counts = np.zeros((n_groups, n_classes), np.int64)
    seen = np.zeros((n_groups, n_folds + 1), np.int64)
    for g in range(n_groups):
        size = group_starts[g + 1] - group_starts[g]
        for k in range(group_starts[g], group_starts[g + 1]):
            counts[g, y[group_rows[k]]] += 1
            if n_folds:
                seen[g, row_fold[group_rows[k]]] -= 1  # fold learner f: the group less fold f's rows
        for f in range(n_folds + 1):
            seen[g, f] += size
    kept = np.zeros((n_groups, n_classes), np.int64)
    starts = np.zeros(n_groups + 1, np.int64)
    rows = np.empty(len(group_rows), np.int64)
    n = 0
    for g in range(n_groups):
        for k in range(group_starts[g], group_starts[g + 1]):
            r = group_rows[k]
            c = y[r]
            if thinning_keeps(seed, g, r, counts[g, c], class_rows):
                rows[n] = r
                n += 1
                kept[g, c] += 1
        starts[g + 1] = n
    weights = np.ones((n_groups, n_classes))
    for g in range(n_groups):
        for c in range(n_classes):
            if kept[g, c] > 0:
                weights[g, c] = counts[g, c] / kept[g, c]
    return starts, rows[:n].copy(), weights, seen


def thin_groups(y, group_starts, group_rows, row_fold, n_classes: int, n_folds: int, class_rows: int, seed: int):
    """Thin each group's rows of each class to about ``class_rows``: a class of ``count`` rows
    in a group keeps each with probability ``class_rows / count`` (a seeded hash of the group
    and the row), and its kept rows weigh ``count / kept``, so a cost summed over the sample
    stands for the cost over every row of the group, in expectation.

    Returns (starts, rows, weights, seen): group ``g`` keeps ``rows[starts[g]:starts[g + 1]]``
    (in their order); ``weights[g, c]`` is the weight of its class ``c`` (1 where nothing was
    thinned); ``seen[g, f]`` the rows, before thinning, of its learner ``f`` (fold learner
    ``f < n_folds``: those outside fold ``f``; ``n_folds``: all of them).

    Examples
    --------
    >>> y = np.array([0] * 1000 + [1] * 10)
    >>> starts, rows, weights, seen = thin_groups(y, np.array([0, 1010]), np.arange(1010), np.zeros(1010, np.int64), 2, 0, 100, seed=0)
    >>> 80 < int((y[rows] == 0).sum()) < 120, int((y[rows] == 1).sum()), float(weights[0, 1]), seen.tolist()
    (True, 10, 1.0, [[1010]])
    >>> round(float(weights[0, 0]) * int((y[rows] == 0).sum()))  # the weighted sample counts the class
    1000
    """
    return _thin_groups(np.asarray(y, np.int64), np.asarray(group_starts, np.int64), np.asarray(group_rows, np.int64),
                        np.asarray(row_fold, np.int64), n_classes, n_folds, class_rows, seed)


def class_weights(y_learner: np.ndarray, n_classes: int, class_weight) -> np.ndarray:
    """The weight of each class in one learner's labels ``y_learner``: ones, or with
    ``"balanced"`` scikit-learn's ``n / (n_present * count)`` (1 for a class absent)."""
    return count_weights(np.bincount(y_learner, minlength=n_classes), class_weight)


def count_weights(counts: np.ndarray, class_weight) -> np.ndarray:
    """:func:`class_weights` from a learner's rows of each class, ``counts``."""
    counts = np.asarray(counts, np.float64)
    if class_weight is None:
        return np.ones(len(counts))
    if class_weight != "balanced":
        raise ValueError(f"class_weight must be None or 'balanced', got {class_weight!r}")
    present = counts > 0
    weights = np.ones(len(counts))
    weights[present] = counts.sum() / (present.sum() * counts[present])
    return weights


def fit_svms(X, y, group_starts, group_rows, n_classes: int, C, *, row_fold=None, n_folds: int = 0, class_weight=None,
             absent: float = -1.0, tol: float = TOL, max_epochs: int = MAX_EPOCHS, fold_epochs: int | None = None, seed: int = 0, n_threads: int = 1, split_classes: bool = False,
             class_rows: int | None = None, thinned=None):
    """Fit the linear SVMs (one-vs-rest over the classes present in their rows) of every group
    of rows: group ``g`` is the rows ``group_rows[group_starts[g]:group_starts[g + 1]]``, and
    its learner ``f < n_folds`` learns those outside fold ``f`` (``row_fold``), learner
    ``n_folds`` (the full one) all of them.

    Parameters
    ----------
    X : float32 ndarray of shape (n, d)
    y : int ndarray of shape (n,)
        Class indices 0 .. n_classes - 1.
    group_starts, group_rows : int ndarrays
    n_classes : int
    C : float
        The cost of a row's squared hinge (liblinear's C), times its class's weight.
    row_fold : int ndarray of shape (n,), optional
        Each row's fold in 0 .. n_folds - 1 (needed with folds).
    n_folds : int
    class_weight : None or "balanced"
        Per learner, from the labels of its rows (:func:`class_weights`).
    absent : float
        The intercept of a class absent from a learner's rows (its weights are zero). A class
        alone in a learner's rows gets an intercept of 1.
    tol, max_epochs : float, int
        When a class stops: see the module's docstring.
    fold_epochs : int or None
        The most passes of a fold learner, which starts near its optimum (the module's
        docstring); None: ``max_epochs``.
    seed : int
        Seeds the shuffles (a generator per learner).
    n_threads : int
        Threads to solve on (at most numba's).
    split_classes : bool
        Each class of each group a work item of its own, spread over the threads (a single
        group of many rows: the final classifier); else each group is one work item.
    class_rows : int or None
        Most rows of a class a group's learners solve on: above it, an even sample of about
        that many, each costing ``count / kept`` times more (:func:`thin_groups`),
        so the learner solves the problem of every row in expectation, in a time bounded by
        the classes and the bound, not the rows. None: every row. ``n_seen`` counts them all.
    thinned : (weights, counts), optional
        The groups come thinned already (:func:`~stacklsh.local.thinned_slot_groups`, which
        never writes the rows of the groups whole): ``weights[g, c]`` is what each kept row
        of group ``g``'s class ``c`` costs, ``counts[g, f, c]`` learner ``f``'s rows of
        class ``c`` before the thinning. Not with ``class_rows``.

    Returns
    -------
    coef : float32 ndarray of shape (n_groups, n_folds + 1, n_classes, d)
    intercept : float32 ndarray of shape (n_groups, n_folds + 1, n_classes)
    n_seen : int64 ndarray of shape (n_groups, n_folds + 1)
        The rows each learner learned.

    Examples
    --------
    >>> X = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]] * 30, np.float32)
    >>> y = np.array([0, 1, 2] * 30)
    >>> coef, b, seen = fit_svms(X, y, np.array([0, 90]), np.arange(90), 4, 1.0, absent=-10.0)
    >>> (X[:3] @ coef[0, 0].T + b[0, 0]).argmax(axis=1).tolist(), float(b[0, 0, 3]), int(seen[0, 0])
    ([0, 1, 2], -10.0, 90)
    """
    X = np.ascontiguousarray(X, dtype=np.float32)
    y = np.ascontiguousarray(y, dtype=np.int64)
    group_starts = np.ascontiguousarray(group_starts, dtype=np.int64)
    group_rows = np.ascontiguousarray(group_rows, dtype=np.int64)
    n_groups = len(group_starts) - 1
    if X.ndim != 2 or y.shape != (len(X),):
        raise ValueError(f"X must be (n, d) and y (n,), got {X.shape} and {y.shape}")
    if len(y) and (y.min() < 0 or y.max() >= n_classes):
        raise ValueError(f"labels must be class indices in 0..{n_classes - 1}")
    if n_groups < 0 or (np.diff(group_starts) < 0).any() or (n_groups and (group_starts[0] != 0 or group_starts[-1] != len(group_rows))):
        raise ValueError(f"group_starts must rise from 0 to the {len(group_rows)} group rows")
    if len(group_rows) and (group_rows.min() < 0 or group_rows.max() >= len(X)):
        raise ValueError(f"group rows must lie in 0..{len(X) - 1}")
    if n_folds:
        if row_fold is None or np.shape(row_fold) != (len(X),):
            raise ValueError(f"{n_folds} folds need row_fold, one fold a row")
        row_fold = np.ascontiguousarray(row_fold, dtype=np.int64)
        if len(row_fold) and (row_fold.min() < 0 or row_fold.max() >= n_folds):
            raise ValueError(f"row folds must lie in 0..{n_folds - 1}")
    else:
        row_fold = np.zeros(len(X), np.int64)
    if not C > 0:
        raise ValueError(f"C must be > 0, got {C!r}")
    if n_threads < 1:
        raise ValueError(f"n_threads must be >= 1, got {n_threads!r}")
    per = n_folds + 1
    learner_C = np.full((n_groups, per, n_classes), float(C))
    if thinned is not None:
        if class_rows is not None:
            raise ValueError("give class_rows or groups thinned already, not both")
        weights, counts = (np.asarray(a) for a in thinned)
        if weights.shape != (n_groups, n_classes) or counts.shape != (n_groups, per, n_classes):
            raise ValueError(f"thinned groups need weights of shape {(n_groups, n_classes)} and counts of {(n_groups, per, n_classes)}, got {weights.shape} and {counts.shape}")
        if class_weight is not None:
            for g in range(n_groups):
                for f in range(per):
                    learner_C[g, f] *= count_weights(counts[g, f], class_weight)
        learner_C *= weights[:, None, :]
        every_row_seen = counts.sum(axis=2).astype(np.int64)
    elif class_weight is not None:
        for g in range(n_groups):
            members = group_rows[group_starts[g]:group_starts[g + 1]]
            for f in range(per):
                own = members if f == n_folds else members[row_fold[members] != f]
                learner_C[g, f] *= class_weights(y[own], n_classes, class_weight)
    if class_rows is not None:
        if class_rows < 1:
            raise ValueError(f"class_rows must be >= 1 or None, got {class_rows!r}")
        group_starts, group_rows, weights, every_row_seen = thin_groups(y, group_starts, group_rows, row_fold, n_classes, n_folds, class_rows, seed)
        learner_C *= weights[:, None, :]
    sizes = np.diff(group_starts).astype(np.float64)
    threads = max(1, min(int(n_threads), get_num_threads()))
    if split_classes:
        item_group = np.repeat(np.arange(n_groups, dtype=np.int64), n_classes)
        item_lo = np.tile(np.arange(n_classes, dtype=np.int64), n_groups)
        item_hi = item_lo + 1
        present = np.zeros((n_groups, n_classes), bool)
        for g in range(n_groups):
            present[g, y[group_rows[group_starts[g]:group_starts[g + 1]]]] = True
        costs = sizes[item_group] * np.where(present.ravel(), 1.0, 1e-3)  # an absent class only counts the rows
    else:
        item_group = np.arange(n_groups, dtype=np.int64)
        item_lo, item_hi = np.zeros(n_groups, np.int64), np.full(n_groups, n_classes, np.int64)
        costs = sizes
    order, bucket_starts = _buckets(costs, threads)
    coef = np.zeros((n_groups, per, n_classes, X.shape[1]), np.float32)
    intercept = np.full((n_groups, per, n_classes), np.float32(absent))
    n_seen = np.zeros((n_groups, per), np.int64)
    if n_groups:
        _solve(X, y, group_starts, group_rows, row_fold, learner_C, item_group[order], item_lo[order], item_hi[order], bucket_starts,
               np.float32(absent), float(tol), int(max_epochs), int(max_epochs if fold_epochs is None else fold_epochs), int(seed), coef, intercept, n_seen)
    if class_rows is not None or thinned is not None:  # a thinned learner stands for every row of its group
        n_seen = every_row_seen
    return coef, intercept, n_seen
