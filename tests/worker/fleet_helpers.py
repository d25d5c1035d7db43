"""The local fleet of the benchmarks serves the tests too."""

from trainer.localfleet import Fleet, alive, child_pids, free_port, free_port_range, role_of, running_fleet

__all__ = ["Fleet", "alive", "child_pids", "free_port", "free_port_range", "role_of", "running_fleet"]
