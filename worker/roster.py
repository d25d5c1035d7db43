"""The roster: which workers of the fleet are there, and which answer.

Every worker holds a liveliness token (``alive/{role}/{id}``) and answers a status query
(``status/{role}/{id}``). A process that died, or whose host is cut off, loses its token once
the router gives its session up; one stopped or hung keeps it (for the lease of its session)
but does not answer. The roster follows the tokens and asks every worker's status every
``poll_s``, and reports each worker it has seen as:

- ``answering``: its status came within the last ``silent_after_s``;
- ``silent``: it has not answered for longer (stopped, hung, or too busy to answer);
- ``gone``: its token went away (dead, shut down, or cut off), until it comes back.

A worker gone for longer than ``forget_after_s`` is no longer reported (a fleet scaled
down). The gateway reports the roster in ``GET /v1/model`` (``workers``) and its counts by
role and state in the metric ``stacklsh_fleet_workers``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from worker.bus import Keys, fleet_status, undeclare

log = logging.getLogger(__name__)

STATES = ("answering", "silent", "gone")


@dataclass
class Seen:
    """What the roster knows of one worker (monotonic times)."""

    role: str
    ident: str
    first_seen: float
    answered: float | None = None  # its last status answer
    token: bool = False
    gone_since: float | None = None
    pid: int | None = None  # of its last status answer
    host: str | None = None


class Roster:
    def __init__(self, keys: Keys, *, poll_s: float = 1.0, silent_after_s: float = 3.0, forget_after_s: float = 600.0, clock=time.monotonic):
        self.keys = keys
        self.poll_s, self.silent_after_s, self.forget_after_s = poll_s, silent_after_s, forget_after_s
        self.clock = clock
        self._seen: dict[tuple[str, str], Seen] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._handles = []

    def _entry(self, role: str, ident: str, now: float) -> Seen:
        seen = self._seen.get((role, ident))
        if seen is None:
            seen = self._seen[(role, ident)] = Seen(role, ident, now)
        return seen

    # -- what it hears --------------------------------------------------------------------------
    def token(self, key: str, present: bool) -> None:
        """A liveliness token ``{prefix}/alive/{role}/{id}`` came (``present``) or went."""
        role, _, ident = key.removeprefix(f"{self.keys.prefix}/alive/").partition("/")
        if not role or not ident:
            return
        now = self.clock()
        with self._lock:
            seen = self._entry(role, ident, now)
            if present:
                if seen.gone_since is not None:
                    log.info("%s/%s is back", role, ident)
                seen.token, seen.gone_since = True, None
            elif seen.token:
                seen.token, seen.gone_since = False, now
                log.warning("%s/%s is gone: its liveliness token went away", role, ident)

    def answered(self, docs: list[dict]) -> None:
        """The status answers of one poll."""
        now = self.clock()
        with self._lock:
            for doc in docs:
                role, ident = doc.get("role"), doc.get("id")
                if isinstance(role, str) and isinstance(ident, str):
                    seen = self._entry(role, ident, now)
                    if seen.answered is not None and now - seen.answered > self.silent_after_s:
                        log.info("%s/%s answers again after %.1f s", role, ident, now - seen.answered)
                    seen.answered = now
                    seen.pid, seen.host = doc.get("pid"), doc.get("host")

    # -- what it says ---------------------------------------------------------------------------
    def state(self, seen: Seen, now: float) -> str:
        if seen.gone_since is not None:
            return "gone"
        since = seen.answered if seen.answered is not None else seen.first_seen
        return "answering" if now - since <= self.silent_after_s else "silent"

    def report(self) -> dict[str, dict]:
        """``{"{role}/{id}": {"role", "state", "silent_s", "pid", "host"}}``: ``silent_s``, seconds
        since it last answered (since it was first seen, if it never did); ``pid`` and ``host``
        of its last answer (None before one)."""
        now = self.clock()
        out = {}
        with self._lock:
            for key in [k for k, s in self._seen.items() if s.gone_since is not None and now - s.gone_since > self.forget_after_s]:
                del self._seen[key]
            for (role, ident), seen in sorted(self._seen.items()):
                since = seen.answered if seen.answered is not None else seen.first_seen
                out[f"{role}/{ident}"] = {"role": role, "state": self.state(seen, now), "silent_s": round(now - since, 3), "pid": seen.pid, "host": seen.host}
        return out

    def counts(self) -> dict[tuple[str, str], int]:
        """Workers by (role, state), every state of every role seen (0 included)."""
        report = self.report()
        counts = {(w["role"], state): 0 for w in report.values() for state in STATES}
        for w in report.values():
            counts[(w["role"], w["state"])] += 1
        return counts

    # -- on the bus -----------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        """Follow the tokens and poll the status of the fleet on ``session``, until :meth:`close`."""

        def on_token(sample) -> None:
            self.token(str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE)

        self._handles.append(session.liveliness().declare_subscriber(self.keys.alive("*", "*"), on_token, history=True))

        def poll() -> None:
            while not self._stop.is_set():
                started = self.clock()
                try:
                    self.answered(fleet_status(session, self.keys, timeout=self.poll_s))
                except Exception:  # noqa: BLE001 - the roster goes on while the session does
                    if self._stop.is_set():
                        return
                    log.exception("a status poll failed")
                self._stop.wait(max(0.0, self.poll_s - (self.clock() - started)))

        self._thread = threading.Thread(target=poll, name="roster", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        undeclare(self._handles)
        self._handles.clear()
