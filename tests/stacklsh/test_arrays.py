"""Compiled passes over large arrays (stacklsh.arrays) against numpy."""

import numpy as np
import pytest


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
