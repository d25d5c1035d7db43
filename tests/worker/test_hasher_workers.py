"""The hasher's worker threads (no bus: the queues are fed as the subscribers would feed them)."""

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from worker.bus import Keys
from worker.hasher import WARM_UP_POINTS, Hasher
from worker.messages import encode_cloud

POINTS = np.random.default_rng(0).uniform(0, 5, (200, 3)).astype(np.float32)


def scan_sample(seq: int):
    data = encode_cloud("unit-frame", seq, POINTS)
    return SimpleNamespace(key_expr="unit/scan/lidar", payload=SimpleNamespace(to_bytes=lambda: data))


def label_in_pairs(hasher: Hasher):
    """Feed two scans to a hasher whose labelling waits until two scans are in flight; the
    seqs it labelled, once both are done or after 10 s."""
    barrier = threading.Barrier(2, timeout=3)
    labelled = []

    def label(sensor, cloud, received):
        barrier.wait()  # raises in both when a second scan never joins
        labelled.append(cloud.seq)

    hasher.label = label
    for seq in range(2):
        hasher._on_scan(scan_sample(seq))
    stop = threading.Event()
    thread = threading.Thread(target=hasher.work, args=(stop,))
    thread.start()
    deadline = time.monotonic() + 10
    while len(labelled) < 2 and time.monotonic() < deadline and hasher.stats.rejected.get("hasher:internal_error", 0) < 1:
        time.sleep(0.05)
    stop.set()
    thread.join(5)
    assert not thread.is_alive()
    return sorted(labelled)


def test_two_workers_label_two_scans_at_once():
    hasher = Hasher(None, Keys("unit"), workers=2)
    assert label_in_pairs(hasher) == [0, 1]


def test_one_worker_labels_one_scan_at_a_time():
    # the same pair never meets with one worker: its first scan waits alone and fails
    hasher = Hasher(None, Keys("unit"), workers=1)
    assert label_in_pairs(hasher) == []
    assert hasher.stats.rejected["hasher:internal_error"] >= 1


def test_a_hasher_needs_a_worker():
    with pytest.raises(ValueError, match="at least one worker"):
        Hasher(None, Keys("unit"), workers=0)


def test_labelled_clouds_are_learned_one_at_a_time():
    hasher = Hasher(None, Keys("unit"), workers=3)
    lock, active, most, learned = threading.Lock(), [0], [0], []

    def learn(cloud, lsn=None):
        with lock:
            active[0] += 1
            most[0] = max(most[0], active[0])
        time.sleep(0.05)
        with lock:
            active[0] -= 1
        learned.append(cloud.seq)

    hasher.learn = learn
    labels = np.zeros(len(POINTS), np.uint8)
    for seq in range(4):
        data = encode_cloud("unit-frame", seq, POINTS, labels)
        hasher._on_entry(SimpleNamespace(key_expr=f"unit/log/entry/{seq + 1}", payload=SimpleNamespace(to_bytes=lambda d=data: d)))
    stop = threading.Event()
    thread = threading.Thread(target=hasher.work, args=(stop,))
    thread.start()
    deadline = time.monotonic() + 10
    while len(learned) < 4 and time.monotonic() < deadline:
        time.sleep(0.02)
    stop.set()
    thread.join(5)
    assert sorted(learned) == [0, 1, 2, 3] and most[0] == 1


class _Arriving:
    """An assembler whose model arrives on the ``arrives``-th look (None: never), with parts
    held or not; and the clouds the model labelled."""

    def __init__(self, arrives: int | None, parts: bool = True):
        self.arrives, self.parts, self.looks, self.labelled = arrives, parts, 0, []

    def has_parts(self) -> bool:
        return self.parts

    def model(self):
        self.looks += 1
        if self.arrives is None or self.looks < self.arrives:
            return None, 0
        return SimpleNamespace(decision_function=lambda points: self.labelled.append(points.shape)), 7


def test_a_hasher_waits_for_the_fleets_model_and_labels_a_street_before_it_takes_scans():
    hasher = Hasher(None, Keys("unit"), members=2)
    hasher.assembler = _Arriving(arrives=5)
    assert hasher.warm_up(wait_s=30)
    assert hasher.assembler.looks == 5
    assert hasher.assembler.labelled == [(WARM_UP_POINTS, 3)]


def test_a_hasher_of_a_fleet_that_has_learned_nothing_takes_scans_at_once():
    hasher = Hasher(None, Keys("unit"), members=2)
    hasher.assembler = _Arriving(arrives=None, parts=False)
    assert not hasher.warm_up(wait_s=30)
    assert hasher.assembler.looks == 1 and hasher.assembler.labelled == []


def test_a_hasher_gives_up_waiting_for_a_model_it_cannot_assemble():
    hasher = Hasher(None, Keys("unit"), members=2)
    hasher.assembler = _Arriving(arrives=None)
    began = time.monotonic()
    assert not hasher.warm_up(wait_s=0.2)
    assert time.monotonic() - began >= 0.2 and hasher.assembler.labelled == []


def test_a_fresh_fleet_of_scale_auto_takes_its_scale_from_the_first_clouds_spacing():
    from stacklsh.configs import FLEET
    from stacklsh.featureset import REFERENCE_SPACING

    step = 4 * REFERENCE_SPACING  # a surface four times sparser than Oakland's training cloud
    grid = np.stack(np.meshgrid(np.arange(150) * step, np.arange(150) * step, [0.0]), -1).reshape(-1, 3)
    hasher = Hasher(None, Keys("unit"), params=FLEET.params(scale="auto"))
    assert hasher.fresh_params(grid)["scale"] == 4.0
    assert hasher.params["scale"] == "auto"  # every fresh encoding it proposes measures its own cloud
    fixed = Hasher(None, Keys("unit"), params=FLEET.params(scale=2.0))
    assert fixed.fresh_params(grid) is fixed.params
    with pytest.raises(ValueError, match="no point spacing"):
        hasher.fresh_params(np.zeros((50, 3)))  # every point on one: no spacing, the cloud is refused
