"""The roles of a closed bus and their rules: what each role may put, subscribe to, query,
answer and declare under the prefix (:data:`GRANTS`), and Zenoh's ``access_control`` section
that holds every router to them, default deny (:func:`access_control`). The roles' table, and
why a mesh's routers are named by certificate: docs/SECURITY.md.
"""

from __future__ import annotations

from worker.bus import DEFAULT_PREFIX, Keys

#: the roles, in the order of the files and the dictionary
ROLES = ("hasher", "learner", "context", "trainlog", "gateway", "client", "operator")
#: what a role does on the bus; key expressions under the prefix. ``put``: publications it
#: makes; ``subscribe``: what it subscribes to (and so receives); ``query``: what it queries (and
#: the replies it receives); ``answer``: its queryables (it receives the queries of their section
#: and replies on their keys); ``token``: its liveliness tokens; ``watch``: liveliness it asks for
_CLIENT = {"put": ["scan/**", "train/**"], "subscribe": ["labels/**", "model/**"], "query": ["status/**", "log/append/*"], "watch": ["alive/**"]}
GRANTS: dict[str, dict[str, list[str]]] = {
    "hasher": {"put": ["labels/**", "learn/*"], "subscribe": ["scan/**", "labels/**", "log/entry/*", "model/**"], "query": ["model/**"],
               "answer": ["status/hasher/*"], "token": ["alive/hasher/*"], "watch": ["alive/hasher/*", "alive/learner/*"]},
    "learner": {"put": ["model/shard/*", "log/progress/*"], "subscribe": ["learn/*", "model/encoding", "model/bootstrap"], "query": ["model/encoding"],
                "answer": ["model/shard/*", "model/encoding", "status/learner/*"], "token": ["alive/learner/*"]},
    "context": {"put": ["model/encoding", "model/context", "log/progress/*"], "subscribe": ["learn/context", "model/encoding", "model/bootstrap"],
                "query": ["model/encoding"], "answer": ["model/encoding", "model/context", "classes/change", "status/learner/*"], "token": ["alive/learner/*"]},
    "trainlog": {"put": ["log/entry/*"], "subscribe": ["train/**", "log/progress/*", "model/encoding"], "query": ["model/encoding"],
                 "answer": ["log/append/*", "status/trainlog/*"],
                 "token": ["alive/trainlog/*"]},
    "gateway": {"subscribe": ["model/**", "scan/**", "labels/**"], "query": ["model/**", "log/append/*", "classes/change", "status/**"], "answer": ["status/gateway/*"],
                "token": ["alive/gateway/*"], "watch": ["alive/**"]},
    "client": _CLIENT,
    "operator": {**_CLIENT, "put": [*_CLIENT["put"], "model/bootstrap"], "query": [*_CLIENT["query"], "classes/change"]},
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
    the prefix (docs/SECURITY.md, "Between routers")."""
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
