"""Hung, not dead: in a fleet under load (two hashers, two code shards; scans at 4 Hz and a
labelled cloud a second), a code shard, a hasher and the training log are each stopped
(SIGSTOP) for 20 s in turn, then continued (bench.chaos.hang_run, whose figures
docs/BENCHMARKS.md quotes).

While each is stopped, the scans sent after its first second are answered; the gateway's
roster (``GET /v1/model``, ``workers``) reports it; nothing acknowledged is lost; and no
process is started again (the supervisor restarts only what dies).
"""

from __future__ import annotations

import pytest

from bench.chaos import HUNG, hang_run
from stacklsh.synthetic import street_scene

HANG_S = 20.0


@pytest.fixture(scope="module")
def run():
    scan = street_scene(20_000, seed=1)[0]
    clouds = [street_scene(20_000, seed=10 + i) for i in range(6)]
    doc = hang_run(scan, clouds, hang_s=HANG_S, settle_s=5.0, scan_hz=4.0, train_hz=1.0)
    print("\nhung processes:", *(f"{s['role']}: {s['answered']}/{s['sent']} answered (latest {s['latest_answer_s']} s, {s['latest_answer_at_hasher_s']} s at the hasher), reported {s['reported_as']} "
                                 f"after {s['reported_s']} s" for s in doc["stops"]), sep="\n  ")
    return doc


def test_each_role_was_stopped_for_its_time(run):
    assert [s["role"] for s in run["stops"]] == list(HUNG)
    assert all(s["stopped_s"] >= HANG_S for s in run["stops"])


@pytest.mark.parametrize("role", HUNG)
def test_scans_are_answered_while_a_process_is_stopped(run, role):
    stop = next(s for s in run["stops"] if s["role"] == role)
    assert stop["sent"] >= 60, str(stop)  # a str, which pytest does not shorten
    assert stop["answered_share"] >= 0.95, str(stop)
    # a scan held for the stopped process would be answered once it is continued, up to 19 s
    # on; a hasher answers within its age limit (2 s: too_old after it) and the time to label
    # one scan, which the other tests of a 2-core CI machine have stretched past a second
    assert stop["latest_answer_s"] < HANG_S / 4, str(stop)


@pytest.mark.parametrize("role", HUNG)
def test_the_gateway_reports_the_stopped_process(run, role):
    stop = next(s for s in run["stops"] if s["role"] == role)
    assert stop["reported_as"] in ("silent", "gone") and stop["reported_s"] < 10, stop


def test_nothing_acknowledged_is_lost_and_nothing_is_restarted(run):
    assert run["points_acknowledged"] > 0 and run["learned_equals_acknowledged"], run
    assert all(lag["points_behind"] == 0 for lag in run["learners"].values()), run["learners"]
    assert run["restarts"] == 0 and run["same_processes"], run
