"""The fleet across three hosts: network namespaces made here (bench/netfleet.py), a router
on each, meshed over TLS with user/password and the roles' access control on every router
(worker/mesh.py; docs/SECURITY.md, "A mesh of routers"); shard 0 of 2 and the context learner
on host a, shard 1 on b, a hasher and the gateway on c. This process talks to c over a link of
its own: HTTP to the gateway, and the bus as the client role.

The scenario runs once (the fixture): the fleet learns labelled clouds over HTTP and labels
scans; the link between c and a is cut for 10 s while training clouds and scans keep coming,
then restored. Then host a is lost whole (every link of it down, its router and both its
learners cut off) for 30 s, and comes back. The tests then check that the fleet recovered by
itself, that what was acknowledged while the link was up is learned, and that what was
acknowledged during the cut is learned too (the training log sends again what the learners
on host a lack); that while host a was lost scans were labelled and the gateway reported its
learners gone, and that once it was back every point acknowledged was learned; and that a
router refuses a client or a router without the right password or with a certificate of
another CA.

Skipped where namespaces cannot be made (not root, no iproute2).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field

import pytest
import zenoh

from bench.netfleet import ROOT, mesh_fleet, unavailable
from stacklsh.synthetic import street_scene
from worker.bus import zenoh_config
from worker.messages import encode_cloud
from worker.tls import make_ca, make_certificate

REASON = unavailable(root_link=True)
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

PREFIX = "mh"
MSGPACK = "application/msgpack"
CUT = ("c", "a")  # the hasher's and the gateway's host, and the host of shard 0 and the context learner
CUT_S = 10.0
LOST = "a"  # the host lost whole: shard 0 and the context learner, with their router
LOST_S = 30.0
POINTS = 6000  # a cloud's points: small, so that the two cores of a CI runner keep up
RECOVER_S = 60.0  # the bound on every step of the recovery


def cloud(seed: int):
    return street_scene(POINTS, seed=seed)


@dataclass
class Run:
    """What the scenario saw: clouds acknowledged by window (frame -> points accepted), scans, times."""

    fleet: object
    before: dict[str, int] = field(default_factory=dict)
    during: dict[str, int] = field(default_factory=dict)
    after: dict[str, int] = field(default_factory=dict)
    refused_during: int = 0  # training clouds not acknowledged during the cut (an error, or no answer in time)
    first_accuracy: float = 0.0
    scans_during: list[bool] = field(default_factory=list)  # labelled or not, each scan of the cut
    classified_during: list[int] = field(default_factory=list)  # HTTP statuses of the cut's classify requests (0: no answer)
    cut_at: float = 0.0
    restored_at: float = 0.0
    rerouted_s: float | None = None  # cut -> the first of the cut's clouds learned (through b, once the routers gave the link up)
    relinked_s: float | None = None  # restore -> the routers of c and a hold a TCP connection again
    labelled_s: float | None = None  # restore -> the first scan sent after the restore labelled
    caught_up_s: float | None = None  # restore -> learning caught up: the clouds trained after the relink learned, both shards' parts fresh
    learned_before_after: int = 0  # points learned once the cut's clouds were (learned or lost), before the clouds after it
    after_learned_s: float | None = None  # the clouds after the relink: sent -> learned
    model_after: dict = field(default_factory=dict)
    # host a lost whole
    lost_trained: dict[str, int] = field(default_factory=dict)  # clouds acknowledged while it was lost
    lost_scans: list[bool] = field(default_factory=list)  # labelled or not, each scan while it was lost
    lost_reported: dict[str, str] = field(default_factory=dict)  # worker -> the state GET /v1/model gave it last while a was lost
    lost_reported_s: float | None = None  # loss -> both of a's learners reported gone
    lost_learned_s: float | None = None  # its return -> every point acknowledged learned
    lost_model: dict = field(default_factory=dict)

    def total(self, *windows: str) -> int:
        return sum(sum(getattr(self, w).values()) for w in windows)


def train(c, frame: str, seq: int, timeout: float = 8.0) -> int | None:
    """POST /v1/train; the points the gateway acknowledged, or None (refused or no answer in time)."""
    points, labels = cloud(seq)
    try:
        status, body = c.post("/v1/train", encode_cloud(frame, seq, points, labels), MSGPACK, timeout=timeout)
    except OSError:
        return None
    return json.loads(body)["accepted"] if status == 200 else None


def classify(c, seq: int, timeout: float = 5.0) -> int:
    points, _ = cloud(10_000 + seq)
    try:
        return c.post("/v1/classify", encode_cloud("probe", seq, points[:2000]), MSGPACK, timeout=timeout)[0]
    except OSError:
        return 0


def scan_labelled(c, seq: int, timeout: float) -> dict | None:
    """A scan on the bus and its labels (from a model), or None within ``timeout``."""
    points, _ = cloud(20_000 + seq)
    c.scan("probe", seq, points)
    got = c.labels("probe", seq, timeout=timeout)
    return got[0] if got is not None and got[0]["model_version"] > 0 else None


def _s(seconds: float | None) -> str:
    return "never" if seconds is None else f"{seconds:.1f} s"


def learned(c) -> int:
    return c.model_info()["points_learned"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("multihost")
    with mesh_fleet(tmp, PREFIX) as fleet:
        c, hosts = fleet.client, fleet.hosts
        r = Run(fleet)
        # -- the link up: learn, label ------------------------------------------------------------
        for seq in range(3):
            r.before[f"before-{seq}"] = train(c, f"before-{seq}", seq)
        assert None not in r.before.values(), r.before
        c.wait_for(lambda: learned(c) >= r.total("before"), RECOVER_S, f"{r.total('before')} points learned\n{fleet.log()}")
        scan = c.wait_for(lambda: scan_labelled(c, 0, 2.0), RECOVER_S, f"a scan labelled\n{fleet.log()}")
        r.first_accuracy = float((scan["labels"] == cloud(20_000)[1]).mean())
        assert classify(c, 0) == 200
        # -- the cut: training clouds and scans keep coming ----------------------------------------
        restored = threading.Event()

        def restore():
            hosts.restore(*CUT)
            r.restored_at = time.monotonic()
            restored.set()

        timer = threading.Timer(CUT_S, restore)
        at_cut = learned(c)
        hosts.cut(*CUT)
        r.cut_at = time.monotonic()
        timer.start()
        try:
            seq = 100
            while not restored.is_set():
                tick = time.monotonic()
                accepted = train(c, f"during-{seq}", seq)  # one answered after the restore was sent during the cut
                if accepted is None:
                    r.refused_during += 1
                else:
                    r.during[f"during-{seq}"] = accepted
                if restored.is_set():
                    break
                r.classified_during.append(classify(c, seq))
                r.scans_during.append(scan_labelled(c, seq, 0.5) is not None)
                if r.rerouted_s is None and learned(c) > at_cut:
                    r.rerouted_s = time.monotonic() - r.cut_at
                seq += 1
                restored.wait(max(0.0, 1.0 - (time.monotonic() - tick)))
        finally:
            timer.join()
        # -- the restore: the fleet recovers by itself ---------------------------------------------
        deadline = r.restored_at + RECOVER_S
        seq = 1000
        while (r.relinked_s is None or r.labelled_s is None) and time.monotonic() < deadline:
            if r.relinked_s is None and hosts.linked(*CUT):
                r.relinked_s = time.monotonic() - r.restored_at
            if r.labelled_s is None and scan_labelled(c, seq, 0.5) is not None:
                r.labelled_s = time.monotonic() - r.restored_at
            seq += 1
            time.sleep(0.1)
        if r.relinked_s is not None:
            # what the cut's clouds left to learn is learned (no learner behind the training log,
            # the gateway's model settled on their parts): then what comes next is learned, or
            # not, on its own
            try:
                c.wait_caught_up(timeout=max(1.0, deadline - time.monotonic()))
            except TimeoutError:
                pass  # the recovery's test says what did not come back
            r.learned_before_after = learned(c)
            sent = time.monotonic()
            for seq in range(200, 202):
                r.after[f"after-{seq}"] = train(c, f"after-{seq}", seq)

            def caught_up():
                info = c.model_info()
                age = time.monotonic() - r.restored_at
                fresh = all(info["parts"].get(f"shard/{i}", {}).get("age_s", age) < age for i in (0, 1))
                return info["points_learned"] >= r.learned_before_after + r.total("after") and fresh

            while time.monotonic() < deadline and not r.caught_up_s:
                if caught_up():
                    r.caught_up_s = time.monotonic() - r.restored_at
                    r.after_learned_s = time.monotonic() - sent
                time.sleep(0.1)
        r.model_after = c.model_info()
        lose_a_host(c, hosts, r)
        print(f"\nseveral hosts: cut {CUT[0]}-{CUT[1]} for {CUT_S:.0f} s; cut -> learning again through b {_s(r.rerouted_s)}; restore -> routers relinked {_s(r.relinked_s)}, "
              f"-> first scan labelled {_s(r.labelled_s)}, -> learning caught up {_s(r.caught_up_s)} (the clouds after the relink learned in {_s(r.after_learned_s)}); during the cut "
              f"{sum(r.scans_during)}/{len(r.scans_during)} bus scans labelled, {r.classified_during.count(200)}/{len(r.classified_during)} "
              f"HTTP classify answered, {len(r.during)}/{len(r.during) + r.refused_during} training clouds acknowledged; "
              f"points learned {r.model_after['points_learned']} of {r.total('before', 'during', 'after')} acknowledged "
              f"({r.total('before', 'after')} while the link was up); host {LOST} lost for {LOST_S:.0f} s: {sum(r.lost_scans)}/{len(r.lost_scans)} scans labelled, "
              f"{len(r.lost_trained)} clouds acknowledged, its learners reported gone after {_s(r.lost_reported_s)}, "
              f"every acknowledged point learned {_s(r.lost_learned_s)} after its return")
        yield r


#: the learners on host a, as the gateway's roster names them
LOST_WORKERS = ("learner/shard-0-of-2", "learner/context")


def lose_a_host(c, hosts, r: Run) -> None:
    """Host a lost whole for LOST_S while training clouds and scans keep coming, then back."""
    lost_at = time.monotonic()
    hosts.isolate(LOST)
    try:
        seq = 3000
        while time.monotonic() - lost_at < LOST_S:
            tick = time.monotonic()
            accepted = train(c, f"lost-{seq}", seq)
            if accepted is not None:
                r.lost_trained[f"lost-{seq}"] = accepted
            r.lost_scans.append(scan_labelled(c, seq, 0.5) is not None)
            try:
                workers = c.model_info().get("workers") or {}
            except (RuntimeError, OSError):
                workers = {}
            r.lost_reported = {w: workers[w]["state"] for w in LOST_WORKERS if w in workers}
            if r.lost_reported_s is None and all(r.lost_reported.get(w) == "gone" for w in LOST_WORKERS):
                r.lost_reported_s = time.monotonic() - lost_at
            seq += 1
            time.sleep(max(0.0, 1.0 - (time.monotonic() - tick)))
    finally:
        hosts.rejoin(LOST)
    back = time.monotonic()
    want = r.total("before", "during", "after", "lost_trained")

    def recovered() -> bool:
        try:
            r.lost_model = c.model_info()
        except (RuntimeError, OSError):
            r.lost_model = {}
        if r.lost_learned_s is None and r.lost_model.get("points_learned") == want:
            r.lost_learned_s = time.monotonic() - back
        workers = r.lost_model.get("workers") or {}
        # and the roster has heard a's learners again (it asks every second)
        return r.lost_learned_s is not None and all(workers.get(w, {}).get("state") == "answering" for w in LOST_WORKERS)

    try:
        c.wait_for(recovered, RECOVER_S, "host a's learners back and every acknowledged point learned", poll_s=0.5)
    except TimeoutError:
        pass  # the tests say what did not come back


def test_the_fleet_learns_and_labels_across_three_hosts(run):
    assert set(run.fleet.hosts.names) == {"a", "b", "c"} and run.fleet.hosts.neighbours("c") == ["a", "b", ROOT]
    statuses = {(s["role"], s["id"]) for s in run.fleet.client.status()}
    assert {("learner", "shard-0-of-2"), ("learner", "shard-1-of-2"), ("learner", "context"), ("hasher", "0-of-1")} <= statuses, statuses
    assert run.first_accuracy > 0.6, run.first_accuracy


def test_the_fleet_recovers_by_itself_after_a_cut_link(run):
    """Within a bound of the restore: the routers link again, a scan is labelled, and what was
    accepted while the link was up is learned, both shards' parts published since the restore."""
    log = run.fleet.log()
    assert run.relinked_s is not None, f"the routers of {CUT} did not link again\n{log}"
    assert run.labelled_s is not None, f"no scan labelled after the restore\n{log}"
    assert run.caught_up_s is not None, f"learning did not catch up: {run.model_after}, {run.total('before', 'after')} accepted while up\n{log}"
    assert run.model_after["points_learned"] >= run.learned_before_after + run.total("after") >= run.total("before", "after")
    assert {"shard/0", "shard/1"} <= set(run.model_after["parts"])


def test_clouds_acknowledged_during_the_cut_are_learned(run):
    """Every cloud the gateway acknowledged during the cut is learned once the link is back:
    the learn rows the hasher sent towards host a before the routers gave the dead link up
    (the lease) were dropped with it, and the training log sends their entries again."""
    assert run.during, "no training cloud was acknowledged during the cut"
    c, want = run.fleet.client, run.total("before", "during", "after", "lost_trained")  # what host a's loss added, too
    deadline = time.monotonic() + 30
    while learned(c) < want and time.monotonic() < deadline:
        time.sleep(0.25)
    assert learned(c) == want


def test_labelling_goes_on_while_a_host_is_lost_and_its_learners_are_reported_gone(run):
    assert len(run.lost_scans) >= LOST_S * 0.5, run.lost_scans
    assert sum(run.lost_scans) >= 0.8 * len(run.lost_scans), run.lost_scans  # the hasher is on c: the model it has labels
    assert run.lost_trained, "no training cloud was acknowledged while host a was lost (the training log is on c)"
    assert run.lost_reported_s is not None, f"the gateway never reported {LOST_WORKERS} gone: {run.lost_reported}"


def test_every_point_acknowledged_is_learned_once_the_lost_host_is_back(run):
    assert run.lost_learned_s is not None, f"{run.lost_model.get('points_learned')} learned of {run.total('before', 'during', 'after', 'lost_trained')} acknowledged\n{run.fleet.log()}"
    workers = run.lost_model.get("workers") or {}
    assert all(workers.get(w, {}).get("state") == "answering" for w in LOST_WORKERS), workers


def _with(path, change) -> str:
    doc = json.loads(path.read_text())
    change(doc)
    return json.dumps(doc)


def _opens(doc: str, endpoint: str, mode: str) -> bool:
    cfg = zenoh.Config.from_json5(doc)
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if mode == "router":  # a router retries for ever; this one gives up, and listens nowhere
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/exit_on_failure", "true")
        cfg.insert_json5("connect/timeout_ms", "2000")
    try:
        zenoh.open(cfg).close()
        return True
    except zenoh.ZError:
        return False


def test_a_router_refuses_a_client_or_router_without_its_password_or_with_another_cas_certificate(run, tmp_path):
    fleet = run.fleet
    entry = fleet.router_endpoint(fleet.entry)
    make_ca(tmp_path, "rogue-ca")
    rogue_cert, rogue_key = make_certificate(tmp_path, "router-b", ["IP:127.0.0.1"], ca="rogue-ca")

    def password(doc):
        doc["transport"]["auth"]["usrpwd"]["password"] = "wrong"

    def rogue_tls(doc):
        doc["transport"]["link"]["tls"].update(connect_certificate=str(rogue_cert), connect_private_key=str(rogue_key))

    client, router = fleet.mesh.client("client", "router-c"), fleet.mesh.router("router-b")
    assert _opens(_with(client, lambda d: None), entry, "client")
    assert not _opens(_with(client, password), entry, "client"), "a client with a wrong password got in"
    assert not _opens(_with(client, rogue_tls), entry, "client"), "a client with a certificate of another CA got in"
    assert _opens(_with(router, lambda d: None), entry, "router"), "router b's own files do not reach router c"
    assert not _opens(_with(router, password), entry, "router"), "a router with a wrong password got in"
    assert not _opens(_with(router, rogue_tls), entry, "router"), "a router with a certificate of another CA got in"


def test_the_roles_access_control_holds_across_routers(run):
    """Learn rows for shard 0 (on a) from the client role on c are dropped at c's router; the
    same from the hasher role, whose rows they are, reach shard 0 (which refuses the garbage, counted)."""
    fleet, c = run.fleet, run.fleet.client

    def refused_by_shard_0() -> int:
        status = next(s for s in c.status() if s["id"] == "shard-0-of-2")
        return sum(n for reason, n in status["rejected"].items() if reason.startswith("learn:"))

    before = refused_by_shard_0()
    c.put_raw(f"{PREFIX}/learn/0", b"not a learn message")
    # then the same from a hasher's session, opened after the client's put left: it follows the
    # client's across the routers to shard 0, so once it is counted the client's had arrived,
    # had it passed c's router (and been counted first)
    hasher = zenoh_config(mode="client", connect=[fleet.router_endpoint(fleet.entry)], file=str(fleet.mesh.client("hasher", "router-c")))
    with zenoh.open(hasher) as session:
        session.put(f"{PREFIX}/learn/0", b"not a learn message")
        c.wait_for(lambda: refused_by_shard_0() > before, 10, "shard 0 to count the hasher's garbage")
    assert refused_by_shard_0() == before + 1, "a client's learn rows reached shard 0"
