"""bench.bench_inference's measure of what two cores give over one (its reports and bench_fleet's).

How fast is the benchmark's to print; the test checks how it measures, from a fake model that
sees the calls: each timed labelling runs on one kernel thread, the lone one alone, the two of
a pair at once. No time is asserted: the test reads the same on a busy host (the other test
workers share its cores)."""

import threading

import numba

from bench.bench_inference import core_scaling

REPEAT = 3


class Witness:
    """A model that notes every ``predict``'s start and end, in order, and its kernel threads.
    core_scaling calls it once first (the warm-up), then, each round, once alone and twice at
    once: each call of a pair waits (30 s at most) until the other has started."""

    def __init__(self):
        self.events: list[tuple[str, int]] = []  # ("start" or "end", call)
        self.threads: dict[int, int] = {}  # call -> numba.get_num_threads() in it
        self._cond = threading.Condition()

    def predict(self, points):
        with self._cond:
            call = sum(kind == "start" for kind, _ in self.events)
            self.events.append(("start", call))
            self.threads[call] = numba.get_num_threads()
            self._cond.notify_all()
            if call > 0 and (call - 1) % 3:  # the second or third call of a round: a pair's
                last = (call - 2) // 3 * 3 + 3
                self._cond.wait_for(lambda: ("start", last) in self.events, 30)
            self.events.append(("end", call))


def test_the_lone_labelling_runs_alone_and_the_two_of_a_pair_at_once_on_one_kernel_thread_each():
    model = Witness()
    report = core_scaling(model, None, repeat=REPEAT)
    assert set(report) == {"one_alone_seconds", "two_together_seconds", "speedup"} and report["speedup"] > 0
    at = {event: i for i, event in enumerate(model.events)}
    assert len(at) == 2 * (1 + 3 * REPEAT)  # the warm-up, then a lone call and a pair each round
    assert at["end", 0] < at["start", 1]  # the warm-up first
    for r in range(REPEAT):
        alone, first, second = 1 + 3 * r, 2 + 3 * r, 3 + 3 * r
        # the lone call ends before the pair starts, the pair's both start before either ends,
        # and the round ends before the next starts
        assert at["start", alone] < at["end", alone] < min(at["start", first], at["start", second])
        assert max(at["start", first], at["start", second]) < min(at["end", first], at["end", second])
        assert r == REPEAT - 1 or max(at["end", first], at["end", second]) < at["start", alone + 3]
    assert all(model.threads[call] == 1 for call in range(1, 1 + 3 * REPEAT))  # each timed call on one kernel thread


def test_the_kitti_scans_are_found_where_the_data_is(tmp_path, monkeypatch):
    from bench.bench_inference import kitti_scans

    velodyne = tmp_path / "semantickitti-sample" / "sequences" / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    for name in ("000001.bin", "000000.bin"):
        (velodyne / name).write_bytes(b"")
    monkeypatch.setenv("STACKLSH_DATA", str(tmp_path))
    assert [p.name for p in kitti_scans()] == ["000000.bin", "000001.bin"]  # in order, from the default folder
    assert kitti_scans(tmp_path / "semantickitti-sample") == kitti_scans()
    monkeypatch.delenv("STACKLSH_DATA")
    assert kitti_scans() == [] and kitti_scans(tmp_path / "nothing") == []
