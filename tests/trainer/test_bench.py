"""trainer.bench's measure of what two cores give over one (its reports and bench_fleet's).

The fake models wait rather than compute, so that the test reads the same on a busy host
(the other test workers share its cores)."""

import threading
import time

from trainer.bench import core_scaling


class Sleeps:
    """A model whose labelling waits without holding the GIL: two at once take as long as one."""

    def predict(self, points):
        time.sleep(0.2)  # long beside a busy host's wake-up delays (milliseconds), and the best of 5 taken


class Queues:
    """A model whose labellings take turns on one resource (as Python that holds the GIL
    would): two at once take twice as long."""

    def __init__(self):
        self._turn = threading.Lock()

    def predict(self, points):
        with self._turn:
            time.sleep(0.2)  # long beside a busy host's wake-up delays (milliseconds), and the best of 5 taken


def test_two_labellings_that_overlap_count_twice_and_ones_that_queue_once():
    free = core_scaling(Sleeps(), None, repeat=5)
    assert set(free) == {"one_alone_seconds", "two_together_seconds", "speedup"}
    assert free["one_alone_seconds"] >= 0.05 and 1.7 <= free["speedup"] <= 2.1
    queued = core_scaling(Queues(), None, repeat=5)
    assert queued["speedup"] <= 1.2
