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


HELPER = "from stacklsh.jit import njit\n\n\n@njit(cache=True)\ndef helper(x):\n    return x + {step}\n"
KERNEL = "from stacklsh.jit import njit\nfrom helper import helper\n\n\n@njit(cache=True)\ndef kernel(x):\n    return helper(x) * 10\n"
RUN = "import sys; sys.path.insert(0, sys.argv[1]); from kernel import kernel; print(kernel(1), sum(kernel.stats.cache_hits.values()))"


def test_a_cached_kernel_is_compiled_anew_when_a_module_beside_it_changes(tmp_path):
    """numba stamps a kernel's cache with its own file; the kernel holds the code of the helper
    it calls from another module. Stamped with its folder, it takes the helper's edit, and
    loads from the cache while nothing beside it changed (fresh processes, as every user's)."""
    import subprocess
    import sys

    (tmp_path / "kernel.py").write_text(KERNEL)

    def run():
        out = subprocess.run([sys.executable, "-c", RUN, str(tmp_path)], capture_output=True, text=True, timeout=120, check=True)
        value, hits = out.stdout.split()
        return int(value), int(hits)

    (tmp_path / "helper.py").write_text(HELPER.format(step=1))
    assert run() == (20, 0)  # compiled, and saved
    assert run() == (20, 1)  # from the cache
    (tmp_path / "helper.py").write_text(HELPER.format(step=2))  # kernel.py itself unchanged
    assert run() == (30, 0)  # compiled anew with the new helper, not the cached 20
    assert run() == (30, 1)


def test_the_folder_digest_follows_every_module_and_nothing_else(tmp_path):
    from stacklsh.jit import folder_digest

    def digest():
        folder_digest.cache_clear()
        return folder_digest(str(tmp_path))

    (tmp_path / "a.py").write_text("x = 1\n")
    first = digest()
    (tmp_path / "notes.txt").write_text("not a module")
    assert digest() == first
    (tmp_path / "a.py").write_text("x = 2\n")
    second = digest()
    assert second != first
    (tmp_path / "b.py").write_text("")
    assert digest() not in (first, second)
    assert folder_digest(str(tmp_path / "gone")) == b""  # a folder that cannot be read: the file's own stamp alone
