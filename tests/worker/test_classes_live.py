"""A class added to a running fleet (`stacklsh up`): over HTTP and the bus, no process restarts,
scans answered throughout, the new class learned from the next labelled clouds, and the
change kept through a SIGKILL of every learner and of the training log."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import yaml

from cli.main import main as stacklsh
from stacklsh.synthetic import street_scene
from worker.client import ClassChangeRefused
from worker.localfleet import running_fleet

# the synthetic street's classes but its facades (label 4), which the test adds
FOUR = {"classes": [{"name": "vegetation", "reads": [3, 4, 5]}, {"name": "wire", "reads": [14]}, {"name": "pole", "reads": [64]},
                    {"name": "ground", "reads": [2]}], "ignore": [0, 1]}
LEARNERS = ("shard-0-of-1", "context")


def street(seed, *, with_facades):
    points, labels = street_scene(12_000, seed=seed)
    labels = labels.astype(np.uint8)
    if not with_facades:
        labels[labels == 4] = 255
    return points, labels


def pids(client):
    return {s["id"]: s["pid"] for s in client.status()}


def classes_of(client):
    return [c["name"] for c in client.model_info()["class_table"]["classes"]]


def test_a_class_added_to_a_running_fleet_is_learned_and_kept(tmp_path, capsys):
    table = tmp_path / "four.yaml"
    table.write_text(yaml.safe_dump(FOUR))
    test_points, test_labels = street_scene(8_000, seed=99)
    facades = test_labels == 4
    with running_fleet(tmp_path, "classes", env={"STACKLSH_CLASSES": str(table)}) as fleet:
        c = fleet.client
        learned = 0
        for i in range(3):
            points, labels = street(60 + i, with_facades=False)
            c.train("before", i, points, labels)
            learned += int((labels != 255).sum())
            c.wait_for(lambda n=learned: c.model_info()["points_learned"] >= n, 120, f"cloud {i}\n{fleet.log()}")
        c.wait_for(lambda: c.model_info()["stacked"], 60, f"the final classifier\n{fleet.log()}")
        before = pids(c)
        status, read = c.get("/v1/classes")
        assert status == 200, read
        assert [x["name"] for x in read["class_table"]["classes"]] == ["vegetation", "wire", "pole", "ground"] and read["class_changes"] == []

        # refusals: a code another class reads, a table that changed since it was read
        status, body = c.post("/v1/classes", json.dumps({"op": "add", "name": "facade", "reads": [5]}).encode(), "application/json")
        assert status == 400 and json.loads(body)["detail"]["reason"] == "bad_change", body
        status, body = c.post("/v1/classes", json.dumps({"op": "add", "name": "facade", "reads": [6], "encoding": "0"}).encode(), "application/json")
        assert status == 409 and json.loads(body)["detail"]["reason"] == "conflict", body

        c.scan("during", 0, test_points)
        status, body = c.post("/v1/classes", json.dumps({"op": "add", "name": "facade", "reads": [6], "encoding": read["encoding"]}).encode(),
                              "application/json")
        assert status == 200, body
        assert json.loads(body)["made"] == "added class 'facade' (reads [6])"
        c.scan("during", 1, test_points)
        for seq in (0, 1):  # answered across the change
            answer, _ = c.labels("during", seq, timeout=60)
            assert answer["status"] == "labelled" and answer["labels"].max() < 4
        # the gateway (and the hashers) take the table with shard 0's part on it
        c.wait_for(lambda: classes_of(c) == ["vegetation", "wire", "pole", "ground", "facade"], 30, f"the new table\n{fleet.log()}")

        for i in range(2):
            points, labels = street(70 + i, with_facades=True)
            c.train("after", i, points, labels)
            learned += int((labels != 255).sum())
            c.wait_for(lambda n=learned: c.model_info()["points_learned"] >= n, 120, f"cloud {i} with facades\n{fleet.log()}")
        c.wait_caught_up()
        c.scan("learned", 0, test_points)
        answer, _ = c.labels("learned", 0, timeout=60)
        recall = (answer["labels"][facades] == 4).mean()
        assert recall > 0.3, recall
        assert pids(c) == before, "no process restarted"

        # the operator's command: the same table, read on the bus
        assert stacklsh(["classes", "--connect", fleet.client.connect, "--prefix", "classes", "--json"]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert shown["class_changes"] == [{"op": "add", "name": "facade", "reads": [6]}]

        # every learner and the training log killed at once: the change survives, and learning goes on
        for ident in (*LEARNERS, "log"):
            os.kill(before[ident], signal.SIGKILL)
        c.wait_for(lambda: all(pids(c).get(i) not in (None, before[i]) for i in (*LEARNERS, "log")), 60, f"restarts\n{fleet.log()}")
        assert len(c.classes()["class_table"]["classes"]) == 5
        points, labels = street(80, with_facades=True)
        assert c.train("after-kill", 0, points, labels)["accepted"] == int((labels != 255).sum())  # class 4 is the log's too
        learned += int((labels != 255).sum())
        c.wait_for(lambda: c.model_info()["points_learned"] >= learned, 120, f"the cloud after the kills\n{fleet.log()}")
        assert classes_of(c)[-1] == "facade"
        try:
            c.classes({"op": "remove", "name": "road"})
        except ClassChangeRefused as exc:
            assert exc.reason == "bad_change" and "no class 'road'" in str(exc)
        else:
            raise AssertionError("a change of a class that is not there was made")
