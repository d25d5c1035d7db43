"""The closed bus (worker/closedbus.py, worker/buspolicy.py) against a real Zenoh router on loopback.

A router with the generated config lets in only the users of its dictionary, and lets each
role do only what it does: a client puts scans and training clouds and hears labels, and
the router drops its learn rows, its model parts, its answers for model parts and its
encoding proposals; every role still does its own work. Two routers meshed over mTLS
(worker.mesh.write_mesh) hold each role to the same across them, and would pass nothing
with a router policy by user name. Then a whole `stacklsh up --closed-bus` learns and labels
end to end, and every socket it listens on is on loopback.
"""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
import zenoh

from bench.rigs import child_pids, role_of, wait_until
from stacklsh import parts
from stacklsh.configs import FLEET, Config
from stacklsh.synthetic import street_scene
from worker.bus import Keys, Presence, Stats, fleet_status, open_router, open_session, undeclare
from worker.buspolicy import GRANTS, ROLES
from worker.closedbus import TLSFiles, write_closed_bus
from worker.localfleet import free_port, free_port_range, running_fleet
from worker.mesh import MeshRouter, write_mesh
from worker.messages import encode_cloud
from worker.tls import make_ca, make_certificate

PREFIX = "cb"
KEYS = Keys(PREFIX)
QUIET_S = 1.0  # how long a subscriber waits for what the router should have dropped


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    """(the closed bus's files, the router's endpoint), a router running with its config."""
    locator = f"tcp/127.0.0.1:{free_port()}"
    files = write_closed_bus(tmp_path_factory.mktemp("bus") / "bus", locator, prefix=PREFIX)
    with open_router(None, str(files.router)):
        yield files, locator


@pytest.fixture(scope="module")
def sessions(bus):
    """One session per role, each with its own credentials."""
    files, locator = bus
    opened = {}
    try:
        for role in ROLES:
            opened[role] = open_session(locator, str(files.client(role)))
        yield opened
    finally:
        for s in opened.values():
            s.close()


def with_password(files, role: str, password: str, folder: Path) -> Path:
    doc = json.loads(files.client(role).read_text())
    doc["transport"]["auth"]["usrpwd"]["password"] = password
    path = folder / f"{role}-{password}.json5"
    path.write_text(json.dumps(doc))
    return path


def test_the_files_are_private_and_every_role_has_its_password(bus):
    files, _ = bus
    assert stat.S_IMODE(files.folder.stat().st_mode) == 0o700
    paths = [files.dictionary, files.router, *(files.client(role) for role in ROLES)]
    for path in paths:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    users = dict(line.split(":", 1) for line in files.dictionary.read_text().splitlines())
    assert set(users) == set(ROLES) == set(GRANTS)
    assert len(set(users.values())) == len(ROLES) and all(len(pw) >= 32 for pw in users.values())
    for role in ROLES:
        doc = json.loads(files.client(role).read_text())
        assert doc["transport"]["auth"]["usrpwd"] == {"user": role, "password": users[role]}
        assert doc["scouting"]["multicast"]["enabled"] is False and doc["listen"]["endpoints"] == []
    router = json.loads(files.router.read_text())
    assert router["access_control"]["enabled"] is True and router["access_control"]["default_permission"] == "deny"
    assert router["scouting"]["multicast"]["enabled"] is False


def test_without_credentials_or_with_a_wrong_password_a_client_cannot_connect(bus, tmp_path):
    files, locator = bus
    with pytest.raises(ConnectionError):
        open_session(locator).close()
    with pytest.raises(ConnectionError):
        open_session(locator, str(with_password(files, "client", "wrong", tmp_path))).close()
    # one role's password is not another's
    users = dict(line.split(":", 1) for line in files.dictionary.read_text().splitlines())
    with pytest.raises(ConnectionError):
        open_session(locator, str(with_password(files, "learner", users["client"], tmp_path))).close()


class Ears:
    """Subscribers of every role on the keys each subscribes to; what each heard, by payload."""

    SUBSCRIBE = {
        "hasher": [KEYS.scan("**"), KEYS.log_entry("*"), KEYS.model("**")],
        "learner": [KEYS.learn("*"), KEYS.model("encoding"), KEYS.model("bootstrap")],
        "context": [KEYS.learn_context, KEYS.model("encoding"), KEYS.model("bootstrap")],
        "trainlog": [KEYS.train("**"), KEYS.log_progress("*"), KEYS.model("encoding")],
        "gateway": [KEYS.model("**"), KEYS.scan("**"), KEYS.labels("**")],
        "client": [KEYS.labels("**"), KEYS.model("**")],
    }

    def __init__(self, sessions):
        self.heard: dict[bytes, set[str]] = {}
        self._lock = threading.Lock()
        self.handles = [sessions[role].declare_subscriber(key, lambda s, role=role: self._on(role, s))
                        for role, keys in self.SUBSCRIBE.items() for key in keys]

    def _on(self, role, sample):
        with self._lock:
            self.heard.setdefault(sample.payload.to_bytes(), set()).add(role)

    def who(self, payload: bytes) -> set[str]:
        with self._lock:
            return set(self.heard.get(payload, ()))


#: (role, key, the roles that hear it): every put a role makes, and the poison it is refused
PUTS = [
    ("client", KEYS.scan("lidar"), {"hasher", "gateway"}),
    ("client", KEYS.train("lidar"), {"trainlog"}),
    ("client", KEYS.log_entry(1), set()),
    ("client", KEYS.log_progress("shard-0-of-1"), set()),
    ("client", KEYS.learn(3), set()),
    ("client", KEYS.learn_context, set()),
    ("client", KEYS.model("shard/0"), set()),
    ("client", KEYS.model("context"), set()),
    ("client", KEYS.model("encoding"), set()),
    ("client", KEYS.model("bootstrap"), set()),
    ("client", KEYS.labels("lidar"), set()),
    ("hasher", KEYS.labels("lidar"), {"client", "gateway"}),
    ("hasher", KEYS.labels("lidar/ros"), {"client", "gateway"}),
    ("hasher", KEYS.learn(3), {"learner"}),
    ("hasher", KEYS.learn_context, {"learner", "context"}),  # the code learners subscribe to learn/* and skip it
    ("hasher", KEYS.model("shard/0"), set()),
    ("hasher", KEYS.model("encoding"), set()),
    ("learner", KEYS.model("shard/0"), {"hasher", "gateway", "client"}),
    ("learner", KEYS.log_progress("shard-0-of-1"), {"trainlog"}),
    ("learner", KEYS.log_entry(1), set()),
    ("learner", KEYS.model("encoding"), set()),
    ("learner", KEYS.model("context"), set()),
    ("context", KEYS.model("encoding"), {"hasher", "gateway", "client", "learner", "trainlog"}),
    ("context", KEYS.model("context"), {"hasher", "gateway", "client"}),
    ("context", KEYS.model("shard/0"), set()),
    ("gateway", KEYS.train("http"), set()),
    ("trainlog", KEYS.log_entry(1), {"hasher"}),
    ("trainlog", KEYS.learn(3), set()),
    ("trainlog", KEYS.model("encoding"), set()),
    ("gateway", KEYS.learn(3), set()),
    ("gateway", KEYS.scan("http"), set()),
    ("operator", KEYS.model("bootstrap"), {"learner", "context", "hasher", "gateway", "client"}),
    ("operator", KEYS.scan("lidar"), {"hasher", "gateway"}),
]


def test_each_role_puts_only_what_it_does(sessions):
    """The test of the issue: a client's learn rows and model parts never reach anyone;
    the hasher's rows reach the learners, the learners' parts the hashers and the gateway."""
    assert heard_of_puts(sessions, sessions) == {(role, key): hear for role, key, hear in PUTS}


def heard_of_puts(publishers, listeners, wait: bool = True) -> dict[tuple[str, str], set[str]]:
    """Every put of :data:`PUTS`, made by ``publishers[role]``: which roles of ``listeners`` heard it
    (others than the putting role: a session's own subscribers hear its puts without the router).

    The puts go out in rounds, 0.1 s apart: until every role that should hear its put has
    heard it (``wait``: a subscription may not have reached the routers when the first round
    goes out, and a put before it is lost), then QUIET_S longer, every subscription known to
    the routers by then, for what should not arrive (a refusal has no event to wait for)."""
    ears = Ears(listeners)
    try:
        def put_all():
            for i, (role, key, _) in enumerate(PUTS):
                publishers[role].put(key, f"{i}".encode())
            time.sleep(0.1)

        def heard():
            return {(role, key): ears.who(f"{i}".encode()) - {role} for i, (role, key, _) in enumerate(PUTS)}

        deadline = time.monotonic() + 10
        while wait and time.monotonic() < deadline and any(heard()[(role, key)] != hear for role, key, hear in PUTS if hear):
            put_all()
        quiet = time.monotonic() + QUIET_S
        while time.monotonic() < quiet:
            put_all()
        return heard()
    finally:
        undeclare(ears.handles)


@contextmanager
def two_router_mesh(folder: Path, policy_by: str = "cert_common_names"):
    """Routers a and b on loopback, meshed by :func:`write_mesh` (b connects to a), and every
    role's session on each: yields (sessions on a, sessions on b). ``policy_by="usernames"``
    rewrites the routers' policy to name them by user instead of certificate."""
    make_ca(folder)
    for name in ("router-a", "router-b", "client"):
        make_certificate(folder, name, ["IP:127.0.0.1"])
    tls = {name: TLSFiles(str(folder / "ca.pem"), str(folder / f"{name}.pem"), str(folder / f"{name}-key.pem")) for name in ("router-a", "router-b", "client")}
    pa, pb = free_port(), free_port()
    mesh = write_mesh(folder / "mesh", [
        MeshRouter("router-a", [f"tls/127.0.0.1:{pa}"], [], tls["router-a"], f"tls/127.0.0.1:{pa}", tls["client"]),
        MeshRouter("router-b", [f"tls/127.0.0.1:{pb}"], [f"tls/127.0.0.1:{pa}"], tls["router-b"], f"tls/127.0.0.1:{pb}", tls["client"]),
    ], prefix=PREFIX)
    with ExitStack() as stack:
        routers = []
        for name in ("router-a", "router-b"):
            doc = json.loads(mesh.router(name).read_text())
            (subject,) = [s for s in doc["access_control"]["subjects"] if s["id"] == "router"]
            if policy_by != "cert_common_names":
                subject[policy_by] = subject.pop("cert_common_names")
            routers.append(stack.enter_context(zenoh.open(zenoh.Config.from_json5(json.dumps(doc)))))
        deadline = time.monotonic() + 10
        while not list(routers[1].info.routers_zid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert list(routers[1].info.routers_zid()), "router b did not link to router a"
        yield tuple({role: stack.enter_context(open_session(None, str(mesh.client(role, name)))) for role in ROLES} for name in ("router-a", "router-b"))


def test_across_a_mesh_each_role_puts_only_what_it_does(tmp_path):
    """Two routers meshed over mTLS: what each role puts on one is heard on the other exactly
    as on one router (each router holds its own clients to their roles, and the routers'
    policy, by certificate, lets the rest through)."""
    with two_router_mesh(tmp_path) as (on_a, on_b):
        assert heard_of_puts(on_a, on_b) == {(role, key): hear for role, key, hear in PUTS}


def test_a_mesh_whose_router_policy_names_users_passes_nothing(tmp_path):
    """Why the routers' policy names certificates: user/password names only the router that
    connects (b, to a), so on b the link to a has no user, and default deny drops all of it."""
    with two_router_mesh(tmp_path, policy_by="usernames") as (on_a, on_b):
        assert heard_of_puts(on_a, on_b, wait=False) == {(role, key): set() for role, key, _ in PUTS}


def replies(session, key, payload=None) -> list[tuple[str, bytes]]:
    got = session.get(key, payload=payload, timeout=1.5, consolidation=zenoh.ConsolidationMode.NONE)
    return sorted((str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in got if r.ok is not None)


def test_only_learners_answer_for_model_parts_and_only_hashers_propose_an_encoding(sessions):
    proposals = []

    def encoding(query):
        proposals.append(query.payload.to_bytes() if query.payload is not None else None)
        query.reply(KEYS.model("encoding"), b"the encoding")

    handles = [
        sessions["learner"].declare_queryable(KEYS.model("shard/0"), lambda q: q.reply(KEYS.model("shard/0"), b"shard 0")),
        sessions["context"].declare_queryable(KEYS.model("encoding"), encoding),
        # poison: a client answering for a shard, the operator for the context part, a hasher for the
        # encoding (a session's own queryables answer its queries without the router: others ask)
        sessions["client"].declare_queryable(KEYS.model("shard/1"), lambda q: q.reply(KEYS.model("shard/1"), b"poison")),
        sessions["operator"].declare_queryable(KEYS.model("context"), lambda q: q.reply(KEYS.model("context"), b"poison")),
        sessions["hasher"].declare_queryable(KEYS.model("encoding"), lambda q: q.reply(KEYS.model("encoding"), b"poison")),
    ]
    try:
        parts = [(KEYS.model("encoding"), b"the encoding"), (KEYS.model("shard/0"), b"shard 0")]
        # the learners' queryables have reached the router once the gateway's query gets their
        # answers; the poison's, once a query of each poisoning session's own has gone through
        # it (the router takes a session's messages in order)
        wait_until(lambda: set(parts) <= set(replies(sessions["gateway"], KEYS.model("**"))), "the learners' answers")
        for role in ("client", "operator", "hasher"):
            replies(sessions[role], KEYS.model("**"))
        assert replies(sessions["gateway"], KEYS.model("**")) == parts
        proposals.clear()
        assert (KEYS.model("encoding"), b"the encoding") in replies(sessions["hasher"], KEYS.model("encoding"), b"a proposal")
        assert replies(sessions["learner"], KEYS.model("encoding")) == [(KEYS.model("encoding"), b"the encoding")]
        assert proposals == [b"a proposal", None]
        # a client's proposal never reaches the authority, nor do the operator's
        for role in ("client", "operator"):
            assert replies(sessions[role], KEYS.model("encoding"), b"poison") == []
        assert proposals == [b"a proposal", None]
    finally:
        undeclare(handles)


def test_status_and_liveliness(sessions):
    presences = [Presence(sessions["hasher"], KEYS, "hasher", "0-of-1", Stats()),
                 Presence(sessions["learner"], KEYS, "learner", "shard-0-of-1", Stats()),
                 Presence(sessions["context"], KEYS, "learner", "context", Stats()),
                 Presence(sessions["gateway"], KEYS, "gateway", "127.0.0.1:8000", Stats())]
    # poison: a client that says it is a learner
    fake = sessions["client"].liveliness().declare_token(KEYS.alive("learner", "fake"))
    try:
        workers = [("gateway", "127.0.0.1:8000"), ("hasher", "0-of-1"), ("learner", "context"), ("learner", "shard-0-of-1")]
        # every worker's queryable has reached the router once the client's query gets its
        # answer; and the client's token, declared before that query, has too
        wait_until(lambda: len(fleet_status(sessions["client"], KEYS, 1.5)) >= len(workers), "every worker's status")
        for role in ("client", "operator", "gateway"):  # the gateway: its roster
            assert sorted((d["role"], d["id"]) for d in fleet_status(sessions[role], KEYS, 1.5)) == workers
        alive = sorted(str(r.ok.key_expr) for r in sessions["gateway"].liveliness().get(KEYS.alive("learner", "*"), timeout=1.5) if r.ok is not None)
        assert alive == [KEYS.alive("learner", "context"), KEYS.alive("learner", "shard-0-of-1")]
    finally:
        fake.undeclare()
        for p in presences:
            p.close()


# -- a whole closed fleet -----------------------------------------------------------------------
def listening(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, address, port) of every socket process ``pid`` listens on (TCP) or is bound to (UDP)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode not in inodes or (proto.startswith("tcp") and state != "0A"):  # 0A: LISTEN
                continue
            address, port = local.split(":")
            raw = bytes.fromhex(address)
            # /proc writes each 32-bit word in host (little endian) order
            words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
            ip = ".".join(map(str, words)) if len(words) == 4 else words.hex(":", 2)
            out.append((proto, ip, int(port, 16)))
    return out


def poison(points) -> bytes:
    """A fresh encoding, valid, that a hasher or the gateway would adopt (and then have no model for)."""
    params = Config(FLEET.method, 4, "paper").estimator().get_params()
    return parts.pack_part(parts.new_encoding(params, parts.estimator_for(params).compute_features(points)[0], 5).to_doc())


def test_a_closed_fleet_learns_and_labels_and_listens_on_loopback_only(tmp_path):
    metrics_base = free_port_range(5)  # 2 shards, the context learner, the training log, 1 hasher
    with running_fleet(tmp_path, "closed", hashers=1, metrics_base=metrics_base, closed_bus=True, shards=2) as fleet:
        c = fleet.client
        assert fleet.bus is not None and c.zenoh_config == str(fleet.bus.client("client"))
        locator = c.connect
        with pytest.raises(ConnectionError):
            open_session(locator).close()
        clouds = [street_scene(12_000, seed=300 + i) for i in range(3)]
        for i, (p, l) in enumerate(clouds[:2]):
            c.train(f"street-{i}", i, p, l)
        p, l = clouds[2]
        status, body = c.post("/v1/train", encode_cloud("street-2", 2, p, l), "application/msgpack")
        assert status == 200, body
        total = sum(int((l != 255).sum()) for _, l in clouds)
        c.wait_for(lambda: c.model_info()["points_learned"] >= total, 90, f"{total} points learned\n{fleet.log()}")
        scan, truth = street_scene(12_000, seed=400)
        labelled = None
        deadline = time.monotonic() + 60
        while labelled is None and time.monotonic() < deadline:
            c.scan("scan", 1, scan)
            got = c.labels("scan", 1, timeout=10)
            if got is not None and got[0]["model_version"] > 0:
                labelled = got[0]["labels"]
        assert labelled is not None, fleet.log()
        assert (labelled == truth).mean() > 0.7
        # the poison of the issue, a valid encoding on the model key, is dropped: the model stays the fleet's
        before = c.model_info()
        assert c.get("/v1/view")[0] == 200  # a viewer watches: the gateway shows the scans it gets
        c.put_raw(Keys("closed").model("encoding"), poison(scan))
        # then scans from the same session: once the gateway shows one, the router has passed on
        # (or dropped) the poison put before it
        marks = iter(range(1, 1000))

        def marker_shown():
            seq = next(marks)
            c.scan("marker", seq, scan[:500], sensor="marker")
            return c.labels("marker", seq, timeout=10) is not None and any(s["sensor"] == "marker" for s in c.get("/v1/view")[1]["sensors"])

        c.wait_for(marker_shown, 60, f"a scan after the poison shown\n{fleet.log()}")
        after = c.model_info()
        assert after["encoding"] == before["encoding"] and after["version"] >= before["version"] and after["ready"], after
        assert c.post("/v1/classify", encode_cloud("scan", 2, scan[:500]), "application/msgpack")[0] == 200
        # every socket of every process of the fleet is on loopback
        pids = child_pids(fleet.process.pid) | {fleet.process.pid}
        sockets = {pid: listening(pid) for pid in pids}
        roles = {role_of(pid) for pid, socks in sockets.items() if socks}
        assert {"router", "gateway", "hasher", "learner"} <= roles, sockets
        for pid, socks in sockets.items():
            for proto, ip, port in socks:
                assert ip in ("127.0.0.1", "0000:0000:0000:0000:0000:0000:0000:0001"), f"{role_of(pid)} (pid {pid}) listens on {proto} {ip}:{port}"
        ports = {port for socks in sockets.values() for _, _, port in socks}
        assert {int(locator.rsplit(":", 1)[1]), int(c.http.rsplit(":", 1)[1]), *range(metrics_base, metrics_base + 5)} <= ports
