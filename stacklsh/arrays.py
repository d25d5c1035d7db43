"""Checks and row moves of large arrays in compiled code (one parallel pass, no temporary of
the array's size), and the dot products of one row with the rows of a small matrix."""

from __future__ import annotations

import numpy as np

from stacklsh.jit import njit, prange

#: values from which a check runs on every core: below, waking the idle threads (about 50 us
#: each time, as the fleet's processes let them sleep) costs more than the pass
PARALLEL_FROM = 1 << 20


@njit(cache=True, parallel=True, nogil=True)
def _count_non_finite(flat):
    bad = 0
    for i in prange(flat.shape[0]):
        bad += not np.isfinite(flat[i])
    return bad


@njit(cache=True, nogil=True)
def _count_non_finite_serial(flat):
    bad = 0
    for i in range(flat.shape[0]):
        bad += not np.isfinite(flat[i])
    return bad


def all_finite(a: np.ndarray) -> bool:
    """Whether every value of a float array is finite, like ``np.isfinite(a).all()`` without
    its boolean array (a learner checks about 1 KB of rows per point it learns).

    >>> all_finite(np.array([[1.0, 2.0]], np.float32)), all_finite(np.array([1.0, np.nan]))
    (True, False)
    >>> all_finite(np.array([np.inf], np.float16)), all_finite(np.arange(3))
    (False, True)
    """
    a = np.asarray(a)
    if a.dtype.kind != "f":
        return True  # integers are always finite
    if a.dtype.itemsize not in (4, 8):  # float16 and long double: numba compiles neither
        return bool(np.isfinite(a).all())
    flat = np.ascontiguousarray(a).reshape(-1)
    return (_count_non_finite(flat) if flat.size >= PARALLEL_FROM else _count_non_finite_serial(flat)) == 0


@njit(cache=True, nogil=True)
def _rows_outside(X, lo, hi):
    # no fastmath: it may assume no NaN and drop the comparisons that catch them. Serial: a
    # learn message is a few hundred rows (see PARALLEL_FROM)
    outside = 0
    for i in range(X.shape[0]):
        inside = True
        for j in range(X.shape[1]):
            v = X[i, j]
            inside &= (v >= lo[j]) & (v <= hi[j])
        outside += not inside
    return outside


def rows_outside(X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> int:
    """The rows of ``X`` (n x k) with a value outside ``lo[j]`` .. ``hi[j]`` or not finite (NaN
    compares false with both bounds), in one pass with no temporary: numpy's
    ``~((X >= lo) & (X <= hi)).all(axis=1)`` makes three boolean arrays of the rows' size.

    >>> lo, hi = np.zeros(2, np.float32), np.ones(2, np.float32)
    >>> rows_outside(np.array([[0.5, 1.0], [0.5, 2.0], [np.nan, 0.5]], np.float32), lo, hi)
    2
    """
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] != len(lo) or len(hi) != len(lo):
        raise ValueError(f"rows must be n x {len(lo)}, got {list(X.shape)}")
    if X.dtype not in (np.float32, np.float64):  # float16 (a message may carry it), integers: numba compiles one kernel a dtype
        return int((~((X >= lo) & (X <= hi)).all(axis=1)).sum())
    X = np.ascontiguousarray(X)
    return int(_rows_outside(X, np.ascontiguousarray(lo, X.dtype), np.ascontiguousarray(hi, X.dtype)))


@njit(cache=True, parallel=True, nogil=True)
def _argmax_rows(scores, out):
    for i in prange(scores.shape[0]):
        best, top = 0, scores[i, 0]  # the best score kept, not read again: 5x faster
        for c in range(1, scores.shape[1]):
            if scores[i, c] > top:  # the first of equal maxima, as numpy's argmax
                best, top = c, scores[i, c]
        out[i] = best


def argmax_rows(scores: np.ndarray, dtype=np.int64) -> np.ndarray:
    """numpy's ``scores.argmax(axis=1)`` (the first of equal maxima) as ``dtype``, in parallel:
    numpy's pass over rows of a few classes took 2.1 ms of a 100k scan's labels, this one 0.3 ms.

    >>> argmax_rows(np.array([[0.0, 2.0, 1.0], [3.0, 3.0, 0.0]], np.float32), np.uint8).tolist()
    [1, 0]
    """
    scores = np.asarray(scores)
    if scores.ndim != 2 or scores.shape[1] == 0:
        raise ValueError(f"argmax_rows takes n x c scores, c > 0, got {list(scores.shape)}")
    out = np.empty(len(scores), dtype=dtype)
    _argmax_rows(scores, out)
    return out


@njit(cache=True, nogil=True)
def _column_ranges(X):
    lo, hi = X[0].copy(), X[0].copy()
    for i in range(1, X.shape[0]):
        for j in range(X.shape[1]):
            v = X[i, j]
            lo[j] = min(lo[j], v)
            hi[j] = max(hi[j], v)
    return lo, hi


def column_ranges(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The least and the greatest value of every column of a float32 or float64 ``X`` (n x k,
    n > 0, finite), in one serial pass: numpy's ``min(axis=0)`` reduces an (n, 3) cloud with a
    stride down its long axis, 3.8 ms for 100k points (``np.ptp``, 7.7 ms) where this pass
    takes 0.5 ms.

    >>> lo, hi = column_ranges(np.array([[0.0, 5.0], [2.0, -1.0], [1.0, 3.0]], np.float32))
    >>> lo.tolist(), hi.tolist()
    ([0.0, -1.0], [2.0, 5.0])
    """
    X = np.asarray(X)
    if X.ndim != 2 or len(X) == 0 or X.dtype not in (np.float32, np.float64):
        raise ValueError(f"column_ranges takes a non-empty n x k float32 or float64 array, got {X.dtype} {list(X.shape)}")
    return _column_ranges(np.ascontiguousarray(X))


class KeptRows:
    """A float32 buffer of rows kept from one use to the next: a fresh array of tens of MB
    faults its pages in anew each time (about 100 ms for 100 MB).

    >>> kept = KeptRows()
    >>> a, b = kept.rows(4, 3), kept.rows(2, 3)
    >>> b.shape, bool(np.shares_memory(a, b))
    ((2, 3), True)
    """

    def __init__(self):
        self._buffer = np.zeros((0, 0), np.float32)

    def rows(self, n: int, d: int) -> np.ndarray:
        """The buffer's first ``n`` rows of ``d`` (a new, larger buffer when it is too small)."""
        if self._buffer.shape[0] < n or self._buffer.shape[1] != d:
            self._buffer = np.empty((n, d), np.float32)
        return self._buffer[:n]


@njit(cache=True, parallel=True, nogil=True)
def gather_rows(out, rows, row_of, add=False):
    """``out[i] = rows[row_of[i]]`` (``+=`` with ``add``) for every row of ``out``, in
    parallel and into any 2-d view (a column slice of a wider array too): per-voxel values
    handed to the voxels' points, where ``np.take`` is serial and fancy indexing copies."""
    for i in prange(out.shape[0]):
        r = row_of[i]
        for c in range(rows.shape[1]):
            if add:
                out[i, c] += rows[r, c]
            else:
                out[i, c] = rows[r, c]


@njit(cache=True, parallel=True, nogil=True)
def scatter_rows(out, rows, row_at):
    """``out[row_at[i]] = rows[i]`` for every row of ``rows``, in parallel (``row_at`` a
    permutation): rows computed in a working order put back in the caller's."""
    for i in prange(rows.shape[0]):
        r = row_at[i]
        for c in range(rows.shape[1]):
            out[r, c] = rows[i, c]


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def dot_four(x, M, k):
    """The dot products of rows ``k`` to ``k + 3`` of ``M`` with ``x``, in one pass over ``x``:
    four independent sums share each load of ``x`` (scoring 378-wide rows against 18 weight
    rows: 13% faster than one pass a row)."""
    s0 = s1 = s2 = s3 = np.float32(0.0)
    for j in range(x.shape[0]):
        xj = x[j]
        s0 += M[k, j] * xj
        s1 += M[k + 1, j] * xj
        s2 += M[k + 2, j] * xj
        s3 += M[k + 3, j] * xj
    return s0, s1, s2, s3


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def dot_five(x, M, k):
    """The dot products of rows ``k`` to ``k + 4`` of ``M`` with ``x``, in one pass over ``x``
    (five classes' scores of a 124-wide row: 27 ns, where a pass of four and one of one took 50)."""
    s0 = s1 = s2 = s3 = s4 = np.float32(0.0)
    for j in range(x.shape[0]):
        xj = x[j]
        s0 += M[k, j] * xj
        s1 += M[k + 1, j] * xj
        s2 += M[k + 2, j] * xj
        s3 += M[k + 3, j] * xj
        s4 += M[k + 4, j] * xj
    return s0, s1, s2, s3, s4


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def dot_one(x, M, k):
    """The dot product of row ``k`` of ``M`` with ``x``."""
    s = np.float32(0.0)
    for j in range(x.shape[0]):
        s += M[k, j] * x[j]
    return s


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def dots_into(x, M, out):
    """``out[k] = M[k] . x`` for every row of ``M``, four rows per pass over ``x`` (five in
    the last pass where five are left: the same sums, in one pass where two took twice as long)."""
    k, rows = 0, M.shape[0]
    while k + 4 <= rows and k + 5 != rows:
        out[k], out[k + 1], out[k + 2], out[k + 3] = dot_four(x, M, k)
        k += 4
    if k + 5 == rows:
        out[k], out[k + 1], out[k + 2], out[k + 3], out[k + 4] = dot_five(x, M, k)
        k += 5
    while k < rows:
        out[k] = dot_one(x, M, k)
        k += 1
