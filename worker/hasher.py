"""The hasher: labels scans and turns labelled clouds into learn messages.

It subscribes to ``{prefix}/scan/**`` and ``{prefix}/train/**``. A scan is labelled with the
latest assembled model and answered on ``{prefix}/labels/{sensor}`` (before the fleet has any
model: every label 255, model version 0). A labelled cloud becomes
feature rows, batched per own code on ``{prefix}/learn/{code}`` (the learners of every code
of a row's Hamming ball take it from there, so each row travels once), and, once the fleet
has learners, out-of-fold context rows on ``{prefix}/learn/context``.

``--member i/n``: of n hashers, this one takes the clouds whose ``crc32(frame:seq) % n == i``,
so several hashers share the load and no point is learned twice.

A scan is a msgpack cloud or a CDR ``sensor_msgs/msg/PointCloud2`` (``worker.messages.decode_scan``);
the labels of a PointCloud2 cover all its ``height x width`` points, 255 for those with NaN
coordinates. ``--ros-labels``: every answer also goes out as a PointCloud2 (x, y, z float32
and a uint8 ``label`` field) on ``{prefix}/labels/{sensor}/ros``, for ROS 2 subscribers
through zenoh-bridge-ros2dds or rmw_zenoh.

``learning_session``: the session of the learning side (log entries in, learn rows out, the
encoding asked for), apart from scans and labels (``stacklsh hasher`` opens two): a learn
put waits while a learner lags or is stopped, and on one session with the labels (the
router reading nothing else of it meanwhile) it held them back.

``--workers`` threads (default 2) label scans at once: the serial stretches of one scan's
inference (sorts, numpy steps between the parallel kernels) leave cores idle that another
scan's kernels then use. One of them also learns the labelled clouds, one at a time, scans
first: two clouds learned at once make the fleet learn slower (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib

import numpy as np
import zenoh

from stacklsh import parts
from stacklsh.arrays import KeptRows, argmax_rows, gather_rows
from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.codec import encode_array
from stacklsh.configs import FLEET
from stacklsh.encoding import Encoding
from stacklsh.featureset import scale_for_spacing
from stacklsh.hashing import code_order
from stacklsh.online import context_row_bounds
from stacklsh.snapshot import SnapshotError
from stacklsh.spacing import SpacingSample
from stacklsh.synthetic import street_scene
from worker.assembly import Assembler
from worker.bus import BLOCK, Keys, Presence, Stats, undeclare
from worker.messages import MessageError, check_cloud_fits, decode_cloud, decode_scan, encode_labels, encode_pointcloud2_labels, pack, unpack
from worker.metrics import Metrics
from worker.ordering import HOLD_S, SensorOrder

log = logging.getLogger(__name__)

#: points of the synthetic street a hasher labels before it takes scans (Hasher.warm_up)
WARM_UP_POINTS = 2_000
#: how long a hasher waits for a model the fleet has parts of before it takes scans anyway
READY_WAIT_S = 5.0


class Hasher:
    def __init__(
        self, session: zenoh.Session, keys: Keys, *, learning_session: zenoh.Session | None = None, member: int = 0, members: int = 1,
        params: dict | None = None, n_classes: int | None = None, scan_queue: int = 2, train_queue: int = 8, metrics_port: int | None = None,
        workers: int = 2, ros_labels: bool = False, metrics_host: str = "127.0.0.1", max_scan_age_s: float = 2.0,
        order_hold_s: float = HOLD_S,
    ):
        if workers < 1:
            raise ValueError(f"a hasher needs at least one worker thread, got {workers}")
        self.session, self.keys = session, keys
        self.learning_session = learning_session or session
        self.member, self.members = member, members
        self.ident = f"{member}-of-{members}"
        self.params = params or FLEET.params()  # a fresh fleet's estimator parameters
        # the classes of the class table the estimator carries (Oakland's without one)
        table = self.params.get("class_table")
        self.n_classes = n_classes or (len(table["classes"]) if table else len(OAKLAND_CLASSES))
        self.metrics = Metrics("hasher")
        self.metrics.serve(metrics_port, metrics_host)
        self.stats = Stats(self.metrics)
        self.assembler = Assembler(keys, self.stats)
        self._scans: queue.Queue = queue.Queue(maxsize=scan_queue)
        self._trains: queue.Queue = queue.Queue(maxsize=train_queue)
        self.workers = workers
        self.ros_labels = ros_labels
        self.max_scan_age_s = max_scan_age_s  # a scan waiting longer is answered "too_old" (0: never)
        # the members whose liveliness token went away: until a token is seen to go, every
        # member counts as alive, so no cloud is taken twice at start
        self._gone: set[int] = set()
        self._peers_lock = threading.Lock()
        # one release per message queued, for the worker that takes both kinds: no message waits
        # while it sleeps (a scan that another worker took, or that was dropped, only wakes it
        # for nothing); the scan-only workers wait on the scan queue itself
        self._pending = threading.Semaphore(0)
        self._handles = []
        self._code_rows = KeptRows()  # a labelled cloud's rows by code (see learn)
        # each sensor's answers in the order of its scans (worker.ordering); 0: as they are done
        self._order = SensorOrder(self._put, order_hold_s) if order_hold_s > 0 else None

    def mine(self, frame: str, seq: int) -> bool:
        """Whether this member takes the cloud: the member ``crc32(frame:seq) % n``, or, while
        that member's liveliness token is gone (killed, restarting), the next member alive
        after it, so its share of the scans goes on being labelled."""
        return self.taker(frame, seq) == self.member

    def taker(self, frame: str, seq: int) -> int | None:
        """The member that takes the cloud, as :meth:`mine` decides it (None: every member is gone)."""
        if self.members == 1:
            return self.member
        owner = zlib.crc32(f"{frame}:{seq}".encode()) % self.members
        if owner == self.member:
            return owner
        with self._peers_lock:
            gone = set(self._gone)
        if owner not in gone:
            return owner
        for step in range(1, self.members):
            taker = (owner + step) % self.members
            if taker not in gone:
                return taker
        return None

    def _on_peer(self, sample) -> None:
        """A hasher's liveliness token came or went (``alive/hasher/{i}-of-{n}``)."""
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        i, _, n = ident.partition("-of-")
        if not (i.isdigit() and n.isdigit() and int(n) == self.members and int(i) != self.member):
            return
        with self._peers_lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._gone.add(int(i))
                log.info("hasher %s is gone: this member takes its share", ident)
                if self._order is not None:  # the scans it took will not be answered
                    self._order.gone(int(i))
            elif int(i) in self._gone:
                self._gone.discard(int(i))
                log.info("hasher %s is back: its share is its own again", ident)

    # -- the bus ------------------------------------------------------------------------------
    def start(self) -> None:
        s = self.session
        started = time.monotonic()
        self._handles.append(self.assembler.subscribe(s))
        if self.members > 1:  # the others label its share until its token is up
            self.warm_up()
        if self._order is not None:  # every answer, this hasher's and the others', before the scans
            self._order.start()
            self._handles.append(s.declare_subscriber(self.keys.labels("**"), self._on_labels))
        self._handles.append(s.declare_subscriber(self.keys.scan("**"), self._on_scan))
        self._handles.append(self.learning_session.declare_subscriber(self.keys.log_entry("*"), self._on_entry))
        if self.members > 1:  # which members are alive, so a dead one's share is taken
            self._handles.append(s.liveliness().declare_subscriber(self.keys.alive("hasher", "*"), self._on_peer, history=True))
        else:  # its scans wait in the queue meanwhile
            self.warm_up()
        self._presence = Presence(s, self.keys, "hasher", self.ident, self.stats, self._status)
        log.info("hasher %s takes scans, %.2f s after its start (model version %d)", self.ident, time.monotonic() - started, self.assembler.model()[1])

    def warm_up(self, wait_s: float = READY_WAIT_S) -> bool:
        """Before it takes scans: wait (up to ``wait_s``) for the fleet's model, when the
        fleet has parts of one, and label a small synthetic street with it, so that its
        kernels are loaded (a quarter of a second) before the first scan rather than during
        it, and a hasher back from a restart does not answer ``no_model`` while the others
        could label. Whether it labelled."""
        deadline = time.monotonic() + wait_s
        while (model := self.assembler.model()[0]) is None:
            if not self.assembler.has_parts() or time.monotonic() > deadline:
                return False  # a fleet that has learned nothing yet: scans are answered no_model
            time.sleep(0.02)
        points, _ = street_scene(WARM_UP_POINTS, seed=0)
        try:
            model.decision_function(points.astype(np.float32))
        except ValueError as exc:  # a model this fleet cannot serve: the scans will say so
            log.warning("cannot label the warm-up street: %s", exc)
            return False
        return True

    def _status(self) -> dict:
        model, version = self.assembler.model()
        self._gauge(version)
        doc = {"model_version": version, "ready": model is not None, "scan_queue": self._scans.qsize(), "train_queue": self._trains.qsize()}
        if self._order is not None:  # answers held for an earlier scan's, and earlier scans given up
            doc.update(answers_held=self._order.held_total, earlier_scans_given_up=self._order.gave_up)
        return doc

    def _gauge(self, version: int) -> None:
        m = self.metrics
        m.version.labels("hasher").set(version)
        if self.assembler.updated:
            m.snapshot_age.labels("hasher").set(time.time() - self.assembler.updated)
        m.queue.labels("hasher", "scan").set(self._scans.qsize())
        m.queue.labels("hasher", "train").set(self._trains.qsize())

    def _on_scan(self, sample) -> None:
        received = time.time()
        sensor = self.keys.sensor_of(str(sample.key_expr), "scan")
        try:
            cloud = decode_scan(sample.payload.to_bytes())
        except MessageError as exc:
            self.stats.reject("scan", exc.reason)
            log.warning("dropped a scan on %s: %s", sample.key_expr, exc)
            return
        taker = self.taker(cloud.frame, cloud.seq)
        if self._order is not None:
            self._order.seen(sensor, cloud.frame, cloud.seq, taker)
        if taker != self.member:
            return
        while True:  # a full queue drops the oldest scan: the newest is the one worth labelling
            try:
                self._scans.put_nowait((sensor, cloud, received))
                break
            except queue.Full:
                try:
                    old_sensor, old, old_received = self._scans.get_nowait()
                except queue.Empty:
                    continue
                self.stats.add("scans_dropped")
                self.metrics.dropped.labels("hasher").inc()
                self._unlabelled(old_sensor, old, old_received, "dropped")
        self._pending.release()

    def _on_entry(self, sample) -> None:
        """An entry of the training log (``log/entry/{lsn}``): a labelled cloud to learn."""
        lsn = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            if not lsn.isdigit() or int(lsn) < 1:
                raise MessageError("bad_key", f"an entry on {sample.key_expr}: its lsn must be a positive integer")
            cloud = decode_cloud(sample.payload.to_bytes(), require_labels=True)
            enc = self.assembler.encoding
            check_cloud_fits(cloud, enc.n_classes if enc is not None else self.n_classes)  # the fleet's table, once it has one
        except MessageError as exc:
            self.stats.reject("train", exc.reason)
            log.warning("dropped a training cloud on %s: %s", sample.key_expr, exc)
            return
        if not self.mine(cloud.frame, cloud.seq):
            return
        self._trains.put((cloud, int(lsn)))  # blocks when the hasher lags: the publisher's BLOCK slows down
        self._pending.release()

    # -- the loop -----------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        self.start()
        try:
            self.work(stop)
        finally:
            self.close()

    def work(self, stop: threading.Event) -> None:
        """Handle messages until ``stop``: this thread takes scans and labelled clouds,
        ``workers - 1`` more threads take scans only."""
        threads = [threading.Thread(target=self._label_scans, args=(stop,), name=f"hasher-scans-{i}", daemon=True) for i in range(1, self.workers)]
        try:
            for t in threads:
                t.start()
            while not stop.is_set():
                if self._pending.acquire(timeout=0.2):
                    self._guarded(self.step)
        finally:
            stop.set()  # the other workers too, when this one ends by an error
            for t in threads:
                t.join()

    def _label_scans(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                item = self._scans.get(timeout=0.2)
            except queue.Empty:
                continue
            self._guarded(self.label, *item)

    def _guarded(self, handle, *args) -> None:
        try:
            handle(*args)
        except Exception:  # noqa: BLE001 - one bad cloud must not stop the hasher
            log.exception("a message failed; the hasher goes on")
            self.stats.reject("hasher", "internal_error")

    def step(self) -> bool:
        """Handle one message, scans first; False when there was none."""
        try:
            sensor, cloud, received = self._scans.get_nowait()
            self.label(sensor, cloud, received)
            return True
        except queue.Empty:
            pass
        try:
            cloud, lsn = self._trains.get_nowait()
        except queue.Empty:
            return False
        self.learn(cloud, lsn)
        return True

    def _unlabelled(self, sensor: str, cloud, received: float, status: str) -> None:
        """Answer a scan that is not labelled, so no client is left waiting: every label 255,
        model version 0, and why (``status``)."""
        self.answer(sensor, cloud, np.full(len(cloud.points), UNLABELLED, np.uint8), 0, (time.time() - received) * 1000.0, status)

    def label(self, sensor: str, cloud, received: float) -> None:
        if self.max_scan_age_s and time.time() - received > self.max_scan_age_s:  # its answer would come too late to use
            self.stats.add("scans_too_old")
            self._unlabelled(sensor, cloud, received, "too_old")
            return
        model, version = self.assembler.model()
        if model is None:
            self.stats.reject("scan", "no_model")
            self._unlabelled(sensor, cloud, received, "no_model")
            return
        timings = {}
        started = time.perf_counter()
        try:
            labels = argmax_rows(model.decision_function(cloud.points, timings=timings), np.uint8)
        except ValueError as exc:
            self.stats.reject("scan", "bad_cloud")
            log.warning("cannot label %s/%d: %s", cloud.frame, cloud.seq, exc)
            self._unlabelled(sensor, cloud, received, "refused")
            return
        timings["total"] = time.perf_counter() - started
        latency_ms = (time.time() - received) * 1000.0
        self.answer(sensor, cloud, labels, version, latency_ms)
        m = self.metrics
        for stage, seconds in timings.items():
            m.stage.labels("hasher", stage).observe(seconds)
        m.latency.labels("bus").observe(latency_ms / 1000.0)
        if cloud.stamp > 0:
            m.bus_lag.labels("hasher").observe(max(0.0, received - cloud.stamp))
        m.classified.labels("hasher").inc(len(labels))
        self._gauge(version)
        self.stats.add("scans_labelled")
        self.stats.add("points_labelled", len(labels))

    def answer(self, sensor: str, cloud, labels: np.ndarray, version: int, latency_ms: float, status: str = "labelled") -> None:
        """Put the labels of ``cloud.points`` on ``labels/{sensor}`` (all the points of a
        PointCloud2, 255 for those left out), and with ``ros_labels`` on ``labels/{sensor}/ros``."""
        if cloud.ros is not None:
            labels = cloud.ros.full_labels(labels)
        key = self.keys.labels(sensor)
        puts = [(key, encode_labels(cloud.frame, cloud.seq, labels, version, latency_ms, status=status))]
        if self.ros_labels:
            puts.append((f"{key}/ros", encode_pointcloud2_labels(cloud, labels)))
        if self._order is None:
            for k, payload in puts:
                self._put(k, payload)
        else:
            self._order.ready(sensor, cloud.frame, cloud.seq, puts)

    def _put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=BLOCK)

    def _on_labels(self, sample) -> None:
        """An answer on ``labels/{sensor}`` (any hasher's): the scan it answers is done."""
        key = str(sample.key_expr)
        try:
            doc = unpack(sample.payload.to_bytes())
            frame, seq = doc["frame"], doc["seq"]
        except (MessageError, KeyError, TypeError, ValueError):
            return  # an answer as a PointCloud2 (labels/{sensor}/ros), or none of this fleet's
        self._order.answered(self.keys.sensor_of(key, "labels"), str(frame), int(seq))

    def fresh_params(self, points: np.ndarray) -> dict:
        """The estimator parameters of a fresh fleet's first encoding: the hasher's, a scale
        "auto" fixed from this cloud's point spacing (:mod:`stacklsh.spacing`), as a batch fit
        fixes it from its training clouds'. ValueError for a cloud without a spacing."""
        if self.params.get("scale") != "auto":
            return self.params
        sample = SpacingSample(seed=self.params.get("random_state", 0))  # as a batch fit of these parameters draws it
        sample.add(points)
        spacing = sample.spacing()
        scale = scale_for_spacing(spacing)
        log.info("a fresh fleet's scale from this cloud's point spacing of %.3f m: %g", spacing, scale)
        return {**self.params, "scale": scale}

    def encoding(self, features: np.ndarray, params: dict | None = None) -> Encoding | None:
        """The fleet's encoding; proposes one (of ``params``, default the hasher's), from this
        cloud, when the fleet has none."""
        if self.assembler.encoding is not None:
            return self.assembler.encoding
        proposal = parts.pack_part(parts.new_encoding(params or self.params, features, self.n_classes).to_doc())
        for reply in self.learning_session.get(self.keys.model("encoding"), payload=proposal, timeout=5.0):
            if reply.ok is not None:
                self.assembler.offer(reply.ok.payload.to_bytes(), str(reply.ok.key_expr))
        return self.assembler.encoding

    def learn(self, cloud, lsn: int | None = None) -> None:
        """Turn a labelled cloud into learn messages. With its ``lsn`` (an entry of the
        training log) every message carries it, with its ``part`` of ``parts`` (the code
        messages; the context message is one part of its own), and an entry always gives at
        least one code message and one context message, empty if need be: a learner knows
        an entry is complete, and learns it once, when all its parts are in."""
        started = time.perf_counter()
        known = self.assembler.encoding
        params = None
        try:
            if known is None:
                params = self.fresh_params(cloud.points)
            base = parts.model_from_encoding(known) if known else parts.estimator_for(params)
            # in voxel order, the feature kernels write their rows in sequence (the learners
            # shuffle rows anyway, and a point's fold follows its coordinates, not its index);
            # one grid cache for the features and the context rows, as labelling has
            order, grids = base.voxel_ordered_grids(cloud.points)
            points, labels = cloud.points[order], cloud.labels[order]
            if known is not None and len(known.retired):  # a class removed since the log took the cloud: its points are geometry
                labels = np.where(np.isin(labels, known.retired), UNLABELLED, labels).astype(labels.dtype)
            F = base.compute_features(points, grids=grids)[0]
        except ValueError as exc:
            self.stats.reject("train", "bad_cloud")
            log.warning("cannot learn %s/%d: %s", cloud.frame, cloud.seq, exc)
            if lsn is not None and known is not None:
                self._send_entry(known, cloud, lsn, [], None)  # it would fail again: the entry is done, with nothing learned
            return
        enc = self.encoding(F, params)
        if enc is None:
            self.stats.reject("train", "no_encoding")
            log.warning("no context learner answered with an encoding: %s/%d not learned", cloud.frame, cloud.seq)
            return  # an entry of the log comes again
        fleet = parts.model_from_encoding(enc)
        if fleet.feature_config() != base.feature_config():  # the fleet adopted another hasher's proposal
            F = fleet.compute_features(points)[0]
            grids = None
        model, _ = self.assembler.model()
        coder = model if model is not None else fleet
        rows = coder.training_rows(points, labels, point_features=F, overwrite=True)
        train = rows.labelled
        if not train.any():
            self.stats.add("clouds_without_labels")
            if lsn is not None:
                self._send_entry(enc, cloud, lsn, [], None)
            return
        y = labels[train]
        # the rows grouped by code in one gather: each message's rows are then one slice. Into
        # a buffer kept from cloud to cloud (only this thread learns, and every message is
        # packed before the next cloud): a fresh one faults in 50 MB of pages a 100k cloud
        by_code = np.flatnonzero(train)[code_order(rows.codes[train])]
        X = self._code_rows.rows(len(by_code), rows.X.shape[1])
        gather_rows(X, rows.X, by_code)
        yc, f, c = labels[by_code], rows.folds[by_code].astype(np.uint8), rows.codes[by_code]
        cuts = np.r_[0, np.flatnonzero(np.diff(c)) + 1, len(c)]
        # views, not copies: pack() copies the rows into the message anyway
        code_rows = [(int(c[a]), X[a:b], yc[a:b], f[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        context = None
        if model is not None:
            try:
                shared = grids if grids is not None and model.lattice_unit == base.lattice_unit else None  # the same frame
                context = (model.context_rows(points, rows, grids=shared).astype(np.float32, copy=False), y)
            except (ValueError, SnapshotError) as exc:
                log.warning("no context rows for %s/%d: %s", cloud.frame, cloud.seq, exc)
        else:
            self.stats.add("clouds_without_context")
        self._send_entry(enc, cloud, lsn, code_rows, context)
        self.stats.add("clouds_learned")
        self.stats.add("points_sent", int(train.sum()))
        self.metrics.trained.labels("hasher").inc(int(train.sum()))
        self.stats.add("learn_seconds_total_ms", int((time.perf_counter() - started) * 1000))

    def _send_entry(self, enc: Encoding, cloud, lsn: int | None, code_rows: list, context) -> None:
        """Put the code messages ``(code, rows, labels, folds)`` and the context message
        ``(rows, labels)`` of a cloud (see :meth:`learn`)."""
        head = {"encoding": enc.id, "frame": cloud.frame, "seq": cloud.seq}
        if lsn is not None:
            if not code_rows:
                d = enc.n_point_features
                code_rows = [(0, np.zeros((0, d), np.float32), np.zeros(0, np.uint8), np.zeros(0, np.uint8))]
            if context is None:
                context = (np.zeros((0, len(context_row_bounds(enc)[0])), np.float32), np.zeros(0, np.uint8))
        for i, (code, X, y, folds) in enumerate(code_rows):
            msg = {**head, "rows": encode_array(X, copy=False), "labels": encode_array(y, copy=False), "folds": encode_array(folds, copy=False)}
            if lsn is not None:
                msg.update(lsn=lsn, part=i, parts=len(code_rows))
            self.learning_session.put(self.keys.learn(code), pack(msg), congestion_control=BLOCK)
        if context is not None:
            C, y = context
            msg = {**head, "rows": encode_array(C, copy=False), "labels": encode_array(y, copy=False)}
            if lsn is not None:
                msg.update(lsn=lsn, part=0, parts=1)
            self.learning_session.put(self.keys.learn_context, pack(msg), congestion_control=BLOCK)
            self.stats.add("context_rows_sent", len(y))

    def close(self) -> None:
        undeclare(self._handles)
        self._handles.clear()
        if self._order is not None:
            self._order.close()
        if hasattr(self, "_presence"):
            self._presence.close()
