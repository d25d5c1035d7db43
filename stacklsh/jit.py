"""numba, for the kernels of this package: every kernel module takes ``njit`` and ``prange``
from here, so that what numba's start needs is set once, before the first kernel is compiled
or loaded from its cache.

numba's first compile or cache load imports ``numba.np.arraymath``, which imports
``scipy.linalg`` only to learn whether ``np.dot`` in a kernel may call BLAS. That import was
0.15 s of the 0.92 s a fresh ``stacklsh classify`` took here (docs/BENCHMARKS.md), and no
kernel of this package calls BLAS. So numba asks, once, whether scipy is installed, which
costs nothing to ask; its answer, and everything else of numba, stays as it was.
"""

from __future__ import annotations

import importlib.util
import sys

from numba import get_num_threads, njit, prange

__all__ = ["get_num_threads", "njit", "prange"]


def _scipy_installed() -> None:
    # numba.np.linalg.ensure_blas's answer without its import: ImportError where scipy is not installed
    if importlib.util.find_spec("scipy") is None:
        raise ImportError("scipy 0.16+ is required for linear algebra")


def _probe_blas_cheaply() -> None:
    if "numba.np.arraymath" in sys.modules:  # probed already
        return
    import numba.np.linalg as linalg

    probe = getattr(linalg, "ensure_blas", None)
    if probe is None:  # a numba without the probe: nothing to spare
        return
    linalg.ensure_blas = _scipy_installed
    try:
        import numba.np.arraymath  # noqa: F401 - it probes once, as it is imported
    finally:
        linalg.ensure_blas = probe  # numba's linear algebra checks for itself, with the real one


_probe_blas_cheaply()
