"""The fleet benchmark's CPU accounting by role, on a real child process."""

import os
import subprocess
import sys
import time

import pytest

from bench.rigs import cpu_seconds_by_role, run_stacklsh

BURN = "import time\nend = time.process_time() + 0.3\nwhile time.process_time() < end: pass\ntime.sleep(10)"


def test_cpu_seconds_are_summed_by_the_role_after_cli_main():
    # argv as the supervisor's children have it: ... cli.main <role> ...
    child = subprocess.Popen([sys.executable, "-c", BURN, "cli.main", "hasher"])
    try:
        deadline = time.monotonic() + 10
        seen = {}
        while time.monotonic() < deadline:
            seen = cpu_seconds_by_role(os.getpid())
            if seen.get("hasher", 0.0) >= 0.25:
                break
            time.sleep(0.05)
        assert 0.25 <= seen["hasher"] < 5.0
    finally:
        child.kill()
        child.wait(timeout=10)


def test_a_stacklsh_command_runs_as_a_user_runs_it_with_its_peak_memory(capsys):
    log = []
    out, seconds, peak = run_stacklsh(["--help"], log)
    assert "usage: stacklsh" in out and seconds > 0
    assert 10 * 2**20 < peak < 4 * 2**30  # a Python process's own peak, in bytes
    assert log[0]["command"] == "stacklsh --help" and log[0]["peak_rss_bytes"] == peak
    with pytest.raises(RuntimeError, match="stacklsh info missing.slh exited with 2"):
        run_stacklsh(["info", "missing.slh"], log)
    assert "missing.slh" in log[1]["stderr"]
    capsys.readouterr()


def test_a_commands_peak_memory_is_its_own_not_the_callers():
    """A child forked from a process that holds 600 MiB would report them as its own peak."""
    import numpy as np

    held = np.ones(600 * 2**20 // 8)  # touched: resident
    _, _, peak = run_stacklsh(["--help"], [])
    assert held.sum() > 0 and peak < 400 * 2**20, f"{peak / 2**20:.0f} MiB"
