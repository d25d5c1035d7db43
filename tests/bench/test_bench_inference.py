"""bench.bench_inference's measure of what two cores give over one (its reports and bench_fleet's).

The fake models wait rather than compute, so that the test reads the same on a busy host
(the other test workers share its cores)."""

import threading
import time

from bench.bench_inference import core_scaling

#: seconds a fake labelling waits: long beside a busy host's wake-up delays (milliseconds),
#: and the best of ``REPEAT`` runs taken
LABELLING_S = 0.2
REPEAT = 5


class Sleeps:
    """A model whose labelling waits without holding the GIL: two at once take as long as one."""

    def predict(self, points):
        time.sleep(LABELLING_S)


class Queues:
    """A model whose labellings take turns on one resource (as Python that holds the GIL
    would): two at once take twice as long."""

    def __init__(self):
        self._turn = threading.Lock()

    def predict(self, points):
        with self._turn:
            time.sleep(LABELLING_S)


def test_two_labellings_that_overlap_count_twice_and_ones_that_queue_once():
    free = core_scaling(Sleeps(), None, repeat=REPEAT)
    assert set(free) == {"one_alone_seconds", "two_together_seconds", "speedup"}
    assert free["one_alone_seconds"] >= 0.05 and 1.7 <= free["speedup"] <= 2.1
    queued = core_scaling(Queues(), None, repeat=REPEAT)
    assert queued["speedup"] <= 1.2
