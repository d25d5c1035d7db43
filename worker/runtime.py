"""What every bus process shares: logging, signals, the session's lifetime."""

from __future__ import annotations

import ctypes
import ctypes.util
import faulthandler
import logging
import os
import signal
import threading
from contextlib import contextmanager

log = logging.getLogger(__name__)


#: spins of an idle OpenMP thread before it sleeps in a process that labels one cloud at a
#: time (the gateway): libgomp reckons 100,000 a millisecond, so its team waits out the serial
#: stretches between one cloud's kernels awake and sleeps between clouds (docs/BENCHMARKS.md)
ONE_CLOUD_SPINS = 30_000


def share_cores(spins: int = 0) -> None:
    """Fit this process to cores that the fleet's other processes share: the compiled kernels'
    idle threads sleep rather than spin (``OMP_WAIT_POLICY=PASSIVE``), after ``spins`` spins
    (``GOMP_SPINCOUNT``) when that is above 0, unless the environment chose either; and BLAS
    runs in the calling thread (its products here are small; an idle pool spins, and on two
    cores took a third of the hasher's CPU). Call it before the first parallel kernel runs.

    ``spins`` is for a process whose clouds are labelled one at a time: where several are (a
    hasher's), one cloud's spinning team takes the core another's needs."""
    if spins > 0 and "OMP_WAIT_POLICY" not in os.environ:
        os.environ.setdefault("GOMP_SPINCOUNT", str(spins))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # a BLAS loaded later (scipy's) reads it
    import numpy  # noqa: F401 - its BLAS, loaded now, is the one limited below
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_KEPT_ALLOCATION = 1 << 30  # arrays below this come from the heap, which keeps what they free


def reuse_freed_memory() -> bool:
    """Let each cloud's arrays reuse the memory the last cloud's freed, instead of mapping
    fresh pages that fault in one by one. glibc's malloc maps large blocks apart and unmaps
    them on free, and returns the heap's free top to the kernel, so that a 100k-point scan
    faults some 10,000 pages anew (docs/BENCHMARKS.md).
    Here the heap serves blocks up to 1 GiB and is never trimmed: the process keeps its
    peak memory. Returns False (and changes nothing) where the C library is not glibc."""
    mallopt = _libc("mallopt")
    if mallopt is None:
        log.debug("no mallopt in this C library: freed memory goes back as it likes")
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _KEPT_ALLOCATION)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def return_freed_memory() -> bool:
    """Give the memory freed in every malloc arena back to the kernel now (glibc's
    ``malloc_trim``): after a big request, the gateway shrinks back to its working size
    instead of keeping its peak. Returns False where the C library has no malloc_trim."""
    trim = _libc("malloc_trim")
    return bool(trim(0)) if trim is not None else False


def _libc(function: str):
    """A function of the C library, or None where it has none (not glibc)."""
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), function) if name else None
    except (OSError, AttributeError):
        return None


def setup_logging(role: str, level: str | None = None) -> None:
    """Log lines that name the role and pid; SIGUSR1 dumps every thread's stack to stderr."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    level = (level or os.environ.get("STACKLSH_LOG_LEVEL", "INFO")).upper()
    logging.basicConfig(level=level, format=f"%(asctime)s {role}[%(process)d] %(levelname)s %(name)s: %(message)s")


@contextmanager
def stop_on_signals():
    """An event set by SIGINT or SIGTERM (the process then winds down and closes its session)."""
    stop = threading.Event()

    def handler(signum, _frame):
        log.info("got %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
