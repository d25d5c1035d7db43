"""The kernels' shared numba pieces (stacklsh.jit)."""

import subprocess
import sys
import tomllib
from pathlib import Path

import numba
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


def _printed_in_a_fresh_process(script: str, folder) -> list[str]:
    """What ``script`` prints, run by a new interpreter with ``folder`` as its argument (a
    fresh process, as every user's: numba's in-memory state left behind)."""
    out = subprocess.run([sys.executable, "-c", script, str(folder)], capture_output=True, text=True, timeout=120, check=True)
    return out.stdout.split()


def test_a_cached_kernel_is_compiled_anew_when_a_module_beside_it_changes(tmp_path):
    """numba stamps a kernel's cache with its own file; the kernel holds the code of the helper
    it calls from another module. Stamped with its folder, it takes the helper's edit, and
    loads from the cache while nothing beside it changed (fresh processes, as every user's)."""
    (tmp_path / "kernel.py").write_text(KERNEL)

    def run():
        value, hits = _printed_in_a_fresh_process(RUN, tmp_path)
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


KERNELS = """import numpy as np
from stacklsh.jit import njit, prange


@njit(cache=True)
def doubled(n):
    return np.arange(n) * 2  # an array: numba's runtime (NRT) allocates it


@njit(cache=True, parallel=True)
def squares(n):
    out = np.empty(n)
    for i in prange(n):
        out[i] = i * i
    return out


@njit(cache=True)
def distinct(a):
    return len(set(a))  # hashed: linked against the hash secret's symbols
"""
LOAD = (
    "import sys; sys.path.insert(0, sys.argv[1]); import numpy as np; from kernels import distinct, doubled, squares; "
    "cached = (int(doubled(5).sum()), float(squares(4).sum()), distinct(np.array([3, 1, 3, 2])), sum(sum(k.stats.cache_hits.values()) for k in (doubled, squares, distinct))); "
    "registries = 'numba.np.polynomial.polynomial_core' in sys.modules; "
    "from numba import njit; fresh = njit(lambda a: np.cumsum(np.sort(a))[-1])(np.arange(4.0)); "  # a compile after the loads
    "print(*cached, registries, fresh)"
)


def test_a_kernel_loads_from_the_cache_without_numbas_registries_and_compiles_after_it(tmp_path):
    """A cache load starts numba's runtime alone, not every registry numba has (a compile
    reads them, and installs them itself): cached kernels that allocate, run in parallel and
    hash give their values, and a kernel compiled afterwards in the same process works."""
    (tmp_path / "kernels.py").write_text(KERNELS)
    assert _printed_in_a_fresh_process(LOAD, tmp_path)[:4] == ["20", "14.0", "3", "0"]  # compiled, and saved
    # all three from the cache, no registries until the compile
    assert _printed_in_a_fresh_process(LOAD, tmp_path) == ["20", "14.0", "3", "3", "False", "6.0"]


def test_the_installed_numba_is_one_the_cache_load_is_tested_on_and_the_one_pyproject_pins():
    """The cache load stands on numba's private internals: a numba it was not tested on fails
    here (test the load on it, then move :data:`TESTED_NUMBA` and the pin together)."""
    from numba.core import caching
    from packaging.requirements import Requirement
    from packaging.specifiers import SpecifierSet

    from stacklsh import jit

    with open(Path(jit.__file__).parents[1] / "pyproject.toml", "rb") as f:
        pins = [Requirement(d) for d in tomllib.load(f)["project"]["dependencies"]]
    first, past = (".".join(map(str, v)) for v in jit.TESTED_NUMBA)
    assert next(p.specifier for p in pins if p.name == "numba") == SpecifierSet(f">={first},<{past}")
    assert jit.numba_is_tested(numba.__version__), f"numba {numba.__version__} is outside >={first},<{past}"
    assert caching.Cache.load_overload is jit._load_overload_without_registries


def _pretending_numba(version: str, script: str) -> str:
    """``script`` in a process whose numba says it is ``version`` (read as stacklsh.jit is imported)."""
    return f"import numba; numba.__version__ = {version!r}\n{script}"


IMPORT = """import warnings
from numba.core import caching
numbas = caching.Cache.load_overload
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import stacklsh.jit
said = [str(w.message) for w in caught if w.category is RuntimeWarning]
print(caching.Cache.load_overload is numbas, len(said), *(m.startswith(f"numba {numba.__version__} is not one") for m in said))
"""


@pytest.mark.parametrize(
    ("version", "printed"),
    [("0.68.1", ["False", "0"]), ("0.69.0rc1", ["True", "1", "True"]), ("0.66.0", ["True", "1", "True"]), ("1.0", ["True", "1", "True"])],
)
def test_a_numba_outside_the_tested_versions_keeps_its_own_cache_load_with_a_warning(version, printed, tmp_path):
    assert _printed_in_a_fresh_process(_pretending_numba(version, IMPORT), tmp_path) == printed


def test_kernels_load_from_the_cache_with_numbas_own_load_on_an_untested_numba(tmp_path):
    """The fallback breaks nothing: the kernels compile, then load from the cache with numba's
    own load (which installs numba's registries, as numba always does)."""
    (tmp_path / "kernels.py").write_text(KERNELS)
    load = _pretending_numba("0.99.0", "import warnings; warnings.simplefilter('ignore'); " + LOAD)
    assert _printed_in_a_fresh_process(load, tmp_path)[:4] == ["20", "14.0", "3", "0"]
    assert _printed_in_a_fresh_process(load, tmp_path) == ["20", "14.0", "3", "3", "True", "6.0"]
