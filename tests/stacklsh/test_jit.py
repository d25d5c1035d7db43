"""The kernels' shared numba pieces (stacklsh.jit)."""

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from stacklsh.jit import prefetch


@njit(cache=False)
def _sum_of_rows_prefetching(X, order):
    total = 0.0
    for p in range(order.shape[0]):
        if p + 1 < order.shape[0]:
            prefetch(X, (order[p + 1], 0))
            prefetch(order, p + 1)
        for j in range(X.shape[1]):
            total += X[order[p], j]
    return total


def test_prefetch_of_2d_and_1d_arrays_compiles_in_a_kernel_over_any_layout_and_changes_nothing():
    X = np.random.default_rng(0).normal(size=(300, 37))
    order = np.random.default_rng(1).permutation(300)
    for view in (X, np.asfortranarray(X), X[::2], X.astype(np.float32)):
        rows = order[order < len(view)]
        assert _sum_of_rows_prefetching(view, rows) == pytest.approx(float(view[rows].sum()))


@njit(cache=False)
def _prefetch_at(a, i):
    prefetch(a, (i, 0))


def test_prefetch_is_refused_for_an_index_of_another_dimension_than_the_array():
    _prefetch_at(np.zeros((5, 2)), 3)  # a 2-d array at a 2-d index
    with pytest.raises(TypingError, match="prefetch"):  # a 1-d array at a 2-d index
        _prefetch_at(np.zeros(5), 3)
