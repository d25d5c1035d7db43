"""The scan client: a Python program's way to a running fleet. It sends labelled clouds to the
training log and scans to the hashers, collects the labels that come back, and talks HTTP to
the gateway, speaking only the public contract (scan, train, labels, HTTP), so it is what a
sensor's script, the demo, the benchmarks and the tests use alike."""

from __future__ import annotations

import json
import logging
import threading
import time
import urllib.error
import urllib.request
from collections import deque

import numpy as np

from worker.bus import BLOCK, DEFAULT_PREFIX, Keys, fleet_status, open_session
from worker.messages import MessageError, decode_labels, encode_cloud
from worker.trainlog import append

log = logging.getLogger(__name__)


class NotSent(ConnectionError):
    """A scan not put on the bus: the session had no router (it is away, or restarting), and
    the client holds none (``hold_s=0``)."""


class ClassChangeRefused(ValueError):
    """A class change (or a read of the table) that the fleet's context learner refused, or
    that no context learner answered (``reason`` ``no_learner``); ``reason`` as its answer's."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def change_classes(session, keys: Keys, change: dict | None = None, *, encoding: str | None = None, timeout: float = 10.0) -> dict:
    """The fleet's class table (``change`` None) or, given a class change
    (:class:`stacklsh.classes.ClassChange`'s document: ``{"op": "add", "name": "car", "reads":
    [10]}``), the table once the change is made and saved by the context learner
    (:mod:`worker.context`): ``{"encoding", "class_table", "class_changes"}`` (and ``made``).
    ``encoding``: the id (hex) of the table the change was meant for; refused (``conflict``)
    if the table changed since. :class:`ClassChangeRefused` saying why not."""
    payload = None if change is None else json.dumps({"change": change, **({"encoding": encoding} if encoding else {})})
    for reply in session.get(keys.classes(), payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        try:
            err = json.loads(reply.err.payload.to_bytes())
        except ValueError:  # Zenoh's own ("Timeout")
            break
        if isinstance(err, dict):
            raise ClassChangeRefused(err.get("reason", "refused"), err.get("message", "the context learner refused the change"))
        break
    raise ClassChangeRefused("no_learner", f"no context learner answered within {timeout:g} s: the class table is unchanged (trying again is safe)")


class FleetClient:
    """A connection to a fleet: its Zenoh router (``connect``, e.g. ``tcp/127.0.0.1:7447``), under
    the bus's key ``prefix``, and its gateway (``http``, ``HOST:PORT``) when given.

    ``zenoh_config``: a Zenoh client config to start from, e.g. a closed bus's ``client.json5``
    (``connect`` replaces its endpoints). ``hold_s``: a scan put while the session has no
    router (away, restarting) is held, and put once one is, unless it is older than this by
    then (0: not held, :class:`NotSent` at once). Use it as a context manager: the Zenoh
    session opens on entry and closes on exit.
    """

    def __init__(self, connect: str, prefix: str = DEFAULT_PREFIX, http: str | None = None, sensor: str = "client", zenoh_config: str | None = None,
                 hold_s: float = 2.0):
        self.connect, self.keys, self.http, self.sensor = connect, Keys(prefix), http, sensor
        self.zenoh_config = zenoh_config
        self.hold_s = hold_s
        self._labels: dict[tuple[str, int], tuple[dict, float]] = {}
        self._arrived = threading.Condition()
        self.session = None
        self._held: deque = deque()  # (key, payload, held at, name) of the scans waiting for a router
        self._held_lock = threading.Lock()
        self.held = 0  # scans held for want of a router (then put, or unsent)
        self.unsent = 0  # scans never put: no router within hold_s (or NotSent, without holding)

    def __enter__(self) -> FleetClient:
        self.session = open_session(self.connect, self.zenoh_config)
        self._sub = self.session.declare_subscriber(self.keys.labels("**"), self._on_labels)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.session.close()

    def _on_labels(self, sample) -> None:
        now = time.perf_counter()
        try:
            doc = decode_labels(sample.payload.to_bytes())
        except (MessageError, KeyError):
            return
        with self._arrived:
            self._labels[(doc["frame"], doc["seq"])] = (doc, now)
            self._arrived.notify_all()

    # -- the bus ------------------------------------------------------------------------------
    def train(self, frame: str, seq: int, points, labels, sensor: str | None = None, timeout: float = 30.0) -> dict:
        """Send a labelled cloud to the training log and wait for it to be acknowledged (its
        lsn, committed); :class:`worker.trainlog.NotAcknowledged` when it is not."""
        return append(self.session, self.keys, sensor or self.sensor, encode_cloud(frame, seq, points, labels, time.time()), timeout)

    def classes(self, change: dict | None = None, *, encoding: str | None = None, timeout: float = 10.0) -> dict:
        """The fleet's class table, or a class change made (:func:`change_classes`)."""
        return change_classes(self.session, self.keys, change, encoding=encoding, timeout=timeout)

    def scan(self, frame: str, seq: int, points, sensor: str | None = None) -> float:
        """Publish a scan; returns the perf_counter time it was handed over. While the session
        has no router, Zenoh would drop the put without a word and no answer would ever come:
        the scan is held (counted in ``held``) and put, after those held before it, by the
        first call that finds a router (or :meth:`flush`), unless it is older than ``hold_s``
        by then (counted in ``unsent``, logged). With ``hold_s=0``: :class:`NotSent`, counted
        in ``unsent``."""
        payload = encode_cloud(frame, seq, points, None, time.time())
        key = self.keys.scan(sensor or self.sensor)
        now = time.perf_counter()
        if not self._has_router():
            if not self.hold_s:
                self.unsent += 1
                raise NotSent(f"scan {frame}/{seq} not sent: no router is connected ({self.connect}); the session tries it again")
            with self._held_lock:
                self._held.append((key, payload, now, f"{frame}/{seq}"))
                self.held += 1
                self._expire(now)
            return now
        self.flush()
        self.session.put(key, payload, congestion_control=BLOCK)
        return now

    def _has_router(self) -> bool:
        return any(True for _ in self.session.info.routers_zid())

    def _expire(self, now: float) -> None:
        while self._held and now - self._held[0][2] > self.hold_s:
            _, _, _, name = self._held.popleft()
            self.unsent += 1
            log.warning("scan %s not sent: no router came within %.1f s (%s)", name, self.hold_s, self.connect)

    def flush(self) -> int:
        """Put the scans held for want of a router, in order, if one is connected now (those
        older than ``hold_s`` are counted unsent); the number put."""
        with self._held_lock:
            if not self._held or not self._has_router():
                return 0
            self._expire(time.perf_counter())
            put = 0
            while self._held:
                key, payload, _, _ = self._held.popleft()
                self.session.put(key, payload, congestion_control=BLOCK)
                put += 1
            return put

    def put_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=BLOCK)

    def labels(self, frame: str, seq: int, timeout: float = 10.0):
        """``(labels message, arrival perf_counter time)``, or None after ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._arrived:
            while (frame, seq) not in self._labels:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._arrived.wait(left)
            return self._labels.pop((frame, seq))

    def status(self, timeout: float = 2.0) -> list[dict]:
        return fleet_status(self.session, self.keys, timeout)

    # -- HTTP -----------------------------------------------------------------------------------
    def get(self, path: str, timeout: float = 10.0):
        """``(status, JSON body)`` of a GET on the gateway."""
        try:
            with urllib.request.urlopen(f"http://{self.http}{path}", timeout=timeout) as r:
                return r.status, json.loads(r.read() or b"null")
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"null")

    def post(self, path: str, body: bytes, content_type: str, accept: str = "application/json", timeout: float = 60.0, headers=None):
        """``(status, raw body)`` of a POST on the gateway."""
        req = urllib.request.Request(f"http://{self.http}{path}", data=body, method="POST", headers={"Content-Type": content_type, "Accept": accept, **(headers or {})})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def model_info(self) -> dict:
        status, body = self.get("/v1/model")
        if status != 200:
            raise RuntimeError(f"GET /v1/model answered {status}: {body}")
        return body

    def wait_caught_up(self, timeout: float = 60.0) -> dict:
        """Wait until every learner has learned all the training log holds and the gateway's
        model has taken their last parts (its version the same in two looks 0.5 s apart);
        returns ``GET /v1/model``'s answer."""

        def learned_all():
            info = self.model_info()
            learners = info.get("learners") or {}
            return info if learners and all(lag["reported"] and lag["points_behind"] == 0 for lag in learners.values()) else None

        last = self.wait_for(learned_all, timeout, "every learner to learn the training log")
        deadline = time.monotonic() + timeout
        while True:
            time.sleep(0.5)
            info = self.model_info()
            if info["version"] == last["version"] or time.monotonic() > deadline:
                return info
            last = info

    def wait_for(self, predicate, timeout: float, what: str, poll_s: float = 0.25):
        """Poll ``predicate()`` until it returns something true; raise TimeoutError naming ``what``."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
            time.sleep(poll_s)


def strips(points: np.ndarray, labels: np.ndarray, n: int, margin: float = 5.0):
    """Cut a labelled cloud into ``n`` strips along x to send one at a time, each with a
    ``margin`` of geometry-only points (label 255) around its core, so that features and
    context at the core see what the whole cloud would show them. Yields ``(points, labels)``."""
    x = points[:, 0]
    edges = np.linspace(x.min(), x.max() + 1e-6, n + 1)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = (x >= a - margin) & (x < b + margin)
        lab = labels[sel].copy()
        core = (x[sel] >= a) & (x[sel] < b)
        lab[~core] = 255
        if (lab != 255).any():
            yield points[sel], lab
