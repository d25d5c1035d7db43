"""The fleet benchmark's CPU accounting by role, on a real child process."""

import os
import subprocess
import sys
import time

from bench.rigs import cpu_seconds_by_role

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
