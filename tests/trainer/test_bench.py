"""trainer.bench's measure of what two cores give over one (its reports and bench_fleet's)."""

import time

from trainer.bench import core_scaling


class Sleeps:
    """A model whose labelling waits without holding the GIL: two at once take as long as one."""

    def predict(self, points):
        time.sleep(0.05)


class HoldsTheInterpreter:
    """A model whose labelling is Python that holds the GIL: two at once take twice as long."""

    def predict(self, points):
        total = 0
        for i in range(1_000_000):  # a fixed amount of work, not of time
            total += i
        return total


def test_two_labellings_that_overlap_count_twice_and_ones_that_queue_once():
    free = core_scaling(Sleeps(), None, repeat=2)
    assert set(free) == {"one_alone_seconds", "two_together_seconds", "speedup"}
    assert free["one_alone_seconds"] >= 0.05 and 1.7 <= free["speedup"] <= 2.1
    queued = core_scaling(HoldsTheInterpreter(), None, repeat=2)
    assert queued["speedup"] <= 1.2  # (below 1 where the two threads fight over the GIL)
