"""Each sensor's answers in the order of its scans (worker.ordering), without a bus: the
events come as the hasher's callbacks and threads would hand them over."""

from types import SimpleNamespace

import numpy as np

from worker.bus import Keys
from worker.hasher import Hasher
from worker.messages import decode_cloud, decode_labels, encode_cloud, encode_labels, encode_pointcloud2_labels
from worker.ordering import SensorOrder


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def order(hold_s: float = 0.3):
    clock, out = Clock(), []
    o = SensorOrder(lambda key, payload: out.append((key, payload)), hold_s, clock)
    return o, out, clock


def test_an_answer_done_first_waits_for_the_earlier_scans_answer():
    o, out, _ = order()
    for seq in (1, 2, 3):
        o.handle("seen", ("lidar", "f"), seq, (o.clock(), 1))
    o.handle("ready", ("lidar", "f"), 2, [("k", b"2")])
    o.handle("ready", ("lidar", "f"), 3, [("k", b"3")])
    assert out == [] and o.held_total == 2
    o.handle("answered", ("lidar", "f"), 1, None)  # another hasher's answer to scan 1 went out
    assert out == [("k", b"2"), ("k", b"3")]


def test_this_hashers_own_answers_leave_in_order_whichever_thread_finished_first():
    o, out, _ = order()
    for seq in (7, 8):
        o.handle("seen", ("lidar", "f"), seq, (o.clock(), 1))
    o.handle("ready", ("lidar", "f"), 8, [("k", b"8"), ("k/ros", b"8r")])
    o.handle("ready", ("lidar", "f"), 7, [("k", b"7")])
    assert out == [("k", b"7"), ("k", b"8"), ("k/ros", b"8r")]


def test_streams_do_not_wait_for_each_other():
    o, out, _ = order()
    o.handle("seen", ("lidar", "f"), 1, (o.clock(), 1))
    o.handle("seen", ("radar", "f"), 5, (o.clock(), 1))
    o.handle("seen", ("lidar", "g"), 9, (o.clock(), 1))
    o.handle("ready", ("radar", "f"), 5, [("r", b"5")])
    o.handle("ready", ("lidar", "g"), 9, [("g", b"9")])
    assert out == [("r", b"5"), ("g", b"9")]  # lidar/f's scan 1 holds only lidar/f


def test_the_scans_of_a_hasher_whose_token_went_are_not_waited_for():
    o, out, _ = order()
    o.handle("seen", ("lidar", "f"), 1, (o.clock(), 1))  # hasher 1 takes it, and dies
    o.handle("seen", ("lidar", "f"), 2, (o.clock(), 0))
    o.handle("seen", ("lidar", "f"), 3, (o.clock(), 0))
    o.handle("ready", ("lidar", "f"), 3, [("k", b"3")])
    o.handle("gone", None, 0, 1)
    assert out == []  # scan 2, this hasher's own, is still to come
    o.handle("ready", ("lidar", "f"), 2, [("k", b"2")])
    assert out == [("k", b"2"), ("k", b"3")] and o.gave_up == 1


def test_an_earlier_scan_never_answered_holds_the_next_for_hold_s_only():
    o, out, clock = order(hold_s=0.3)
    o.handle("seen", ("lidar", "f"), 1, (clock(), 1))  # its hasher dies with it
    clock.now += 0.1
    o.handle("seen", ("lidar", "f"), 2, (clock(), 1))
    o.handle("ready", ("lidar", "f"), 2, [("k", b"2")])
    clock.now += 0.19
    o.expire()
    assert out == []
    clock.now += 0.02  # 0.31 s after scan 1 came
    o.expire()
    assert out == [("k", b"2")] and o.gave_up == 1


def test_a_scan_seen_after_its_answer_is_not_waited_for():
    o, out, clock = order()
    o.handle("answered", ("lidar", "f"), 1, None)  # the callbacks came in the other order
    o.handle("seen", ("lidar", "f"), 1, (clock(), 1))
    o.handle("seen", ("lidar", "f"), 2, (clock(), 1))
    o.handle("ready", ("lidar", "f"), 2, [("k", b"2")])
    assert out == [("k", b"2")]


def test_a_later_scan_answered_by_another_hasher_does_not_hold_an_earlier_one():
    o, out, _ = order()
    for seq in (1, 2):
        o.handle("seen", ("lidar", "f"), seq, (o.clock(), 1))
    o.handle("answered", ("lidar", "f"), 2, None)
    o.handle("ready", ("lidar", "f"), 1, [("k", b"1")])
    assert out == [("k", b"1")]


def test_the_thread_puts_what_it_holds_when_it_stops():
    o, out, _ = order(hold_s=60)
    o.start()
    o.seen("lidar", "f", 1)
    o.seen("lidar", "f", 2)
    o.ready("lidar", "f", 2, [("k", b"2")])
    o.close()
    assert out == [("k", b"2")]


def _sample(key, data):
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: data))


def test_the_hasher_orders_its_answers_by_the_scans_and_answers_it_sees():
    hasher = Hasher(None, Keys("unit"), members=2, member=0)
    events = []
    hasher._order.handle = lambda *event: events.append(event)
    points = np.zeros((10, 3), np.float32)
    hasher._on_scan(_sample("unit/scan/car/front", encode_cloud("f", 4, points)))  # another member's or its own: seen either way
    hasher._on_labels(_sample("unit/labels/car/front", encode_labels("f", 3, np.zeros(10, np.uint8), 1, 5.0)))
    as_pointcloud2 = encode_pointcloud2_labels(decode_cloud(encode_cloud("f", 3, points)), np.zeros(10, np.uint8))
    hasher._on_labels(_sample("unit/labels/car/front/ros", as_pointcloud2))
    hasher._on_labels(_sample("unit/labels/car/front", b"\x00garbage"))
    while not hasher._order._events.empty():
        hasher._order.handle(*hasher._order._events.get())
    assert [(kind, stream, seq) for kind, stream, seq, _ in events] == [("seen", ("car/front", "f"), 4), ("answered", ("car/front", "f"), 3)]
    assert events[0][3][1] == hasher.taker("f", 4)  # and who takes it


def test_a_hasher_without_ordering_puts_each_answer_at_once():
    puts = []
    hasher = Hasher(SimpleNamespace(put=lambda key, payload, **_: puts.append((key, payload))), Keys("unit"), order_hold_s=0)
    cloud = SimpleNamespace(ros=None, frame="f", seq=2)
    hasher.answer("lidar", cloud, np.ones(3, np.uint8), 9, 1.0)
    assert len(puts) == 1 and puts[0][0] == "unit/labels/lidar" and decode_labels(puts[0][1])["seq"] == 2


def test_a_hashers_status_reports_the_answers_it_held_and_the_scans_it_gave_up():
    hasher = Hasher(None, Keys("unit"), members=2)
    order = hasher._order
    order.publish = lambda key, payload: None
    for seq in (1, 2):
        order.handle("seen", ("lidar", "f"), seq, (order.clock(), 1))
    order.handle("ready", ("lidar", "f"), 2, [("k", b"2")])
    order.handle("gone", None, 0, 1)
    status = hasher._status()
    assert status["answers_held"] == 1 and status["earlier_scans_given_up"] == 1
