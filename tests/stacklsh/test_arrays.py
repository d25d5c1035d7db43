"""Compiled passes over large arrays (stacklsh.arrays) against numpy."""

import numpy as np
import pytest
from numba import njit

from stacklsh.arrays import dots_into


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(1, 3), (1000, 3), (50, 7)])
def test_column_ranges_are_numpys_least_and_greatest_of_each_column(dtype, shape):
    from stacklsh.arrays import column_ranges

    X = np.random.default_rng(1).normal(0.0, 100.0, shape).astype(dtype)
    for view in (X, np.asfortranarray(X), X[::-1]):
        lo, hi = column_ranges(view)
        assert lo.dtype == hi.dtype == dtype
        assert np.array_equal(lo, X.min(axis=0)) and np.array_equal(hi, X.max(axis=0))
    for bad in (np.zeros((0, 3), dtype), np.zeros(3, dtype), np.zeros((4, 3), np.int64)):
        with pytest.raises(ValueError, match="non-empty n x k float32 or float64"):
            column_ranges(bad)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_argmax_rows_is_numpys_argmax_of_each_row_ties_to_the_first(dtype):
    from stacklsh.arrays import argmax_rows

    rng = np.random.default_rng(2)
    scores = rng.integers(0, 3, (5000, 5)).astype(dtype)  # many ties: the first of equal maxima wins
    for view in (scores, np.asfortranarray(scores), scores[::3]):
        want = view.argmax(axis=1)
        assert np.array_equal(argmax_rows(view), want) and argmax_rows(view).dtype == np.int64
        assert np.array_equal(argmax_rows(view, np.uint8), want) and argmax_rows(view, np.uint8).dtype == np.uint8
    assert argmax_rows(np.zeros((0, 5), dtype)).shape == (0,)
    for bad in (np.zeros(5, dtype), np.zeros((4, 0), dtype)):
        with pytest.raises(ValueError, match="n x c scores"):
            argmax_rows(bad)


@njit(cache=False)
def _dots(x, M):
    out = np.empty(M.shape[0], np.float32)
    dots_into(x, M, out)
    return out


@pytest.mark.parametrize("rows", range(1, 11))
def test_dots_into_is_every_rows_dot_product_whatever_the_row_count(rows):
    rng = np.random.default_rng(rows)
    x = rng.normal(size=124).astype(np.float32)
    M = rng.normal(size=(rows, 124)).astype(np.float32)
    assert np.allclose(_dots(x, M), M.astype(np.float64) @ x.astype(np.float64), rtol=1e-5, atol=1e-4)
