"""The roster's states from what it hears (a fake clock); on the bus, in tests/worker/test_hung.py."""

from __future__ import annotations

from worker.bus import Keys
from worker.roster import Roster


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def roster(**kwargs) -> tuple[Roster, Clock]:
    clock = Clock()
    return Roster(Keys("unit"), silent_after_s=3.0, forget_after_s=60.0, clock=clock, **kwargs), clock


def status(role: str, ident: str) -> dict:
    return {"role": role, "id": ident, "pid": 7, "host": "h"}


def test_a_worker_that_answers_is_answering_and_one_that_stops_answering_turns_silent():
    r, clock = roster()
    r.token("unit/alive/learner/shard-0-of-2", True)
    r.answered([status("learner", "shard-0-of-2")])
    assert r.report() == {"learner/shard-0-of-2": {"role": "learner", "state": "answering", "silent_s": 0.0, "pid": 7, "host": "h"}}
    clock.now += 3.5  # its token stays (a stopped process keeps it for its lease), no answer comes
    assert r.report()["learner/shard-0-of-2"]["state"] == "silent"
    assert r.report()["learner/shard-0-of-2"]["silent_s"] == 3.5
    r.answered([status("learner", "shard-0-of-2")])
    assert r.report()["learner/shard-0-of-2"]["state"] == "answering"


def test_a_worker_whose_token_goes_is_gone_until_it_comes_back_and_is_forgotten_after_a_while():
    r, clock = roster()
    r.token("unit/alive/hasher/0-of-2", True)
    r.token("unit/alive/hasher/1-of-2", True)
    r.answered([status("hasher", "0-of-2"), status("hasher", "1-of-2")])
    r.token("unit/alive/hasher/0-of-2", False)
    clock.now += 1
    assert r.report()["hasher/0-of-2"]["state"] == "gone"
    assert r.counts() == {("hasher", "answering"): 1, ("hasher", "silent"): 0, ("hasher", "gone"): 1}
    r.token("unit/alive/hasher/0-of-2", True)
    r.answered([status("hasher", "0-of-2")])
    assert r.report()["hasher/0-of-2"]["state"] == "answering"
    r.token("unit/alive/hasher/0-of-2", False)
    clock.now += 61
    r.answered([status("hasher", "1-of-2")])
    assert list(r.report()) == ["hasher/1-of-2"]  # scaled down, long ago


def test_a_worker_seen_by_its_token_that_never_answers_turns_silent():
    r, clock = roster()
    r.token("unit/alive/trainlog/log", True)
    assert r.report()["trainlog/log"]["state"] == "answering"  # just seen: not yet overdue
    clock.now += 4
    assert r.report()["trainlog/log"] == {"role": "trainlog", "state": "silent", "silent_s": 4.0, "pid": None, "host": None}


def test_what_is_not_a_worker_is_ignored():
    r, _ = roster()
    r.token("unit/alive/learner", True)  # no id
    r.answered([{"role": 3, "id": "x"}, {"id": "y"}, {}])
    assert r.report() == {}
