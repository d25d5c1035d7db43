"""Zenoh sessions, the key expressions of the bus, and the counters every worker reports.

Every config made here turns multicast scouting off and names its endpoints (a router
listens, a client connects), so nothing is sent to the LAN and nothing is found by chance.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass

import zenoh

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "pcc"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: how a client tries its router again once the link is gone: 0.1 s after, then at most every
#: half second (a router restarted in a second or so is found within half a second of it;
#: a try on a closed port costs a refused connection)
RECONNECT = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
BLOCK = zenoh.CongestionControl.BLOCK
DROP = zenoh.CongestionControl.DROP
#: the lease of a session the router is to give up within a second of silence (a process
#: stopped, hung or cut off): its liveliness tokens go with it, and whatever the router was
#: blocked on sending it is freed. Zenoh's default, 10 s, stays on the sessions whose puts
#: wait by design on a slow receiver (a hasher's learn rows, the training log's entries): the
#: router, blocked forwarding them, reads nothing else of that session meanwhile, and a short
#: lease would end a healthy session under load.
WATCHED_LEASE_S = 1.0


def zenoh_config(*, mode: str = "client", listen: list[str] | None = None, connect: list[str] | None = None, file: str | None = None,
                 lease_s: float | None = None) -> zenoh.Config:
    """A Zenoh config: multicast scouting off, the given endpoints and nothing else.

    ``file`` (JSON5, e.g. a router's or a role's file of ``stacklsh bus-credentials``) is the
    base; ``listen`` and ``connect`` replace its endpoints when given, and multicast
    scouting is turned off whatever it says. ``lease_s``: the lease this session announces,
    after which a silent session is given up (e.g. :data:`WATCHED_LEASE_S`).
    """
    if mode not in ("router", "client", "peer"):
        raise ValueError(f"unknown Zenoh mode {mode!r}")
    if file:
        try:
            cfg = zenoh.Config.from_file(file)
        except zenoh.ZError as exc:
            raise ValueError(f"Zenoh config {file}: {exc}") from None
    else:
        cfg = zenoh.Config()
        if mode == "router" and not listen:
            raise ValueError("a router needs --listen endpoints (or --config)")
        if mode == "client" and not connect:
            raise ValueError("a client needs --connect endpoints (or --zenoh-config)")
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client":
        # back within a tenth of a second of the router's return (Zenoh's default first waits
        # 1 s, then 2 s, then 4 s: a router restarted in under a second cost its clients 3 s)
        cfg.insert_json5("connect/retry", json.dumps(RECONNECT))
    if lease_s is not None:
        cfg.insert_json5("transport/link/tx/lease", json.dumps(round(lease_s * 1000)))
    if listen or not file:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    if connect or not file:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    return cfg


def open_session(connect: list[str] | str | None, config_file: str | None = None, lease_s: float | None = None) -> zenoh.Session:
    """A client session to the router(s) (fails at once, clearly, when none answers)."""
    connect = [connect] if isinstance(connect, str) else list(connect or [])
    if not connect and not config_file:
        connect = [DEFAULT_ENDPOINT]
    try:
        return zenoh.open(zenoh_config(mode="client", connect=connect, file=config_file, lease_s=lease_s))
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot reach a Zenoh router at {', '.join(connect) or config_file}: {exc}") from None


def open_router(listen: list[str] | None, config_file: str | None = None) -> zenoh.Session:
    """A router's session on the ``listen`` endpoints (or its ``config_file``'s); ConnectionError,
    clearly, when one cannot be listened on (a port another process holds, an address this host
    does not have)."""
    try:
        return zenoh.open(zenoh_config(mode="router", listen=listen, file=config_file))
    except zenoh.ZError as exc:
        raise ConnectionError(f"the router cannot listen on {', '.join(listen or []) or 'the endpoints of ' + str(config_file)}: {exc}") from None


@dataclass(frozen=True)
class Keys:
    """The key expressions under one prefix (DESIGN.md, "The bus")."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self):
        if not self.prefix or any(c in self.prefix for c in "*$?#") or self.prefix.startswith("/") or self.prefix.endswith("/"):
            raise ValueError(f"bad key prefix {self.prefix!r}")

    def scan(self, sensor: str = "*") -> str:
        return f"{self.prefix}/scan/{sensor}"

    def train(self, sensor: str = "*") -> str:
        return f"{self.prefix}/train/{sensor}"

    def labels(self, sensor: str = "*") -> str:
        return f"{self.prefix}/labels/{sensor}"

    def learn(self, code: int | str = "*") -> str:
        return f"{self.prefix}/learn/{code}"

    @property
    def learn_context(self) -> str:
        return f"{self.prefix}/learn/context"

    def model(self, part: str = "**") -> str:
        return f"{self.prefix}/model/{part}"

    def classes(self) -> str:
        """The context learner's queryable for the class table: a query without payload is
        answered with the table, one with a class change (JSON) makes it
        (:func:`worker.client.change_classes`)."""
        return f"{self.prefix}/classes/change"

    def log_append(self, sensor: str = "*") -> str:
        """The training log's queryable: a labelled cloud in, its lsn back once committed."""
        return f"{self.prefix}/log/append/{sensor}"

    def log_entry(self, lsn: int | str = "*") -> str:
        return f"{self.prefix}/log/entry/{lsn}"

    def log_progress(self, learner: str = "*") -> str:
        return f"{self.prefix}/log/progress/{learner}"

    def alive(self, role: str = "*", ident: str = "*") -> str:
        return f"{self.prefix}/alive/{role}/{ident}"

    def status(self, role: str = "*", ident: str = "*") -> str:
        return f"{self.prefix}/status/{role}/{ident}"

    def sensor_of(self, key: str, kind: str) -> str:
        """The {sensor} part of ``{prefix}/{kind}/{sensor...}``."""
        head = f"{self.prefix}/{kind}/"
        return key.removeprefix(head)


class Stats:
    """Thread-safe counters of one worker: what it handled and what it rejected, by reason."""

    def __init__(self, metrics=None):
        self._lock = threading.Lock()
        self.counts: Counter = Counter()
        self.rejected: Counter = Counter()
        self.started = time.time()
        self.metrics = metrics  # a worker.metrics.Metrics, which counts rejections too

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counts[name] += n

    def reject(self, key_kind: str, reason: str) -> None:
        with self._lock:
            self.rejected[f"{key_kind}:{reason}"] += 1
        if self.metrics is not None:
            self.metrics.reject(key_kind, reason)

    def snapshot(self) -> dict:
        with self._lock:
            return {"counts": dict(self.counts), "rejected": dict(self.rejected), "uptime_s": time.time() - self.started}


class Presence:
    """A worker's liveliness token and its status queryable (JSON: role, id, counters, extra)."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, ident: str, stats: Stats, extra=None):
        self.role, self.ident, self.stats, self.extra = role, ident, stats, extra
        self._token = session.liveliness().declare_token(keys.alive(role, ident))
        self.key = keys.status(role, ident)
        self._queryable = session.declare_queryable(self.key, self._answer)

    def _answer(self, query) -> None:
        doc = {"role": self.role, "id": self.ident, "pid": os.getpid(), "host": socket.gethostname(), **self.stats.snapshot()}
        if self.extra is not None:
            doc.update(self.extra())
        query.reply(self.key, json.dumps(doc))  # its own key, which a closed bus lets it answer on

    def close(self) -> None:
        undeclare([self._queryable, self._token])


def undeclare(handles) -> None:
    """Undeclare subscribers, queryables and tokens; one already gone (session closed) is fine."""
    for handle in handles:
        try:
            handle.undeclare()
        except zenoh.ZError:
            pass


def fleet_status(session: zenoh.Session, keys: Keys, timeout: float = 2.0, role: str = "*") -> list[dict]:
    """The status of every worker (of ``role``) that answers within ``timeout``."""
    out = []
    for reply in session.get(keys.status(role), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            try:
                out.append(json.loads(reply.ok.payload.to_bytes()))
            except ValueError:
                log.warning("a status reply that is not JSON on %s", reply.ok.key_expr)
    return out


def parse_fraction(text: str, what: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n), checked: 0 <= i < n."""
    try:
        i, n = (int(part) for part in text.split("/"))
    except ValueError:
        raise ValueError(f"{what} must look like i/n (for example 0/2), got {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"{what} {text!r}: need 0 <= i < n")
    return i, n
