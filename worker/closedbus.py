"""A closed bus: the router lets in only the users of its dictionary (Zenoh's user/password
authentication) and lets each do only what its role does (Zenoh's access control, default deny).

The roles, and what each does on the bus under ``{prefix}``:

=========  ==================================================================================
hasher     puts ``labels/**`` and ``learn/*``; subscribes to ``scan/**``, ``log/entry/*`` and
           ``model/**``; queries ``model/**`` (with an encoding proposal on ``model/encoding``)
learner    a code learner: puts, and answers queries for, ``model/shard/*``; answers for
           ``model/encoding`` once it has learned on one; puts ``log/progress/*``; subscribes
           to ``learn/*``, ``model/encoding`` and ``model/bootstrap``; queries ``model/encoding``
context    the context learner, the encoding's authority: puts, and answers queries for,
           ``model/encoding`` and ``model/context``; puts ``log/progress/*``; subscribes to
           ``learn/context``, ``model/encoding`` and ``model/bootstrap``; queries
           ``model/encoding`` (the shards' encoding, when it starts without one)
trainlog   the training log: answers ``log/append/*`` (a labelled cloud in, its lsn out) and
           puts ``log/entry/*``; subscribes to ``train/**``, ``log/progress/*`` and
           ``model/encoding``
gateway    subscribes to and queries ``model/**``; subscribes to ``scan/**`` and ``labels/**`` (the
           viewer); queries ``log/append/*`` (``POST /v1/train``) and ``status/trainlog/*``;
           asks which learners are alive
client     a user: puts ``scan/**`` and ``train/**``; queries ``log/append/*`` (a training
           cloud, acknowledged) and ``status/**``; subscribes to ``labels/**`` and
           ``model/**``; asks which workers are alive
operator   what a client does, and puts ``model/bootstrap`` (``stacklsh publish-model``)
=========  ==================================================================================

Every worker also declares its liveliness token ``alive/{role}/{id}`` and answers its
``status/{role}/{id}`` (the learners both as ``learner``). Nothing else is allowed: a client
cannot put learn rows or model parts, answer a query for a model part, or propose an
encoding, and the router drops what it tries.

:func:`write_closed_bus` writes, into one folder (files mode 0600), the router's dictionary
(a random password per role), the router's config and one client config per role;
``stacklsh up --closed-bus`` and ``stacklsh bus-credentials`` use it.

A mesh (:func:`write_mesh`): a fleet across hosts runs a router on each host, its workers
clients of their host's router. The routers speak TLS only, with client certificates (mTLS),
to each other and to their clients; every router takes the same dictionary, the roles' users
and one user per router (the router's name), and the roles' access control; each router logs
in to those it connects to as its own user. Each pair of routers is named once, in the
``connect`` of one of them: Zenoh refuses a second link between the same two routers, and the
router that asked for it logs an error at every retry. What Zenoh 1.10 does here, found by
experiment and held by tests/worker/test_multihost.py:

- User/password authenticates only the end that opens a link: the accepting router checks the
  connecting router's user against its dictionary, but the connecting router learns no user
  name for the router it reached. Access control that names the routers by user name matched
  on the accepting end only; with default deny the connecting end then dropped everything
  that crossed the link, both ways (a subject of user name and common name together, the
  same). TLS names both ends: each router sees the other's certificate common name (the client
  certificate on the accepting end, the server's on the connecting end). So the routers'
  policy (``router``) names them by ``cert_common_names``: the other routers may send and be
  sent every kind of message under the prefix. The router rights come with a router's
  certificate from the fleet's CA, not with any password: keep the routers' names for the
  routers' certificates.
- The roles' rules hold across routers: a router checks what its own clients send (ingress)
  and what it sends them (egress), and passes on what other routers send. A client on one host
  cannot put learn rows that reach a learner on another: its own router drops them.
- A link that goes silent (a cut cable: nothing is reset) is given up after the lease
  (:data:`MESH_LEASE_S`, 4 s; Zenoh's default is 10 s), and what was queued on it is dropped:
  the routers keep no copy. Then they route around it through the other routers, where a path
  is left (in a triangle, through the third host). When the link is back, the router that
  connected reconnects by itself (its retries: 1 s, doubling up to 4 s).

:func:`write_deploy_mesh` (``stacklsh bus-credentials --mesh``) writes a mesh for a deployment
(deploy/): a new CA and its certificates besides the configs, every file named as the
containers mount it, and one set of client configs that reach any router.
"""

from __future__ import annotations

import ipaddress
import json
import secrets
from dataclasses import dataclass
from pathlib import Path

from stacklsh.io import write_atomic
from worker.bus import DEFAULT_PREFIX, Keys
from worker.tls import make_ca, make_certificate

#: the roles, in the order of the files and the dictionary
ROLES = ("hasher", "learner", "context", "trainlog", "gateway", "client", "operator")
#: what a role does on the bus; key expressions under the prefix. ``put``: publications it
#: makes; ``subscribe``: what it subscribes to (and so receives); ``query``: what it queries (and
#: the replies it receives); ``answer``: its queryables (it receives the queries of their section
#: and replies on their keys); ``token``: its liveliness tokens; ``watch``: liveliness it asks for
_CLIENT = {"put": ["scan/**", "train/**"], "subscribe": ["labels/**", "model/**"], "query": ["status/**", "log/append/*"], "watch": ["alive/**"]}
GRANTS: dict[str, dict[str, list[str]]] = {
    "hasher": {"put": ["labels/**", "learn/*"], "subscribe": ["scan/**", "log/entry/*", "model/**"], "query": ["model/**"],
               "answer": ["status/hasher/*"], "token": ["alive/hasher/*"], "watch": ["alive/hasher/*", "alive/learner/*"]},
    "learner": {"put": ["model/shard/*", "log/progress/*"], "subscribe": ["learn/*", "model/encoding", "model/bootstrap"], "query": ["model/encoding"],
                "answer": ["model/shard/*", "model/encoding", "status/learner/*"], "token": ["alive/learner/*"]},
    "context": {"put": ["model/encoding", "model/context", "log/progress/*"], "subscribe": ["learn/context", "model/encoding", "model/bootstrap"],
                "query": ["model/encoding"], "answer": ["model/encoding", "model/context", "status/learner/*"], "token": ["alive/learner/*"]},
    "trainlog": {"put": ["log/entry/*"], "subscribe": ["train/**", "log/progress/*", "model/encoding"], "answer": ["log/append/*", "status/trainlog/*"],
                 "token": ["alive/trainlog/*"]},
    "gateway": {"subscribe": ["model/**", "scan/**", "labels/**"], "query": ["model/**", "log/append/*", "status/trainlog/*"], "answer": ["status/gateway/*"],
                "token": ["alive/gateway/*"], "watch": ["alive/**"]},
    "client": _CLIENT,
    "operator": {**_CLIENT, "put": [*_CLIENT["put"], "model/bootstrap"]},
}
#: the Zenoh messages, and their direction at the router, of each kind of grant (ingress: from
#: the role's session; egress: to it)
_MESSAGES = {
    "put": [(["put"], ["ingress"])],
    "subscribe": [(["declare_subscriber"], ["ingress"]), (["put"], ["egress"])],
    "query": [(["query"], ["ingress"]), (["reply"], ["egress"])],
    "answer": [(["declare_queryable", "reply"], ["ingress"])],
    "token": [(["liveliness_token"], ["ingress"])],
    "watch": [(["liveliness_query", "declare_liveliness_subscriber"], ["ingress"]), (["liveliness_token"], ["egress"])],
}


#: every kind of message access control filters: what a router of a mesh passes on to another
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _keys(prefix: str, exprs) -> list[str]:
    Keys(prefix)  # a bad prefix is refused here
    return sorted({f"{prefix}/{e}" for e in exprs})


def access_control(prefix: str = DEFAULT_PREFIX, routers=()) -> dict:
    """Zenoh's ``access_control`` section for the roles of :data:`GRANTS` (subjects by user
    name: the user of a role is the role's name), default deny. ``routers``: the common names of
    the certificates of the other routers of a mesh, which may send and be sent everything under
    the prefix (module docstring, "A mesh")."""
    rules, policies = [], []
    for role, grants in GRANTS.items():
        ids = []
        for kind, exprs in grants.items():
            for messages, flows in _MESSAGES[kind]:
                rule_id = f"{role}-{kind}-{flows[0]}"
                rules.append({"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": _keys(prefix, exprs)})
                ids.append(rule_id)
        if "answer" in grants:
            # the queries of a queryable's section reach it (a query on model/** or status/*/*
            # is checked against the rule whole, so the rule holds the section's every key)
            sections = {e.split("/", 1)[0] + "/**" for e in grants["answer"]}
            rules.append({"id": f"{role}-asked-egress", "messages": ["query"], "flows": ["egress"], "permission": "allow", "key_exprs": _keys(prefix, sections)})
            ids.append(f"{role}-asked-egress")
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    subjects = [{"id": role, "usernames": [role]} for role in GRANTS]
    if routers:
        rules.append({"id": "router-all", "messages": _ALL_MESSAGES, "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": _keys(prefix, ["**"])})
        subjects.append({"id": "router", "cert_common_names": sorted(routers)})
        policies.append({"id": "router", "rules": ["router-all"], "subjects": ["router"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _scouting_off() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


@dataclass(frozen=True)
class TLSFiles:
    """One end's TLS: the CA that signs the bus's certificates, and this end's certificate and key (PEM files)."""

    ca: str
    certificate: str
    key: str


def _tls(tls: TLSFiles, *, listen: bool) -> dict:
    """``transport.link`` with TLS only, mTLS, names checked on connect; a router's certificate
    serves both the links it accepts and those it opens."""
    section = {"root_ca_certificate": str(tls.ca), "enable_mtls": True, "verify_name_on_connect": True,
               "connect_private_key": str(tls.key), "connect_certificate": str(tls.certificate)}
    if listen:
        section.update(listen_private_key=str(tls.key), listen_certificate=str(tls.certificate))
    return {"protocols": ["tls"], "tls": section}


def router_config(listen: list[str], dictionary_file: str, prefix: str = DEFAULT_PREFIX, *, connect=(), user: str | None = None,
                  password: str | None = None, tls: TLSFiles | None = None, routers=(), lease_s: float | None = None) -> dict:
    """A router that lets in the users of ``dictionary_file`` and applies the roles' access
    control. In a mesh: it connects to the routers ``connect`` as ``user``/``password``, with
    TLS ``tls``, lets the routers whose certificates' common names are ``routers`` pass
    everything on, and gives up a link it has heard nothing on for ``lease_s`` (Zenoh's default: 10 s)."""
    transport = {"auth": {"usrpwd": {"dictionary_file": dictionary_file, **({"user": user, "password": password} if user else {})}}}
    if tls is not None:
        transport["link"] = _tls(tls, listen=True)
    if lease_s is not None:
        transport.setdefault("link", {})["tx"] = {"lease": round(lease_s * 1000), "keep_alive": 4}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": _scouting_off(),
        "transport": transport,
        "access_control": access_control(prefix, routers),
    }


def client_config(connect: list[str], user: str, password: str, tls: TLSFiles | None = None) -> dict:
    """A client of the closed bus: its endpoints, scouting off, its user and password (and its TLS)."""
    transport = {"auth": {"usrpwd": {"user": user, "password": password}}}
    if tls is not None:
        transport["link"] = _tls(tls, listen=False)
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": _scouting_off(),
        "transport": transport,
    }


@dataclass(frozen=True)
class _Files:
    folder: Path

    @property
    def dictionary(self) -> Path:
        return self.folder / "credentials.txt"


def _role_file(role: str) -> str:
    if role not in GRANTS:
        raise ValueError(f"unknown bus role {role!r}: one of {', '.join(ROLES)}")
    return f"{role}.json5"


@dataclass(frozen=True)
class ClosedBus(_Files):
    """The files of a closed bus, in one folder."""

    @property
    def router(self) -> Path:
        return self.folder / "router.json5"

    def client(self, role: str) -> Path:
        return self.folder / _role_file(role)


def write_closed_bus(folder, listen: str, connect: str | None = None, prefix: str = DEFAULT_PREFIX) -> ClosedBus:
    """Write a closed bus's files into ``folder`` (made 0700 if new; files 0600): the router's
    dictionary, with a fresh random password per role, the router's config (listening on
    ``listen``) and one client config per role (connecting to ``connect``, else ``listen``).
    Files of an earlier call are replaced, passwords and all."""
    bus = ClosedBus(Path(folder))
    passwords = _write_dictionary(bus, ROLES)
    write_atomic(bus.router, _json(router_config([listen], str(bus.dictionary.resolve()), prefix)), mode=0o600)
    for role in ROLES:
        write_atomic(bus.client(role), _json(client_config([connect or listen], role, passwords[role])), mode=0o600)
    return bus


def _write_dictionary(bus: _Files, users) -> dict[str, str]:
    """The folder (0700 if new) and the dictionary, a fresh random password per user; returns them."""
    bus.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    passwords = {user: secrets.token_urlsafe(24) for user in users}
    write_atomic(bus.dictionary, "".join(f"{user}:{pw}\n" for user, pw in passwords.items()).encode(), mode=0o600)
    return passwords


@dataclass(frozen=True)
class MeshRouter:
    """One router of a mesh: its name (its user on the other routers and its certificate's
    common name), the ``tls/`` endpoints it listens on, the other routers' endpoints it connects
    to, its TLS, and the endpoint and TLS of its own clients (None: its clients take the
    mesh's shared client configs, :func:`write_mesh`)."""

    name: str
    listen: list[str]
    connect: list[str]
    tls: TLSFiles
    client_connect: str | None = None
    client_tls: TLSFiles | None = None


@dataclass(frozen=True)
class Mesh(_Files):
    """The files of a mesh of routers, in one folder: the dictionary, which every router takes,
    ``{name}.json5`` per router; ``{name}/{role}.json5``, the client configs of the clients of
    router ``name``, or ``{role}.json5``, the client configs every router's clients share."""

    def router(self, name: str) -> Path:
        return self.folder / f"{name}.json5"

    def client(self, role: str, router: str | None = None) -> Path:
        return self.folder / (router or "") / _role_file(role)


def _router_names(names: list[str]) -> list[str]:
    """``names``; ValueError unless they are distinct, no role's, and letters, digits and '-'
    (each is a user name and a certificate's common name)."""
    if len(set(names)) != len(names) or set(names) & set(ROLES) or not all(n and n.replace("-", "").isalnum() for n in names):
        raise ValueError(f"router names must be distinct, not a role, letters, digits and '-': {names}")
    return names


#: how long a router of a mesh waits on a silent link before it gives it up and routes around it
MESH_LEASE_S = 4.0


def write_mesh(folder, routers: list[MeshRouter], prefix: str = DEFAULT_PREFIX, lease_s: float = MESH_LEASE_S, *,
               clients: dict[str, tuple[str, TLSFiles]] | None = None, dictionary_file: str | None = None) -> Mesh:
    """Write a mesh's files into ``folder`` (module docstring, "A mesh"): the dictionary of
    the roles and of the routers, a fresh random password each; every router's config; the
    client configs of every router's clients that has its own; and those of ``clients``:
    subfolder (``""``: the folder itself) -> an endpoint and its TLS. ``dictionary_file``:
    the dictionary's path as the routers see it (default: where it is written)."""
    names = _router_names([r.name for r in routers])
    mesh = Mesh(Path(folder))
    passwords = _write_dictionary(mesh, [*ROLES, *names])
    dictionary = dictionary_file or str(mesh.dictionary.resolve())
    for r in routers:
        others = [n for n in names if n != r.name]
        write_atomic(mesh.router(r.name), _json(router_config(r.listen, dictionary, prefix, connect=r.connect, user=r.name, password=passwords[r.name],
                                                                  tls=r.tls, routers=others, lease_s=lease_s)), mode=0o600)
        if r.client_connect is not None:
            (mesh.folder / r.name).mkdir(exist_ok=True, mode=0o700)
            for role in ROLES:
                write_atomic(mesh.client(role, r.name), _json(client_config([r.client_connect], role, passwords[role], r.client_tls)), mode=0o600)
    for sub, (connect, tls) in (clients or {}).items():
        (mesh.folder / sub).mkdir(exist_ok=True, mode=0o700)
        for role in ROLES:
            write_atomic(mesh.client(role, sub), _json(client_config([connect], role, passwords[role], tls)), mode=0o600)
    return mesh


#: where a deployment mounts its bus folder (compose and Kubernetes), so where its configs point
DEPLOY_MOUNT = "/etc/stacklsh/bus"
#: the client certificate's common name: no router's, so it carries no router rights
CLIENT_CERTIFICATE = "client"


@dataclass(frozen=True)
class DeployMesh(Mesh):
    """The files of :func:`write_deploy_mesh`: the :class:`Mesh`'s, with the shared client
    configs, and the TLS files ``ca.pem``, ``{name}.pem`` and ``{name}-key.pem`` for every
    router and for :data:`CLIENT_CERTIFICATE`; ``local/{role}.json5``, the same client configs
    with the files named where they are written, for clients on the machine that wrote them;
    the CA's key and what made the certificates are under ``ca/``, which no process of the
    fleet needs."""

    def local(self, role: str) -> Path:
        return self.client(role, "local")

    def certificate(self, name: str) -> Path:
        return self.folder / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.folder / f"{name}-key.pem"

    @property
    def ca(self) -> Path:
        return self.folder / "ca.pem"

    @property
    def authority(self) -> Path:
        """The CA's folder: its key, to sign more certificates; keep it off the fleet's hosts."""
        return self.folder / "ca"


def _host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"a router's address is HOST:PORT, not {address!r}")
    return host, int(port)


def _san(host: str) -> str:
    """A subject alternative name for a host name or an IP address."""
    try:
        ipaddress.ip_address(host)
        return f"IP:{host}"
    except ValueError:
        return f"DNS:{host}"


def write_deploy_mesh(folder, routers: dict[str, str], client_connect: str, *, aliases=(), mount: str = DEPLOY_MOUNT,
                      prefix: str = DEFAULT_PREFIX, lease_s: float = MESH_LEASE_S, days: int = 825) -> DeployMesh:
    """Write into ``folder`` a mesh of routers for a deployment, TLS and all: ``routers`` maps
    each router's name to the ``HOST:PORT`` the other routers reach it at; each listens on
    every interface at its port, TLS only, and connects to the routers named before it (each
    pair once). Every client's config connects to ``client_connect`` (a ``tls/HOST:PORT``
    endpoint; a client's ``--connect`` replaces it), whose host every router's certificate
    names too, so a client may reach any router by it, as by the host names or addresses
    ``aliases`` (e.g. ``localhost``, for a port published on a host). A new CA (valid ``days``) signs a
    certificate per router and one for the clients. The configs name their files under
    ``mount``, where the processes see the folder, except those of ``local/``."""
    proto, _, client_address = client_connect.partition("/")
    client_host, _ = _host_port(client_address)
    if proto != "tls":
        raise ValueError(f"the clients connect over TLS: a tls/HOST:PORT endpoint, not {client_connect!r}")
    _router_names(list(routers))  # before any certificate is made for them
    addresses = {name: _host_port(address) for name, address in routers.items()}
    if len(addresses) < 2:
        raise ValueError("a mesh has two routers or more")
    mesh = DeployMesh(Path(folder))
    mesh.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    authority = mesh.authority
    authority.mkdir(exist_ok=True, mode=0o700)
    make_ca(authority, days=days)
    for name, (host, _) in addresses.items():
        make_certificate(authority, name, sorted({_san(h) for h in (host, client_host, *aliases)}), days=days)
    make_certificate(authority, CLIENT_CERTIFICATE, [f"DNS:{CLIENT_CERTIFICATE}"], days=days)
    for name in [*addresses, CLIENT_CERTIFICATE]:
        for made, there in ((authority / f"{name}.pem", mesh.certificate(name)), (authority / f"{name}-key.pem", mesh.key(name))):
            write_atomic(there, made.read_bytes(), mode=0o600)
    write_atomic(mesh.ca, (authority / "ca.pem").read_bytes(), mode=0o600)

    def files(name: str, where: str = mount) -> TLSFiles:
        return TLSFiles(f"{where}/{mesh.ca.name}", f"{where}/{mesh.certificate(name).name}", f"{where}/{mesh.key(name).name}")

    names = list(addresses)
    meshed = [MeshRouter(name, [f"tls/0.0.0.0:{addresses[name][1]}"], [f"tls/{routers[earlier]}" for earlier in names[:i]], files(name))
              for i, name in enumerate(names)]
    clients = {"": (client_connect, files(CLIENT_CERTIFICATE)), "local": (client_connect, files(CLIENT_CERTIFICATE, str(mesh.folder.resolve())))}
    write_mesh(mesh.folder, meshed, prefix, lease_s, clients=clients, dictionary_file=f"{mount}/{mesh.dictionary.name}")
    return mesh


def _json(doc: dict) -> bytes:
    return (json.dumps(doc, indent=2) + "\n").encode()
