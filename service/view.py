"""What the viewer (``GET /``) shows: the latest labelled scan of each sensor, from the bus.

The gateway subscribes to ``{prefix}/scan/**`` and ``{prefix}/labels/**``. While someone
watches (a request of the viewer's in the last :data:`WATCHING_S` seconds, an event stream
open) a scan's points wait (thinned to ``view_points`` for display: the fleet labels every point) until its labels
come; the labelled scan then replaces the one its sensor showed. Only the latest scan of a
sensor is kept, and each browser fetches it when it has drawn the last one, so a slow browser
skips scans rather than fall behind. ``POST /v1/classify?show=NAME`` shows its cloud here too.
The labels messages also give the scan latency of the last minute (p50, p99).
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, replace

import numpy as np

from stacklsh.classes import UNLABELLED
from stacklsh.display import thinned
from worker.bus import Keys, Stats
from worker.messages import MessageError, decode_labels, decode_scan, is_cdr

#: scans of one sensor waiting for their labels (the hasher's queue of two and its workers)
PENDING_PER_SENSOR = 4
#: how long after the viewer's last request scans are still kept for it: with no one watching,
#: a scan costs the gateway nothing (decoding every 100k-point scan at 10 Hz took 5% of a core)
WATCHING_S = 30.0
#: the scan latencies kept for the last minute's percentiles
LATENCY_WINDOW_S = 60.0
_LATENCIES_KEPT = 50_000


@dataclass(frozen=True)
class ViewFrame:
    """A labelled cloud as the viewer shows it: its labels message's counts, its points thinned."""

    sensor: str
    source: str  # "bus" (a scan and its labels) or "file" (POST /v1/classify?show=)
    frame: str
    seq: int
    model_version: int
    latency_ms: float
    arrived: float  # time.time()
    counts: np.ndarray  # int64 (256,): points of each label in the labels message (255: not labelled)
    centre: np.ndarray  # float64 (3,): the points shown are relative to it
    points: np.ndarray  # float32 (k, 3): the points shown (every point, or view_points of them)
    labels: np.ndarray  # uint8 (k,)
    id: int = 0  # the viewer's version when it took the frame: a later frame has a larger id

    def entry(self, n_classes: int) -> dict:
        """The frame as ``GET /v1/view`` lists it (counts of the first ``n_classes`` labels)."""
        n = max(n_classes, int(np.flatnonzero(self.counts[:UNLABELLED]).max(initial=-1)) + 1)
        return {"id": self.id, "sensor": self.sensor, "source": self.source, "frame": self.frame, "seq": self.seq, "model_version": self.model_version,
                "latency_ms": round(self.latency_ms, 3), "age_s": round(max(0.0, time.time() - self.arrived), 3),
                "points": int(self.counts.sum()), "shown": len(self.points), "counts": self.counts[:n].tolist(),
                "unlabelled": int(self.counts[UNLABELLED])}

    def to_bytes(self, n_classes: int) -> bytes:
        """The frame for the page: a little-endian uint32 L, L bytes of JSON (:meth:`entry` and
        ``centre``, padded with spaces so what follows is 4-byte aligned), then the k points
        as float32 x y z (relative to ``centre``) and their k labels as uint8."""
        head = json.dumps({**self.entry(n_classes), "centre": self.centre.tolist()}).encode()
        head += b" " * (-len(head) % 4)
        return b"".join((struct.pack("<I", len(head)), head, np.ascontiguousarray(self.points, "<f4").tobytes(), self.labels.tobytes()))


def view_frame(sensor: str, source: str, frame: str, seq: int, points: np.ndarray, labels: np.ndarray, shown,
               model_version: int, latency_ms: float, counts: np.ndarray | None = None) -> ViewFrame:
    """A :class:`ViewFrame` of ``points[shown]`` (``shown``: indices of :func:`stacklsh.display.thinned`,
    None for all) and their ``labels``; ``counts`` from all of ``labels`` unless given."""
    if counts is None:
        counts = np.bincount(labels, minlength=256)
    if shown is not None:
        points, labels = points[shown], labels[shown]
    centre = points.mean(axis=0, dtype=np.float64) if len(points) else np.zeros(3)
    return ViewFrame(sensor, source, frame, int(seq), int(model_version), float(latency_ms), time.time(), counts,
                     centre, (points - centre).astype(np.float32), np.ascontiguousarray(labels, np.uint8))


@dataclass
class _Waiting:
    """A scan's points for display (thinned, ``shown`` its indices in the scan), until its labels come."""

    n: int  # the scan's points (its labels message has as many labels, or ``len(keep)``)
    points: np.ndarray
    shown: np.ndarray | None
    keep: np.ndarray | None  # a PointCloud2's finite points (its labels cover every point)


class Viewer:
    """The latest labelled cloud of each sensor (at most ``max_sensors``: the one updated
    longest ago is forgotten), and the scan latencies of the last minute. Thread-safe: the bus
    callbacks write, the routes read."""

    def __init__(self, keys: Keys, stats: Stats, *, view_points: int, max_sensors: int, max_points: int):
        self.keys, self.stats = keys, stats
        self.view_points, self.max_sensors, self.max_points = view_points, max_sensors, max_points
        self.version = 0  # bumped at every change the page shows
        self._frames: OrderedDict[str, ViewFrame] = OrderedDict()
        self._waiting: OrderedDict[str, OrderedDict[tuple[str, int], _Waiting]] = OrderedDict()
        self._latencies: deque[tuple[float, float]] = deque(maxlen=_LATENCIES_KEPT)
        self._lock = threading.Lock()
        self._watched = -math.inf  # time.monotonic() of the viewer's last request

    def watched(self) -> None:
        """Someone looks (a request of the viewer's): keep the scans for :data:`WATCHING_S` s."""
        self._watched = time.monotonic()

    @property
    def watching(self) -> bool:
        return time.monotonic() - self._watched < WATCHING_S

    def pending(self, sensor: str) -> int:
        """Scans of ``sensor`` kept, waiting for their labels."""
        with self._lock:
            return len(self._waiting.get(sensor, ()))

    def subscribe(self, session) -> list:
        """Subscribe to the scans and their labels; the handles to undeclare."""
        return [session.declare_subscriber(self.keys.scan("**"), self._on_scan),
                session.declare_subscriber(self.keys.labels("**"), self._on_labels)]

    def _on_scan(self, sample) -> None:
        if not self.watching:
            return
        sensor = self.keys.sensor_of(str(sample.key_expr), "scan")
        try:
            cloud = decode_scan(sample.payload.to_bytes(), max_points=self.max_points)
        except MessageError as exc:
            self.stats.reject("view_scan", exc.reason)
            return
        shown = thinned(len(cloud.points), self.view_points, seed=cloud.seq & 0xFFFFFFFF)
        waiting = _Waiting(len(cloud.points), cloud.points if shown is None else cloud.points[shown], shown, None if cloud.ros is None else cloud.ros.keep)
        with self._lock:
            scans = self._waiting.pop(sensor, None) or OrderedDict()
            self._waiting[sensor] = scans  # the sensor heard from last, forgotten last
            scans[(cloud.frame, cloud.seq)] = waiting
            while len(scans) > PENDING_PER_SENSOR:
                scans.popitem(last=False)
            while len(self._waiting) > self.max_sensors:
                self._waiting.popitem(last=False)

    def _on_labels(self, sample) -> None:
        data = sample.payload.to_bytes()
        if is_cdr(data):  # the PointCloud2 copy of a labels message (--ros-labels)
            return
        key = self.keys.sensor_of(str(sample.key_expr), "labels")
        try:
            doc = decode_labels(data)
            frame, seq, labels = doc["frame"], doc["seq"], doc["labels"]
            version, latency = int(doc["model_version"]), float(doc["latency_ms"])
            if not isinstance(frame, str) or not isinstance(seq, int) or not math.isfinite(latency):
                raise ValueError("frame, seq or latency_ms")
        except (MessageError, KeyError, TypeError, ValueError):
            self.stats.reject("view_labels", "schema")
            return
        if doc.get("status", "labelled") != "labelled":
            return
        with self._lock:
            self._latencies.append((time.monotonic(), latency))
            waiting = self._waiting.get(key, {}).pop((frame, seq), None)
        if waiting is None:  # a scan this gateway did not see (or one already forgotten)
            return
        if len(labels) != (waiting.n if waiting.keep is None else len(waiting.keep)) or (len(labels) and labels.max() > UNLABELLED):
            self.stats.reject("view_labels", "shape")
            return
        own = labels if waiting.keep is None else labels[waiting.keep]  # the labels of the points shown
        labels_shown = own if waiting.shown is None else own[waiting.shown]
        counts = np.bincount(labels.astype(np.intp), minlength=256)
        self.put(view_frame(key, "bus", frame, seq, waiting.points, labels_shown, None, version, latency, counts))

    def show(self, name: str, frame: str, seq: int, points: np.ndarray, labels: np.ndarray, model_version: int, latency_ms: float) -> None:
        """Show a cloud labelled over HTTP (``POST /v1/classify?show=NAME``) as sensor ``name``."""
        shown = thinned(len(points), self.view_points, seed=seq & 0xFFFFFFFF)
        self.put(view_frame(name, "file", frame, seq, points, labels, shown, model_version, latency_ms))

    def put(self, frame: ViewFrame) -> None:
        with self._lock:
            self._frames.pop(frame.sensor, None)
            self._frames[frame.sensor] = replace(frame, id=self.version + 1)
            while len(self._frames) > self.max_sensors:
                self._frames.popitem(last=False)
            self.version += 1

    def frame(self, sensor: str) -> ViewFrame | None:
        with self._lock:
            return self._frames.get(sensor)

    def frames(self) -> list[ViewFrame]:
        with self._lock:
            return sorted(self._frames.values(), key=lambda f: f.sensor)

    def latency(self) -> dict:
        """The scans labelled in the last minute and their latency's p50 and p99 (ms; None without scans)."""
        since = time.monotonic() - LATENCY_WINDOW_S
        with self._lock:
            while self._latencies and self._latencies[0][0] < since:
                self._latencies.popleft()
            values = np.array([ms for _, ms in self._latencies])
        p50, p99 = np.percentile(values, [50, 99]).tolist() if len(values) else (None, None)
        return {"window_s": LATENCY_WINDOW_S, "scans": len(values), "p50_ms": p50, "p99_ms": p99}
