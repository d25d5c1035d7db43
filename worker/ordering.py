"""Each sensor's answers in the order of its scans, whichever hasher labelled them.

The hashers share a sensor's scans (``Hasher.mine``), so a scan's labels can be done before
those of the scan before it, on another hasher or on another thread of this one. Every hasher
sees every scan (it decodes each to know whether it is its own) and every answer (it
subscribes to ``labels/**``), so it knows which earlier scans of a stream are still being
labelled somewhere, and by which member. :class:`SensorOrder` holds an answer back until the
fleet has answered every earlier scan of its stream (sensor and frame) that it saw, until the
member that took that scan is gone (its liveliness token went: it died, or hangs), or until
``hold_s`` has passed since that scan came.

One thread, :meth:`SensorOrder.run`, owns all the state and does every put, so answers
leave in the order it releases them; the Zenoh callbacks and the labelling threads only hand
it events.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

#: how long an answer waits at most for an earlier scan's answer, from when that scan came: a
#: little over the hasher's ``max_scan_age_s`` (2 s), by when a live hasher has answered every
#: scan it took, labelled or ``too_old``
HOLD_S = 2.5
#: how long a stream's answered seqs are remembered: one that comes after its answer (a late
#: callback) is not waited for
_REMEMBERED_S = 10.0

Stream = tuple[str, str]  # (sensor, frame)
Puts = list[tuple[str, bytes]]  # the (key, payload) puts of one answer


class SensorOrder:
    """Answers released in each stream's seq order; ``publish(key, payload)`` puts one."""

    def __init__(self, publish: Callable[[str, bytes], None], hold_s: float = HOLD_S, clock: Callable[[], float] = time.monotonic):
        self.publish, self.hold_s, self.clock = publish, hold_s, clock
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: dict[Stream, dict[int, tuple[float, int | None]]] = {}  # seen, not answered: seq -> (when it stops being waited for, its member)
        self._held: dict[Stream, dict[int, Puts]] = {}  # this hasher's answers waiting for earlier ones
        self._answered: dict[Stream, dict[int, float]] = {}  # seq -> when it was answered
        self.held_total = 0  # answers that waited for an earlier one (the hasher's status reports both)
        self.gave_up = 0  # earlier scans not waited for any more: their member went, or hold_s passed
        self._thread: threading.Thread | None = None

    # -- events, from any thread ----------------------------------------------------------
    def seen(self, sensor: str, frame: str, seq: int, member: int | None = None) -> None:
        """A scan came, taken by hasher ``member`` (this one or another)."""
        self._events.put(("seen", (sensor, frame), int(seq), (self.clock(), member)))

    def gone(self, member: int) -> None:
        """Hasher ``member``'s token went: the scans it took are not waited for."""
        self._events.put(("gone", None, 0, member))

    def answered(self, sensor: str, frame: str, seq: int) -> None:
        """A scan's answer went out on the bus (any hasher's)."""
        self._events.put(("answered", (sensor, frame), int(seq), None))

    def ready(self, sensor: str, frame: str, seq: int, puts: Puts) -> None:
        """This hasher's answer to a scan, to put once the earlier ones are out."""
        self._events.put(("ready", (sensor, frame), int(seq), puts))

    # -- the publishing thread --------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="hasher-answers", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread, once it has put every answer it holds."""
        if self._thread is not None:
            self._events.put(("stop", None, 0, None))
            self._thread.join(timeout)
            self._thread = None

    def run(self) -> None:
        while True:
            try:
                event = self._events.get(timeout=self._wait())
            except queue.Empty:
                event = None
            if event is not None and event[0] == "stop":
                for stream in list(self._held):
                    self._release(stream, everything=True)
                return
            try:
                if event is not None:
                    self.handle(*event)
                self.expire()
            except Exception:  # noqa: BLE001 - a failed put must not stop the answers that follow
                log.exception("could not put an answer")

    def handle(self, kind: str, stream: Stream, seq: int, extra) -> None:
        """One event (what :meth:`run` does with it; called directly by tests)."""
        if kind == "seen":
            if seq not in self._answered.get(stream, {}):
                came, member = extra
                self._pending.setdefault(stream, {})[seq] = (came + self.hold_s, member)
        elif kind == "gone":
            for stream in list(self._pending):
                lost = [seq for seq, (_, member) in self._pending[stream].items() if member == extra]
                for seq in lost:
                    del self._pending[stream][seq]
                if not self._pending[stream]:
                    del self._pending[stream]
                if lost:
                    self.gave_up += len(lost)
                    self._release(stream)
        elif kind == "answered":
            self._answer(stream, seq)
            self._release(stream)
        elif kind == "ready":
            self._pending.get(stream, {}).pop(seq, None)
            self._held.setdefault(stream, {})[seq] = extra
            self._release(stream)
            if seq in self._held.get(stream, {}):
                self.held_total += 1

    def expire(self) -> None:
        """Stop waiting for the scans seen ``hold_s`` ago and still not answered; forget old answers."""
        now = self.clock()
        for stream in list(self._pending):
            late = [seq for seq, (until, _) in self._pending[stream].items() if until <= now]
            for seq in late:
                del self._pending[stream][seq]
                self.gave_up += 1
            if not self._pending[stream]:
                del self._pending[stream]
            if late:
                self._release(stream)
        for stream in list(self._answered):
            kept = {seq: at for seq, at in self._answered[stream].items() if now - at < _REMEMBERED_S}
            if kept:
                self._answered[stream] = kept
            else:
                del self._answered[stream]

    def _answer(self, stream: Stream, seq: int) -> None:
        pending = self._pending.get(stream)
        if pending is not None:
            pending.pop(seq, None)
            if not pending:
                del self._pending[stream]
        self._answered.setdefault(stream, {})[seq] = self.clock()

    def _release(self, stream: Stream, *, everything: bool = False) -> None:
        held = self._held.get(stream)
        if not held:
            return
        waiting_for = min(self._pending.get(stream, {}), default=None)
        for seq in sorted(held):
            if not everything and waiting_for is not None and waiting_for < seq:
                break
            for key, payload in held.pop(seq):
                self.publish(key, payload)
            self._answer(stream, seq)
        if not held:
            del self._held[stream]

    def _wait(self) -> float | None:
        """Seconds until the next scan stops being waited for (None: nothing to wait for)."""
        if not self._pending and not self._answered:
            return None
        soonest = min((until for p in self._pending.values() for until, _ in p.values()), default=self.clock() + 1.0)
        return max(0.0, min(1.0, soonest - self.clock()))
