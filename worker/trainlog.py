"""The training log: every labelled cloud the fleet acknowledged, kept in SQLite until every
learner has learned it, and handed to the hashers until each has.

A sender's cloud is acknowledged only once it is committed here (SQLite in WAL mode,
``synchronous=FULL``: a committed transaction survives a SIGKILL of any process and a power
cut). Its place in the log, the *lsn*, tags every learn message the hashers make of it; a
learner learns an lsn once, when all its messages are in, and keeps with its saved state how
far into the log it has learned (:class:`LogProgress`). So a cloud is learned exactly once by
every learner, whatever process is killed when: what a learner learned but had not saved it
learns again from the log after a restart, what it saved it never learns again.

On the bus (under ``{prefix}``):

- ``log/append/{sensor}``: a query whose payload is a labelled cloud (``worker.messages``);
  the reply, once the cloud is committed, is JSON ``{"lsn", "duplicate", "accepted",
  "points"}``. A cloud of a frame and seq already in the log is not added again: the reply
  gives its lsn, ``duplicate`` true (a retried request is learned once). A refused cloud gets
  an error reply, JSON ``{"reason", "message"}``.
- ``train/{sensor}``: a plain put is appended too, unacknowledged (the sender cannot know).
- ``log/entry/{lsn}``: the log puts every entry there once committed, and again, a while
  later, for each learner that has not learned it yet (the hashers take it from there).
- ``log/progress/{learner}``: each learner puts its :class:`LogProgress` after each save.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from stacklsh.classes import OAKLAND_CLASSES
from worker.bus import BLOCK, Keys, Presence, Stats, undeclare
from worker.messages import Cloud, MessageError, check_cloud_fits, decode_cloud
from worker.metrics import Metrics

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS entries (
    lsn INTEGER PRIMARY KEY AUTOINCREMENT,
    frame TEXT NOT NULL,
    seq TEXT NOT NULL,            -- a u64 or i64: SQLite's integers are i64
    sensor TEXT NOT NULL,
    stamp REAL NOT NULL,
    appended REAL NOT NULL,
    points INTEGER NOT NULL,
    labelled INTEGER NOT NULL,
    payload BLOB,                 -- NULL once every learner has learned it
    UNIQUE (frame, seq)
);
CREATE TABLE IF NOT EXISTS fleet_table (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    doc TEXT NOT NULL              -- JSON: the class count, the retired classes and the extent of the last encoding taken
);
"""


@dataclass
class LogProgress:
    """How far into the log a learner has learned: every lsn up to ``through``, and ``done``
    above it (entries complete out of order)."""

    through: int = 0
    done: set[int] = field(default_factory=set)

    def has(self, lsn: int) -> bool:
        return lsn <= self.through or lsn in self.done

    def add(self, lsn: int) -> None:
        self.done.add(lsn)
        while self.through + 1 in self.done:
            self.through += 1
            self.done.discard(self.through)

    def to_doc(self) -> dict:
        return {"through": self.through, "done": sorted(self.done)}

    @classmethod
    def from_doc(cls, doc: dict | None) -> LogProgress:
        if not doc:
            return cls()
        through, done = doc.get("through", 0), doc.get("done", [])
        if not isinstance(through, int) or through < 0 or not isinstance(done, list) or not all(isinstance(x, int) and x > through for x in done):
            raise ValueError("log progress: through must be a non-negative int and done the ints above it")
        return cls(through, set(done))


class TrainingLog:
    """The entries, in one SQLite file (thread-safe)."""

    def __init__(self, path, *, synchronous: str = "FULL"):
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(f"PRAGMA synchronous={synchronous}")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def append(self, sensor: str, cloud: Cloud, payload: bytes) -> tuple[int, bool]:
        """``(lsn, duplicate)``: the entry of ``cloud`` (committed when this returns); a cloud
        of a frame and seq already logged keeps its entry."""
        labelled = int((cloud.labels != 255).sum()) if cloud.labels is not None else 0
        with self._lock:
            row = self._db.execute("SELECT lsn FROM entries WHERE frame = ? AND seq = ?", (cloud.frame, str(cloud.seq))).fetchone()
            if row is not None:
                return int(row[0]), True
            cur = self._db.execute(
                "INSERT INTO entries (frame, seq, sensor, stamp, appended, points, labelled, payload) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (cloud.frame, str(cloud.seq), sensor, float(cloud.stamp), time.time(), len(cloud.points), labelled, payload),
            )
            return int(cur.lastrowid), False

    def payload(self, lsn: int) -> bytes | None:
        with self._lock:
            row = self._db.execute("SELECT payload FROM entries WHERE lsn = ?", (lsn,)).fetchone()
        return None if row is None or row[0] is None else bytes(row[0])

    def head(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COALESCE(MAX(lsn), 0) FROM entries").fetchone()[0])

    def entries_after(self, lsn: int, limit: int) -> list[tuple[int, int, float]]:
        """``(lsn, labelled, appended)`` of the entries after ``lsn``, oldest first."""
        with self._lock:
            rows = self._db.execute("SELECT lsn, labelled, appended FROM entries WHERE lsn > ? ORDER BY lsn LIMIT ?", (lsn, limit)).fetchall()
        return [(int(a), int(b), float(c)) for a, b, c in rows]

    def labelled(self, after: int = 0, upto: int | None = None) -> int:
        """Labelled points of the entries with ``after < lsn <= upto``."""
        with self._lock:
            row = self._db.execute("SELECT COALESCE(SUM(labelled), 0) FROM entries WHERE lsn > ? AND lsn <= ?", (after, upto if upto is not None else 2**62)).fetchone()
        return int(row[0])

    def labelled_of(self, lsns) -> int:
        lsns = list(lsns)
        if not lsns:
            return 0
        with self._lock:
            total = 0
            for i in range(0, len(lsns), 500):
                chunk = lsns[i : i + 500]
                total += int(self._db.execute(f"SELECT COALESCE(SUM(labelled), 0) FROM entries WHERE lsn IN ({','.join('?' * len(chunk))})", chunk).fetchone()[0])
        return total

    def save_table(self, doc: dict) -> None:
        """Keep what the log checks clouds against (JSON-able ``doc``), committed: a log
        restarted while no learner answers still knows the table it last took."""
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO fleet_table (id, doc) VALUES (1, ?)", (json.dumps(doc),))

    def saved_table(self) -> dict | None:
        """What :meth:`save_table` kept last (None: nothing yet, or not a map)."""
        with self._lock:
            row = self._db.execute("SELECT doc FROM fleet_table WHERE id = 1").fetchone()
        try:
            doc = json.loads(row[0]) if row is not None else None
        except ValueError:
            return None
        return doc if isinstance(doc, dict) else None

    def forget_payloads(self, through: int) -> int:
        """Drop the clouds of the entries up to ``through`` (every learner has learned them),
        keeping what they were; returns how many."""
        with self._lock:
            cur = self._db.execute("UPDATE entries SET payload = NULL WHERE lsn <= ? AND payload IS NOT NULL", (through,))
            return cur.rowcount


def learner_idents(shards: int) -> list[str]:
    """The learners of a fleet of ``shards`` code shards: each shard and the context learner."""
    return [f"shard-{i}-of-{shards}" for i in range(shards)] + ["context"]


class LogWorker:
    """The log on the bus: appends, hands entries to the hashers until every learner of
    ``learners`` has learned them, and reports how far behind each learner is."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, store: TrainingLog, *, learners: list[str], n_classes: int | None = None,
        redeliver_s: float = 5.0, redeliver_batch: int = 32, metrics_port: int | None = None, metrics_host: str = "127.0.0.1",
        max_extent: float | None = None,
    ):
        self.session, self.keys, self.store = session, keys, store
        self.learners = list(learners)
        self.n_classes = n_classes or len(OAKLAND_CLASSES)
        self.retired = np.zeros(0, np.int64)  # classes removed from the fleet's table
        self.max_extent = max_extent
        self.redeliver_s, self.redeliver_batch = redeliver_s, redeliver_batch
        self.metrics = Metrics("trainlog")
        self.metrics.serve(metrics_port, metrics_host)
        self.stats = Stats(self.metrics)
        self._lock = threading.Lock()
        self.progress: dict[str, LogProgress] = {}
        self._sent: dict[int, float] = {}  # lsn -> when it was last put on log/entry
        self._handles = []

    # -- the bus ------------------------------------------------------------------------------
    def start(self) -> None:
        s = self.session
        self._handles.append(s.declare_queryable(self.keys.log_append("*"), self._on_append_query))
        self._handles.append(s.declare_subscriber(self.keys.train("**"), self._on_train_put))
        self._handles.append(s.declare_subscriber(self.keys.log_progress("*"), self._on_progress))
        self._handles.append(s.declare_subscriber(self.keys.model("encoding"), self._on_encoding))
        self._presence = Presence(s, self.keys, "trainlog", "log", self.stats, self.lag)
        # the table this log took last (its learners may all be restarting with it, none to
        # answer below: a class added before they and the log were killed is the fleet's still)
        saved = self.store.saved_table()
        if saved is not None:
            self._take_table(saved)
        # the fleet's table now (its classes may have changed while this log was down): the
        # newest answer, a shard that lags may answer the one before the last change
        answers = [reply.ok.payload.to_bytes() for reply in s.get(self.keys.model("encoding"), timeout=2.0) if reply.ok is not None]
        if answers:
            self._take_encoding(max(answers, key=_class_changes_of))

    def _on_encoding(self, sample) -> None:
        self._take_encoding(sample.payload.to_bytes())

    def _take_encoding(self, payload: bytes) -> None:
        from stacklsh import parts
        from stacklsh.snapshot import SnapshotError

        try:
            enc = parts.check_encoding(parts.unpack_part(payload))
            table = {"n_classes": int(enc.n_classes), "retired": [int(c) for c in enc.retired], "max_extent": float(parts.estimator_for(enc.params).max_extent)}
        except SnapshotError as exc:
            self.stats.reject("model", "bad_encoding")
            log.warning("dropped an encoding: %s", exc)
            return
        self._take_table(table)
        self.store.save_table(table)

    def _take_table(self, table: dict) -> None:
        try:
            n_classes, retired, max_extent = int(table["n_classes"]), np.asarray(table["retired"], np.int64).reshape(-1), float(table["max_extent"])
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("the saved table is not one: %s", exc)
            return
        self.n_classes, self.retired, self.max_extent = n_classes, retired, max_extent

    def _take(self, sensor: str, payload: bytes) -> dict:
        """Check and append one labelled cloud; the answer's JSON (MessageError when refused)."""
        cloud = decode_cloud(payload, require_labels=True)
        check_cloud_fits(cloud, self.n_classes, self.max_extent, retired=self.retired)
        lsn, duplicate = self.store.append(sensor, cloud, payload)
        labelled = int((cloud.labels != 255).sum())
        if not duplicate:
            self.stats.add("entries_appended")
            self.stats.add("points_acknowledged", labelled)
            self.metrics.acknowledged.inc(labelled)
            self._send(lsn, payload)
        else:
            self.stats.add("duplicates")
        return {"lsn": lsn, "duplicate": duplicate, "accepted": labelled, "points": len(cloud.points)}

    def _on_append_query(self, query) -> None:
        sensor = str(query.key_expr).rsplit("/", 1)[-1]
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            answer = self._take(sensor, payload)
        except MessageError as exc:
            self.stats.reject("log", exc.reason)
            query.reply_err(json.dumps({"reason": exc.reason, "message": str(exc)}))
            return
        except sqlite3.Error as exc:  # a full disk, say: not acknowledged, and said so
            log.error("cannot append to the training log: %s", exc)
            self.stats.reject("log", "store")
            query.reply_err(json.dumps({"reason": "store", "message": f"the training log cannot take it: {exc}"}))
            return
        query.reply(query.key_expr, json.dumps(answer))

    def _on_train_put(self, sample) -> None:
        sensor = self.keys.sensor_of(str(sample.key_expr), "train")
        try:
            self._take(sensor, sample.payload.to_bytes())
        except MessageError as exc:
            self.stats.reject("train", exc.reason)
            log.warning("dropped a training cloud on %s: %s", sample.key_expr, exc)

    def _on_progress(self, sample) -> None:
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            doc = json.loads(sample.payload.to_bytes())
            progress = LogProgress.from_doc(doc)
        except (ValueError, TypeError) as exc:
            self.stats.reject("progress", "schema")
            log.warning("dropped the progress of %s: %s", ident, exc)
            return
        if ident not in self.learners:
            self.stats.reject("progress", "unknown_learner")
            return
        head = self.store.head()
        if progress.through > head or any(lsn > head for lsn in progress.done):
            # a learner cannot have learned what the log does not hold (an entry forged on an
            # open bus): believing it would let the log forget entries no one learned, so only
            # the part up to the head counts
            self.stats.reject("progress", "beyond_log")
            log.warning("the progress of %s goes past the log's head %d: counted up to it", ident, head)
            progress = LogProgress(min(progress.through, head), {lsn for lsn in progress.done if lsn <= head})
        with self._lock:
            self.progress[ident] = progress

    def _send(self, lsn: int, payload: bytes) -> None:
        self._sent[lsn] = time.monotonic()
        self.session.put(self.keys.log_entry(lsn), payload, congestion_control=BLOCK)

    # -- redelivery and lag --------------------------------------------------------------------
    def _learned_by_all(self, lsn: int) -> bool:
        return all(ident in self.progress and self.progress[ident].has(lsn) for ident in self.learners)

    def tick(self) -> int:
        """Put again the entries some learner still lacks, a while after they last went out;
        returns how many."""
        with self._lock:
            known = len(self.progress) == len(self.learners)
            floor = min((self.progress[i].through for i in self.learners if i in self.progress), default=0) if known else 0
        now = time.monotonic()
        sent = 0
        for lsn, _, _ in self.store.entries_after(floor, self.redeliver_batch * 8):
            if sent >= self.redeliver_batch:
                break
            with self._lock:
                done = self._learned_by_all(lsn)
            if done or now - self._sent.get(lsn, -1e9) < self.redeliver_s:
                continue
            payload = self.store.payload(lsn)
            if payload is None:
                continue
            self._send(lsn, payload)
            self.stats.add("entries_redelivered")
            sent += 1
        if known and floor:
            self.store.forget_payloads(floor)
        for lsn in [k for k in list(self._sent) if k <= floor]:  # a copy: appends add to it from Zenoh's threads
            self._sent.pop(lsn, None)
        self.lag()  # the gauges
        return sent

    def lag(self) -> dict:
        """What ``GET /v1/model`` shows of the log: points acknowledged, learned by the whole
        fleet, and each learner's lag in points and seconds."""
        head = self.store.head()
        acknowledged = self.store.labelled()
        now = time.time()
        with self._lock:
            progress = {i: LogProgress(p.through, set(p.done)) for i, p in self.progress.items()}
        learners = {}
        for ident in self.learners:
            p = progress.get(ident, LogProgress())
            behind = self.store.labelled(after=p.through) - self.store.labelled_of(p.done)
            # the oldest entry it lacks: among the first len(done) + 1 after its ``through``
            appended = next((t for lsn, _, t in self.store.entries_after(p.through, len(p.done) + 1) if lsn not in p.done), None)
            seconds = 0.0 if appended is None else max(0.0, now - appended)
            learners[ident] = {"through": p.through, "points_behind": behind, "seconds_behind": seconds, "reported": ident in progress}
            self.metrics.lag_points.labels(ident).set(behind)
            self.metrics.lag_seconds.labels(ident).set(seconds)
        floor = min(v["through"] for v in learners.values()) if learners else 0
        learned = self.store.labelled(upto=floor) + sum(
            n for lsn, n, _ in self.store.entries_after(floor, 10_000) if all(progress.get(i, LogProgress()).has(lsn) for i in self.learners))
        return {"head": head, "points_acknowledged": acknowledged, "points_learned": learned, "learners": learners}

    def run(self, stop: threading.Event, tick_s: float = 0.5) -> None:
        self.start()
        try:
            self.serve(stop, tick_s)
        finally:
            self.close()

    def serve(self, stop: threading.Event, tick_s: float = 0.5) -> None:
        """Redeliver and report every ``tick_s`` until ``stop`` (after :meth:`start`)."""
        while not stop.wait(tick_s):
            try:
                self.tick()
            except Exception:  # noqa: BLE001 - the log goes on; what it holds is committed
                log.exception("a redelivery pass failed")

    def close(self) -> None:
        undeclare(self._handles)
        self._handles.clear()
        if hasattr(self, "_presence"):
            self._presence.close()


class NotAcknowledged(Exception):
    """A cloud the training log did not take: ``reason`` says why (``no_log``: none answered
    in time, the cloud may or may not be in it; a retry with the same frame and seq is safe)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _class_changes_of(payload: bytes) -> int:
    """How many class changes an encoding put or answer went through (-1: not an encoding)."""
    from stacklsh import parts

    try:
        return len(parts.unpack_part(payload).get("class_changes", []))
    except Exception:  # noqa: BLE001 - whatever it is, _take_encoding says why it is refused
        return -1


def append(session: zenoh.Session, keys: Keys, sensor: str, payload: bytes, timeout: float = 10.0) -> dict:
    """Send a labelled cloud to the training log and wait for its acknowledgement: the log's
    answer (``lsn``, ``duplicate``, ``accepted``, ``points``) once it is committed, else
    :class:`NotAcknowledged`."""
    for reply in session.get(keys.log_append(sensor), payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        try:
            err = json.loads(reply.err.payload.to_bytes())
        except ValueError:  # not the log's refusal but Zenoh's ("Timeout": a log that holds its queryable but does not answer)
            break
        if isinstance(err, dict):
            raise NotAcknowledged(err.get("reason", "refused"), err.get("message", "the training log refused the cloud"))
        break
    raise NotAcknowledged("no_log", f"no training log answered within {timeout:g} s: the cloud is not acknowledged (retrying it is safe)")
