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
gateway    subscribes to and queries ``model/**``; queries ``log/append/*`` (``POST /v1/train``)
           and ``status/trainlog/*``; asks which learners are alive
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
``stacklsh up --closed-bus`` and ``stacklsh bus-credentials`` use it, and
``deploy/zenoh/router.json5`` holds :func:`access_control` of the prefix ``pcc`` (a test
checks that they are the same).
"""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass
from pathlib import Path

from stacklsh.io import write_atomic
from worker.bus import DEFAULT_PREFIX, Keys

#: the roles, in the order of the files and the dictionary
ROLES = ("hasher", "learner", "context", "trainlog", "gateway", "client", "operator")
#: what a role does on the bus; key expressions under the prefix. ``put``: publications it
#: makes; ``subscribe``: what it subscribes to (and so receives); ``query``: what it queries (and
#: the replies it receives); ``answer``: its queryables (it receives the queries of their section
#: and replies on their keys); ``token``: its liveliness tokens; ``watch``: liveliness it asks for
_CLIENT = {"put": ["scan/**", "train/**"], "subscribe": ["labels/**", "model/**"], "query": ["status/**", "log/append/*"], "watch": ["alive/**"]}
GRANTS: dict[str, dict[str, list[str]]] = {
    "hasher": {"put": ["labels/**", "learn/*"], "subscribe": ["scan/**", "log/entry/*", "model/**"], "query": ["model/**"],
               "answer": ["status/hasher/*"], "token": ["alive/hasher/*"], "watch": ["alive/hasher/*"]},
    "learner": {"put": ["model/shard/*", "log/progress/*"], "subscribe": ["learn/*", "model/encoding", "model/bootstrap"], "query": ["model/encoding"],
                "answer": ["model/shard/*", "model/encoding", "status/learner/*"], "token": ["alive/learner/*"]},
    "context": {"put": ["model/encoding", "model/context", "log/progress/*"], "subscribe": ["learn/context", "model/encoding", "model/bootstrap"],
                "query": ["model/encoding"], "answer": ["model/encoding", "model/context", "status/learner/*"], "token": ["alive/learner/*"]},
    "trainlog": {"put": ["log/entry/*"], "subscribe": ["train/**", "log/progress/*", "model/encoding"], "answer": ["log/append/*", "status/trainlog/*"],
                 "token": ["alive/trainlog/*"]},
    "gateway": {"subscribe": ["model/**"], "query": ["model/**", "log/append/*", "status/trainlog/*"], "answer": ["status/gateway/*"],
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


def _keys(prefix: str, exprs) -> list[str]:
    Keys(prefix)  # a bad prefix is refused here
    return sorted({f"{prefix}/{e}" for e in exprs})


def access_control(prefix: str = DEFAULT_PREFIX) -> dict:
    """Zenoh's ``access_control`` section for the roles of :data:`GRANTS` (subjects by user
    name: the user of a role is the role's name), default deny."""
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
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "usernames": [role]} for role in GRANTS],
        "policies": policies,
    }


def _scouting_off() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(listen: list[str], dictionary_file: str, prefix: str = DEFAULT_PREFIX) -> dict:
    """A router that lets in the users of ``dictionary_file`` and applies the roles' access control."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": _scouting_off(),
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary_file}}},
        "access_control": access_control(prefix),
    }


def client_config(connect: list[str], user: str, password: str) -> dict:
    """A client of the closed bus: its endpoints, scouting off, its user and password."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": _scouting_off(),
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }


@dataclass(frozen=True)
class ClosedBus:
    """The files of a closed bus, in one folder."""

    folder: Path

    @property
    def dictionary(self) -> Path:
        return self.folder / "credentials.txt"

    @property
    def router(self) -> Path:
        return self.folder / "router.json5"

    def client(self, role: str) -> Path:
        if role not in GRANTS:
            raise ValueError(f"unknown bus role {role!r}: one of {', '.join(ROLES)}")
        return self.folder / f"{role}.json5"


def write_closed_bus(folder, listen: str, connect: str | None = None, prefix: str = DEFAULT_PREFIX) -> ClosedBus:
    """Write a closed bus's files into ``folder`` (made 0700 if new; files 0600): the router's
    dictionary, with a fresh random password per role, the router's config (listening on
    ``listen``) and one client config per role (connecting to ``connect``, else ``listen``).
    Files of an earlier call are replaced, passwords and all."""
    bus = ClosedBus(Path(folder))
    bus.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    write_atomic(bus.dictionary, "".join(f"{role}:{pw}\n" for role, pw in passwords.items()).encode(), mode=0o600)
    write_atomic(bus.router, _json(router_config([listen], str(bus.dictionary.resolve()), prefix)), mode=0o600)
    for role, pw in passwords.items():
        write_atomic(bus.client(role), _json(client_config([connect or listen], role, pw)), mode=0o600)
    return bus


def _json(doc: dict) -> bytes:
    return (json.dumps(doc, indent=2) + "\n").encode()
