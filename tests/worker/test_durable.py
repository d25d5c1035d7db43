"""Nothing acknowledged is lost: a real fleet (`stacklsh up`) learns every labelled point the
training log acknowledged exactly once, while learners and the hasher are SIGKILLed and the
supervisor brings them back, and a fleet stopped with SIGTERM and started again on the same
state learns nothing twice."""

from __future__ import annotations

import os
import signal

from bench.rigs import alive, child_pids
from stacklsh.synthetic import street_scene
from worker.localfleet import running_fleet

CLOUDS = [street_scene(6000, seed=300 + i) for i in range(12)]
LEARNERS = ("shard-0-of-2", "shard-1-of-2", "context")


def by_id(statuses, ident):
    return next((s for s in statuses if s["id"] == ident), None)


def caught_up(client, acknowledged: int):
    """``/v1/model`` once every learner has learned every acknowledged point and the gateway
    holds the model of their parts, else None. (A learner reports how far it has learned to
    the log, and publishes its part to the gateway: either may come first. The model's count
    is awaited up to the acknowledged points, so a point learned twice still shows above them,
    and one lost keeps it below until the wait fails.)"""
    info = client.model_info()
    lag = info.get("learners") or {}
    if info.get("points_acknowledged") != acknowledged or set(lag) != set(LEARNERS) or not info.get("ready"):
        return None
    if info.get("points_learned", 0) < acknowledged:
        return None
    return info if all(v["points_behind"] == 0 and v["reported"] for v in lag.values()) else None


def kill(client, ident: str, fleet) -> int:
    """SIGKILL the worker ``ident``; wait for the supervisor to bring it back; its new pid."""
    old = client.wait_for(lambda: by_id(client.status(), ident), 30, ident)["pid"]
    os.kill(old, signal.SIGKILL)
    back = client.wait_for(lambda: (s := by_id(client.status(), ident)) and s["pid"] != old and s, 60, f"{ident} back\n{fleet.log()}")
    return back["pid"]


def test_every_acknowledged_point_is_learned_once_through_kills_and_restarts(tmp_path):
    with running_fleet(tmp_path, "durable", shards=2) as fleet:
        c = fleet.client
        acknowledged = 0
        for i, (points, labels) in enumerate(CLOUDS):
            answer = c.train("street", i, points, labels)
            assert answer["lsn"] == i + 1 and not answer["duplicate"]
            acknowledged += answer["accepted"]
            if i == 3:
                kill(c, "shard-1-of-2", fleet)  # rows in flight to it are lost: the log sends their entries again
            if i == 6:
                kill(c, "context", fleet)
            if i == 8:
                kill(c, "0-of-1", fleet)  # the hasher: the entries it had not turned into rows come again
        assert acknowledged == sum(int((lab != 255).sum()) for _, lab in CLOUDS)
        # a retried request (the same frame and seq) is acknowledged and learned once
        again = c.train("street", 0, *CLOUDS[0])
        assert again["duplicate"] and again["lsn"] == 1
        info = c.wait_for(lambda: caught_up(c, acknowledged), 120, f"every learner caught up\n{fleet.log()}")
        # the global learner (shard 0) counts every labelled row it learns: once each
        assert info["points_learned"] == acknowledged
        statuses = c.status()
        for ident in LEARNERS:
            assert by_id(statuses, ident)["log"]["through"] == len(CLOUDS), ident
        learned_before_restart = {ident: by_id(statuses, ident)["version"] for ident in LEARNERS}
        pids = child_pids(fleet.process.pid)
        fleet.process.send_signal(signal.SIGTERM)
        assert fleet.process.wait(timeout=60) == 0
        assert not [p for p in pids if alive(p)]
        # every process stopped on SIGTERM (its state saved): none had to be killed
        assert "killing it" not in fleet.log_path.read_text(errors="replace"), fleet.log()
    # the same state again: nothing learned twice, and the log knows every entry
    with running_fleet(tmp_path, "durable", shards=2) as fleet:
        c = fleet.client
        info = c.wait_for(lambda: caught_up(c, acknowledged), 60, f"the restarted fleet's report\n{fleet.log()}")
        assert info["points_learned"] == acknowledged
        statuses = c.status()
        for ident in LEARNERS:
            s = by_id(statuses, ident)
            assert s["counts"].get("entries_learned", 0) == 0, (ident, s["counts"])
            assert s["version"] >= learned_before_restart[ident]
        # one cloud more, the log's next entry: once every learner has learned it, whatever the
        # log would have sent again of the old entries (before it) has been learned too
        answer = c.train("street", len(CLOUDS), *CLOUDS[0])
        assert answer["lsn"] == len(CLOUDS) + 1 and not answer["duplicate"]
        info = c.wait_for(lambda: caught_up(c, acknowledged + answer["accepted"]), 60, f"the next entry learned\n{fleet.log()}")
        assert info["points_learned"] == acknowledged + answer["accepted"]
        statuses = c.status()
        for ident in LEARNERS:
            s = by_id(statuses, ident)
            assert s["counts"].get("entries_learned", 0) == 1, (ident, s["counts"])  # that one alone
