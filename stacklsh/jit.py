"""numba, for the kernels of this package: every kernel module takes ``njit`` and ``prange``
from here, so that what numba's start needs is set once, before the first kernel is compiled
or loaded from its cache.

numba stamps a kernel's cache with the kernel's own source file, while the kernel holds the
compiled code of the helpers it calls from the modules beside it: after an edit of
``rowscore.py`` alone, the fused kernels of ``features.py`` would load the old ``score_row``
from their cache (on a developer's tree, or from a deployment's persistent cache volume
after an upgrade). So here every cached kernel is stamped with its file and with a digest of
every module in its folder (:class:`StampedInTreeLocator` and its siblings, numba's own
locators with that stamp): an edit of any of them compiles every kernel of the folder anew,
once. An operator's ``NUMBA_CACHE_LOCATOR_CLASSES`` wins.

numba's first compile or cache load imports ``numba.np.arraymath``, which imports
``scipy.linalg`` only to learn whether ``np.dot`` in a kernel may call BLAS. That import was
0.15 s of the 0.92 s a fresh ``stacklsh classify`` took here (docs/BENCHMARKS.md), and no
kernel of this package calls BLAS. So numba asks, once, whether scipy is installed, which
costs nothing to ask; its answer, and everything else of numba, stays as it was.

Before each load of a kernel from its cache, numba refreshes its whole target context: it
imports and installs every lowering and typing registry it has (typed containers, random
generators, polynomials...). Only a compile reads them; loading a cached kernel needs the
runtime its code calls, and the symbols its code links against. The refresh was about 0.1 s
of the 0.86 s a fresh ``stacklsh classify`` of am took here (docs/BENCHMARKS.md). So once
this module is imported, every cache load of the process (this package's kernels or any
other's) starts numba's runtime alone (:func:`_load_overload_without_registries`); a compile
refreshes the context itself, as numba always does. That load stands on numba's private
internals, so it is made only on the numba versions it is tested on (:data:`TESTED_NUMBA`,
which ``pyproject.toml`` pins); any other numba keeps its own load, with a warning.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import re
import sys
import warnings

import numba
import numba.cpython.hashing  # noqa: F401 - registers the symbols a cached kernel that hashes links against
from llvmlite import ir
from numba import get_num_threads, njit, prange, types
from numba.core import caching, cgutils, config
from numba.core.runtime import rtsys
from numba.extending import intrinsic

__all__ = ["TESTED_NUMBA", "get_num_threads", "njit", "prange", "prefetch"]

#: The numba versions, ``(first, past)`` as (major, minor), that the cache load of this module
#: is tested on: ``first`` included, ``past`` not (``pyproject.toml`` pins ``numba>=0.67,<0.69``).
TESTED_NUMBA = ((0, 67), (0, 69))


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


def _load_overload_without_registries(self, sig, target_context):
    # numba's Cache.load_overload, less its target_context.refresh(): the NRT, which a cached
    # kernel's code calls, started instead (once a process, as numba's refresh would)
    rtsys.initialize(target_context)
    with self._guard_against_spurious_io_errors():
        return self._load_overload(sig, target_context)


def numba_is_tested(version: str) -> bool:
    """Whether numba ``version`` (``"0.68.1"``, ``"0.69.0rc1"``) is one of :data:`TESTED_NUMBA`.

    Examples
    --------
    >>> numba_is_tested("0.68.1"), numba_is_tested("0.69.0rc1"), numba_is_tested("0.66.0")
    (True, False, False)
    """
    found = re.match(r"(\d+)\.(\d+)", version)
    first, past = TESTED_NUMBA
    return found is not None and first <= (int(found[1]), int(found[2])) < past


def _load_without_registries_where_tested() -> None:
    if numba_is_tested(numba.__version__):
        caching.Cache.load_overload = _load_overload_without_registries
        return
    # another numba may have other internals: it keeps its own load
    first, past = (".".join(map(str, v)) for v in TESTED_NUMBA)
    warnings.warn(
        f"numba {numba.__version__} is not one of the versions stacklsh's cache load is tested on "
        f"(>={first},<{past}): numba's own cache load is used (a process loads its kernels about 0.1 s slower)",
        RuntimeWarning,
        stacklevel=2,
    )


_load_without_registries_where_tested()


@functools.cache
def folder_digest(folder: str) -> bytes:
    """SHA-256 of the names and bytes of every ``.py`` module in ``folder`` (empty where the
    folder cannot be read: numba's stamp of the file alone then)."""
    digest = hashlib.sha256()
    try:
        for name in sorted(n for n in os.listdir(folder) if n.endswith(".py")):
            with open(os.path.join(folder, name), "rb") as f:
                digest.update(name.encode() + b"\0" + f.read() + b"\0")
    except OSError:
        return b""
    return digest.digest()


class _FolderStamp:
    # numba's stamp of the kernel's own file, and the digest of the modules beside it
    def get_source_stamp(self):
        return super().get_source_stamp(), folder_digest(os.path.dirname(os.path.abspath(self._py_file)))


class StampedUserProvidedLocator(_FolderStamp, caching.UserProvidedCacheLocator):
    """numba's locator under ``NUMBA_CACHE_DIR``, stamped with the kernel's folder."""


class StampedInTreeLocator(_FolderStamp, caching.InTreeCacheLocator):
    """numba's locator in the ``__pycache__`` beside the source, stamped with the kernel's folder."""


class StampedUserWideLocator(_FolderStamp, caching.UserWideCacheLocator):
    """numba's per-user locator (a source tree that is not writable), stamped with the kernel's folder."""


# numba reads this as each kernel is decorated, so it is set here, before any kernel of this
# package is; an operator's setting wins
if not config.CACHE_LOCATOR_CLASSES:
    config.CACHE_LOCATOR_CLASSES = ",".join(
        [f"{__name__}.{cls.__name__}" for cls in (StampedUserProvidedLocator, StampedInTreeLocator, StampedUserWideLocator)]
        + ["IPythonCacheLocator", "ZipCacheLocator"]  # numba's own, for sources of neither kind
    )


@intrinsic
def prefetch(typingctx, array, index):
    """Ask the cache for the line that holds ``array[index]`` (an integer, or a tuple of one
    integer a dimension), without waiting for it: a kernel that walks rows in a shuffled order
    asks for a later row while it works on this one (LLVM's ``llvm.prefetch``: for reading,
    kept in every cache level). Only a hint: it reads nothing, and an index out of bounds is
    never read."""
    indices = index.types if isinstance(index, types.BaseTuple) else (index,)
    if not (isinstance(array, types.Array) and len(indices) == array.ndim and all(isinstance(t, types.Integer) for t in indices)):
        return None

    def codegen(context, builder, signature, args):
        array_type, index_type = signature.args
        view = context.make_array(array_type)(context, builder, args[0])
        values = cgutils.unpack_tuple(builder, args[1]) if isinstance(index_type, types.BaseTuple) else [args[1]]
        at = [context.cast(builder, v, t, types.intp) for v, t in zip(values, indices, strict=True)]
        pointer = cgutils.get_item_pointer(context, builder, array_type, view, at, wraparound=False)
        byte_pointer, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        llvm_prefetch = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [byte_pointer, i32, i32, i32]), "llvm.prefetch.p0")
        builder.call(llvm_prefetch, [builder.bitcast(pointer, byte_pointer), i32(0), i32(3), i32(1)])  # read, every level, data
        return context.get_dummy_value()

    return types.void(array, index), codegen
