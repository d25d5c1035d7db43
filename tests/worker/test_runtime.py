"""What every bus process sets up for itself."""

import os
import platform
import subprocess
import sys

import pytest


def test_share_cores_sleeps_idle_kernel_threads_and_keeps_blas_in_the_caller():
    # a fresh interpreter: the BLAS pool and the OpenMP runtime of this one are already set up
    probe = (
        "import os\n"
        "from threadpoolctl import threadpool_info\n"
        "from worker.runtime import share_cores\n"
        "share_cores()\n"
        "blas = [p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas']\n"
        "print(os.environ['OMP_WAIT_POLICY'], blas)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True).stdout.split(maxsplit=1)
    assert out[0] == "PASSIVE"
    assert out[1].strip().startswith("[") and set(eval(out[1])) == {1}  # noqa: S307 - our own probe's list


def test_share_cores_keeps_a_wait_policy_the_operator_chose():
    probe = "import os\nfrom worker.runtime import share_cores\nshare_cores()\nprint(os.environ['OMP_WAIT_POLICY'])\n"
    env = {**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}
    assert subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True).stdout.strip() == "ACTIVE"


SPIN_PROBE = (
    "import os, sys\n"
    "from worker.runtime import share_cores\n"
    "share_cores(int(sys.argv[1]))\n"
    "print(os.environ['OMP_WAIT_POLICY'], os.environ.get('GOMP_SPINCOUNT', '-'))\n"
)


@pytest.mark.parametrize(("given", "spins", "expected"), [
    ({}, 0, "PASSIVE -"),                                  # a hasher, a learner: asleep at once
    ({}, 30_000, "PASSIVE 30000"),                         # the gateway: awake through one cloud's kernels
    ({"GOMP_SPINCOUNT": "500"}, 30_000, "PASSIVE 500"),    # the operator's spin count stands
    ({"OMP_WAIT_POLICY": "PASSIVE"}, 30_000, "PASSIVE -"),  # and so does the operator's passive policy
])
def test_share_cores_spins_only_where_asked_and_the_environment_did_not_choose(given, spins, expected):
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    out = subprocess.run([sys.executable, "-c", SPIN_PROBE, str(spins)], env={**env, **given}, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expected


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_freed_arrays_are_reused_without_faulting_in_fresh_pages():
    # a fresh interpreter each: the faults of a third 64 MB array, after two were freed
    probe = (
        "import resource, sys, numpy as np\n"
        "from worker.runtime import reuse_freed_memory\n"
        "if sys.argv[1] == 'reuse':\n"
        "    assert reuse_freed_memory()\n"
        "for _ in range(2):\n"
        "    a = np.ones(1 << 23); del a\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "a = np.ones(1 << 23)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n"
    )

    def faults(mode):
        return int(subprocess.run([sys.executable, "-c", probe, mode], capture_output=True, text=True, check=True).stdout)

    default, reused = faults("default"), faults("reuse")
    assert reused < 10 < default, (default, reused)
