"""The fleet end to end, against a real Zenoh router on loopback (`stacklsh up`).

One fleet (two hashers, two code shards) serves the file's tests, in any order: the tests that
need a model take the ``lesson`` fixture, which teaches the fleet its model once. Labelled clouds
are learned; scans come back labelled; HTTP and the bus agree; no process has scikit-learn
loaded; bad messages are counted and dropped; a learner killed with SIGKILL resumes from its
state. A fleet of their own: a fresh fleet is not ready, and stops cleanly; a fleet started with
a model serves it.
"""

from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from bench.rigs import alive, child_pids, role_of, wait_until
from stacklsh.codec import encode_array
from stacklsh.configs import FLEET
from stacklsh.synthetic import street_scene
from worker.localfleet import running_fleet
from worker.messages import decode_labels, encode_cloud

MSGPACK = "application/msgpack"
TRAIN = [street_scene(15_000, seed=100 + i) for i in range(4)]
SCAN = street_scene(15_000, seed=200)
TOTAL = sum(int((l != 255).sum()) for _, l in TRAIN)


def by_id(statuses, ident):
    return next((s for s in statuses if s["id"] == ident), None)


@pytest.fixture(scope="module")
def lesson(fleet):
    """The shared fleet taught its model, once for the file: TRAIN (three clouds on the bus, one
    over HTTP), then TRAIN again, now that the hashers have learners to draw out-of-fold context
    rows from. What was seen on the way: the HTTP answer, the model and the fleet's status after
    the first pass, the model after the second."""
    c = fleet.client
    for i, (p, l) in enumerate(TRAIN[:3]):
        c.train(f"street-{i}", i, p, l)
    # one more through HTTP: the gateway puts it on the bus
    p, l = TRAIN[3]
    http_answer = c.post("/v1/train", encode_cloud("street-3", 3, p, l), MSGPACK)
    first = c.wait_for(lambda: (m := c.model_info())["points_learned"] >= TOTAL and m, 120, f"{TOTAL} points learned\n{fleet.log()}")
    # a hasher busy compiling its kernels (a fresh checkout) may miss one status query
    status = c.wait_for(lambda: (st := c.status()) and sum(s["role"] == "hasher" for s in st) == 2 and st, 60, "both hashers' status")
    for i, (p, l) in enumerate(TRAIN):
        c.train(f"street-{i}", 10 + i, p, l)
    second = c.wait_for(lambda: (m := c.model_info())["points_learned"] >= 2 * TOTAL and m["stacked"] and m, 120, f"the stacker\n{fleet.log()}")
    return SimpleNamespace(http_answer=http_answer, first=first, status=status, second=second)


@pytest.fixture
def taught(fleet, lesson):
    """The shared fleet with its model: its code shards caught up with the training log (what
    a test before trained included) and the gateway's model holding shard 0's last part. (Not
    the context learner: once a test has taken its state away, what it had learned is gone for
    good, the log having let go of the clouds every learner had.)"""
    c = fleet.client

    def shards_caught_up():
        lag = c.model_info().get("learners") or {}
        shards = [v for ident, v in lag.items() if ident.startswith("shard-")]
        if len(shards) != 2 or not all(v["reported"] and v["points_behind"] == 0 for v in shards):
            return False
        shard_0 = by_id(c.status(), "shard-0-of-2")
        return shard_0 is not None and c.model_info()["points_learned"] == shard_0["points_learned"]

    c.wait_for(shards_caught_up, 120, f"the code shards to catch up\n{fleet.log()}")
    return fleet


def test_a_fresh_fleet_is_alive_but_not_ready_and_stops_cleanly(tmp_path):
    with running_fleet(tmp_path, "fresh", hashers=2, shards=2) as fleet:
        c = fleet.client
        assert c.get("/healthz")[0] == 200
        status, body = c.get("/readyz")
        assert status == 503 and body["ready"] is False
        p, _ = SCAN
        status, body = c.post("/v1/classify", encode_cloud("early", 1, p[:100]), MSGPACK)
        assert status == 503, body
        # a scan is answered all the same: no class yet, model version 0
        c.scan("early", 2, p[:100])
        doc, _ = c.labels("early", 2, timeout=30)
        assert doc["model_version"] == 0 and (doc["labels"] == 255).all() and len(doc["labels"]) == 100
        # and once it has learned (its learners hold state to keep), SIGTERM stops every process
        p, l = TRAIN[0]
        c.train("street-0", 0, p, l)
        learned = int((l != 255).sum())
        c.wait_for(lambda: c.model_info()["points_learned"] >= learned, 120, f"{learned} points learned\n{fleet.log()}")
        pids = child_pids(fleet.process.pid)
        assert len(pids) >= 7  # router, 2 shards, context learner, training log, 2 hashers, gateway
        fleet.process.send_signal(signal.SIGTERM)
        assert fleet.process.wait(timeout=60) == 0
        wait_until(lambda: not any(alive(p) for p in pids), f"every process of the fleet to end\n{fleet.log()}", timeout=10, poll_s=0.2)


def test_labelled_clouds_are_learned(fleet, lesson):
    status, body = lesson.http_answer
    assert status == 200, body
    assert json.loads(body)["accepted"] == int((TRAIN[3][1] != 255).sum())
    # every labelled point counted once: not once per code of its ball, nor once per hasher
    assert lesson.first["points_learned"] == TOTAL
    hashers = [s for s in lesson.status if s["role"] == "hasher"]
    # an entry the learners are slow to take (their first batch compiles its kernels in a
    # fresh checkout) goes out again after 5 s, and a hasher sends its points a second time
    redelivered = (by_id(lesson.status, "log") or {}).get("counts", {}).get("entries_redelivered", 0)
    sent = sum(h["counts"].get("points_sent", 0) for h in hashers)
    most = max(int((l != 255).sum()) for _, l in TRAIN)
    assert len(hashers) == 2 and TOTAL <= sent <= TOTAL + redelivered * most, (sent, TOTAL, redelivered)
    # the second pass
    info = lesson.second
    assert info["points_learned"] == 2 * TOTAL
    assert info["version"] > 0 and info["codes_populated"] > 0
    assert info["bits"] == 4 and info["folds"] == FLEET.folds and info["scale"] == 1.0 and info["classes"][0] == "vegetation"
    assert fleet.client.get("/readyz")[0] == 200


def labelled_by_the_settled_model(c, frame, points, fleet, seq=1):
    """The labels of a scan of ``points``, sent once the model has settled and sent again (at
    most twice more) while the hasher that labels it still holds an older one."""
    for attempt in range(3):
        version = _settled_version(c)
        c.scan(frame, seq + attempt, points)
        got = c.labels(frame, seq + attempt, timeout=60)
        assert got is not None, fleet.log()
        doc, _ = got
        if doc["model_version"] >= version:
            break
    assert doc["model_version"] >= version, f"labelled by version {doc['model_version']}, the fleet's is {version}\n{fleet.log()}"
    return doc


def assert_labelled_well(c, frame, fleet):
    doc = labelled_by_the_settled_model(c, frame, SCAN[0], fleet)
    assert doc["frame"] == frame and doc["model_version"] > 0
    assert (doc["labels"] == SCAN[1]).mean() > 0.85


def test_a_scan_comes_back_labelled(taught):
    fleet = taught
    c = fleet.client
    p, truth = SCAN
    doc = labelled_by_the_settled_model(c, "scan-a", p, fleet, seq=7)
    assert doc["frame"] == "scan-a" and doc["seq"] >= 7
    assert doc["labels"].shape == (len(p),) and doc["labels"].dtype == np.uint8
    assert doc["model_version"] > 0 and doc["latency_ms"] > 0
    assert (doc["labels"] == truth).mean() > 0.85


def test_each_sensors_answers_come_in_the_order_of_its_scans(taught):
    """Two hashers, each with two threads, share one sensor's scans: a large scan, then at
    once a small one, whose labels are done first and wait for the large one's."""
    c = taught.client
    large, _ = street_scene(60_000, seed=300)
    small = large[:2_000]
    arrivals = {}
    for first in range(100, 120, 2):
        c.scan("ordered", first, large, sensor="ordered")
        c.scan("ordered", first + 1, small, sensor="ordered")
        for seq in (first, first + 1):
            got = c.labels("ordered", seq, timeout=60)
            assert got is not None, f"scan {seq} not answered\n{taught.log()}"
            assert got[0]["status"] == "labelled", got[0]
            arrivals[seq] = got[1]
    assert sorted(arrivals, key=arrivals.get) == sorted(arrivals)


def _settled_version(c, quiet_s=2.0, timeout=60):
    """Wait until the model version stops moving (the learners have published their last)."""
    deadline = time.monotonic() + timeout
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        v = c.model_info()["version"]
        if v != last:
            last, since = v, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return v
        time.sleep(0.25)
    raise TimeoutError("the model version kept moving")


def test_http_classify_gives_the_bus_labels(taught):
    c = taught.client
    p, _ = SCAN
    for attempt in range(3):
        version = _settled_version(c)
        c.scan("scan-b", attempt, p)
        bus, _ = c.labels("scan-b", attempt, timeout=60)
        status, body = c.post("/v1/classify", encode_cloud("scan-b", attempt, p), MSGPACK, accept=MSGPACK)
        assert status == 200, body
        http = decode_labels(body)
        if bus["model_version"] == http["model_version"] == version:
            break
    assert bus["model_version"] == http["model_version"]
    assert np.array_equal(bus["labels"], http["labels"])
    # JSON in, JSON out: the labels msgpack gets for the same points
    small = p[:2000]
    status, body = c.post("/v1/classify", json.dumps({"frame": "j", "seq": 1, "points": small.tolist()}).encode(), "application/json")
    assert status == 200, body
    as_json = json.loads(body)
    status, body = c.post("/v1/classify", encode_cloud("j", 1, small), MSGPACK, accept=MSGPACK)
    as_msgpack = decode_labels(body)
    if as_json["model_version"] == as_msgpack["model_version"]:
        assert as_json["labels"] == as_msgpack["labels"].tolist()


def roles_with_scikit_learn(fleet) -> list[str]:
    """The roles of the fleet's processes (the supervisor's among them) that have scikit-learn
    mapped: about 1.2 s and 70 MiB of imports a process, which a fleet never needs."""
    roles = []
    for pid in [fleet.process.pid, *child_pids(fleet.process.pid)]:
        try:
            maps = Path(f"/proc/{pid}/maps").read_text()
        except OSError:
            continue
        if "/sklearn/" in maps:
            roles.append(role_of(pid))
    return sorted(roles)


def test_no_process_of_the_fleet_loads_scikit_learn(taught):
    # every role has worked: learned (the lesson), labelled a scan, answered HTTP
    c = taught.client
    p, _ = SCAN
    c.scan("sklearn", 1, p)
    assert c.labels("sklearn", 1, timeout=60) is not None, taught.log()
    status, body = c.post("/v1/classify", encode_cloud("sklearn", 2, p), MSGPACK)
    assert status == 200, body
    assert roles_with_scikit_learn(taught) == []


def test_bad_messages_are_counted_and_dropped(taught):
    fleet = taught
    c = fleet.client
    k = c.keys
    garbage = b"\xc1 not msgpack"
    good = SCAN[0][:1000]
    bad_clouds = [
        garbage,
        msgpack.packb({"frame": "x", "seq": 1, "points": encode_array(good), "colour": 3}),  # unknown field
        msgpack.packb({"frame": "x", "seq": 1, "points": encode_array(good.ravel())}),  # wrong shape
        msgpack.packb({"frame": "x", "seq": 1, "points": encode_array(np.full((10, 3), np.nan, np.float32))}),  # NaN
        msgpack.packb({"frame": "x", "seq": 1, "points": {"dtype": "<f4", "shape": [10, 3], "data": b"short"}}),  # bytes
    ]
    for payload in bad_clouds:
        c.put_raw(k.scan("bad"), payload)
        c.put_raw(k.train("bad"), payload)
    c.put_raw(k.train("bad"), encode_cloud("x", 1, good))  # a training cloud without labels
    c.put_raw(k.learn(3), garbage)
    c.put_raw(k.learn(3), msgpack.packb({"encoding": 1, "rows": encode_array(np.zeros((2, 2), np.float32)), "labels": encode_array(np.zeros(2, np.uint8)), "folds": encode_array(np.zeros(2, np.uint8))}))
    c.put_raw(k.learn("banana"), garbage)
    c.put_raw(k.learn_context, garbage)
    c.put_raw(k.model("shard/0"), garbage)
    c.put_raw(k.model("bootstrap"), garbage)

    def rejected():
        st = c.status()
        h, l0, ctx, gw, tl = by_id(st, "0-of-2"), by_id(st, "shard-0-of-2"), by_id(st, "context"), by_id(st, "127.0.0.1:" + c.http.rsplit(":", 1)[1]), by_id(st, "log")
        if None in (h, l0, ctx, gw, tl):
            return None
        scans = sum(v for key, v in h["rejected"].items() if key.startswith("scan:"))
        trains = sum(v for key, v in tl["rejected"].items() if key.startswith("train:"))  # the training log takes the puts on train/**
        learns = sum(v for key, v in l0["rejected"].items() if key.startswith("learn:"))
        ok = scans >= 5 and trains >= 6 and learns >= 3 and ctx["rejected"].get("learn:not_msgpack", 0) >= 1
        ok = ok and gw["rejected"].get("model:not_msgpack", 0) >= 1 and l0["rejected"].get("bootstrap:bad_model", 0) >= 1
        return (h, l0, tl) if ok else None

    h, l0, tl = c.wait_for(rejected, 30, "the rejections to be counted")
    assert h["rejected"]["scan:not_msgpack"] >= 1 and h["rejected"]["scan:unknown_field"] >= 1
    assert h["rejected"]["scan:shape"] >= 1 and h["rejected"]["scan:nan"] >= 1 and tl["rejected"]["train:schema"] >= 1
    assert l0["rejected"]["learn:encoding"] >= 1 and l0["rejected"]["learn:bad_key"] >= 1
    # and the fleet goes on labelling
    assert_labelled_well(c, "after-bad", fleet)
    # over HTTP too: clear 4xx answers that name the problem
    status, body = c.post("/v1/classify", garbage, MSGPACK)
    assert status == 400 and b"not_msgpack" in body
    status, body = c.post("/v1/classify", b"{}", "text/csv")
    assert status == 415
    # an oversized body is refused from its Content-Length, before it is read
    host, port = c.http.rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port), timeout=30)
    conn.putrequest("POST", "/v1/classify")
    conn.putheader("Content-Type", "application/octet-stream")
    conn.putheader("Content-Length", str(9 << 20))
    conn.endheaders()
    conn.send(b"\0" * 65536)
    response = conn.getresponse()
    assert response.status == 413 and b"limit" in response.read()
    conn.close()
    assert c.get("/healthz")[0] == 200


def test_a_killed_learner_resumes_from_its_state(taught):
    fleet = taught
    c = fleet.client
    before = c.wait_for(lambda: by_id(c.status(), "shard-0-of-2"), 20, "learner shard 0")
    os.kill(before["pid"], signal.SIGKILL)
    after = c.wait_for(lambda: (s := by_id(c.status(), "shard-0-of-2")) and s["pid"] != before["pid"] and s, 60, f"learner shard 0 to come back\n{fleet.log()}")
    assert after["points_learned"] == before["points_learned"] > 0
    assert after["version"] >= before["version"]
    assert c.wait_for(lambda: c.model_info()["points_learned"] == before["points_learned"], 20, "the resumed part")
    assert_labelled_well(c, "after-kill", fleet)


def test_a_context_learner_that_lost_its_state_takes_the_encoding_back_from_the_shards(taught):
    fleet = taught
    c = fleet.client
    before = c.wait_for(lambda: by_id(c.status(), "context"), 20, "the context learner")
    encoding = c.model_info()["encoding"]
    (fleet.log_path.parent / "test-state" / "context.part").unlink()
    os.kill(before["pid"], signal.SIGKILL)
    after = c.wait_for(lambda: (s := by_id(c.status(), "context")) and s["pid"] != before["pid"] and s, 60, f"the context learner to come back\n{fleet.log()}")
    assert after["encoding"] == before["encoding"] == encoding
    # and the fleet learns on: a hasher's rows of the same encoding reach every learner
    def refused_for_encoding():
        return sum(v for s in c.status() for k, v in s["rejected"].items() if k == "learn:encoding")

    refused = refused_for_encoding()
    learned = c.model_info()["points_learned"]
    p, lab = TRAIN[0]
    c.train("after-context-loss", 1, p, lab)
    total = learned + int((lab != 255).sum())
    c.wait_for(lambda: c.model_info()["points_learned"] >= total, 60, f"{total} points learned\n{fleet.log()}")
    assert c.model_info()["encoding"] == encoding
    assert refused_for_encoding() == refused


def served_by_every_process(c, bits: int) -> bool:
    """The gateway's model is stacked, of ``bits`` bits, and every hasher holds the same (its
    version, the sum of its parts' versions, is the gateway's): every part has landed."""
    info = c.model_info()
    hashers = [s.get("model_version") for s in c.status() if s["role"] == "hasher"]
    return info.get("bits") == bits and bool(info.get("stacked")) and bool(hashers) and set(hashers) == {info["version"]}


def test_a_fleet_bootstrapped_with_a_model_labels_as_the_model_does(tmp_path):
    """`stacklsh up --model` and `stacklsh publish-model`: the fleet serves the batch model."""
    from stacklsh.model import StackedLSHClassifier
    from stacklsh.snapshot import save_model

    # small clouds, C=0.001 and 2 folds: any model will do (2 s a fit, where the defaults and
    # 3 folds take 7 s, and two fits of TRAIN's size a minute of CI)
    train = [street_scene(6_000, seed=300 + i) for i in range(2)]
    first = StackedLSHClassifier(bits=4, folds=2, C=0.001, features="paper").fit(*train[0])
    second = StackedLSHClassifier(bits=3, folds=2, C=0.001, features="paper", random_state=7).fit(*train[1])
    save_model(first, tmp_path / "first.slh")
    save_model(second, tmp_path / "second.slh")
    points = SCAN[0]
    with running_fleet(tmp_path, "boot", features=None, bits=None, model=str(tmp_path / "first.slh")) as f:
        c = f.client
        c.wait_for(lambda: c.get("/readyz")[0] == 200 and served_by_every_process(c, bits=4), 60, f"the bootstrapped model\n{f.log()}")
        assert c.model_info()["bits"] == 4 and c.model_info()["points_learned"] == int((train[0][1] != 255).sum())
        c.scan("boot", 1, points)
        doc, _ = c.labels("boot", 1, timeout=60)
        assert np.array_equal(doc["labels"], first.predict(points))

        out = subprocess.run(
            [sys.executable, "-m", "cli.main", "publish-model", str(tmp_path / "second.slh"), "--connect", c.connect, "--prefix", "boot"],
            check=False, capture_output=True, text=True, timeout=60,
        )
        assert out.returncode == 0, out.stderr
        c.wait_for(lambda: served_by_every_process(c, bits=3), 60, f"the published model in every process\n{f.log()}")
        c.scan("boot", 2, points)
        doc, _ = c.labels("boot", 2, timeout=60)
        assert np.array_equal(doc["labels"], second.predict(points))
        assert roles_with_scikit_learn(f) == []  # nor to take a model in, at start or published
