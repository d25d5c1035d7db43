"""Checks and row moves of large arrays in compiled code (one parallel pass, no temporary of
the array's size), and the dot products of one row with the rows of a small matrix."""

from __future__ import annotations

import numpy as np
from stacklsh.jit import njit, prange


@njit(cache=True, parallel=True, nogil=True)
def _count_non_finite(flat):
    bad = 0
    for i in prange(flat.shape[0]):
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
    return _count_non_finite(np.ascontiguousarray(a).reshape(-1)) == 0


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
def dot_one(x, M, k):
    """The dot product of row ``k`` of ``M`` with ``x``."""
    s = np.float32(0.0)
    for j in range(x.shape[0]):
        s += M[k, j] * x[j]
    return s


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def dots_into(x, M, out):
    """``out[k] = M[k] . x`` for every row of ``M``, four rows per pass over ``x``."""
    k, rows = 0, M.shape[0]
    while k + 4 <= rows:
        out[k], out[k + 1], out[k + 2], out[k + 3] = dot_four(x, M, k)
        k += 4
    while k < rows:
        out[k] = dot_one(x, M, k)
        k += 1
