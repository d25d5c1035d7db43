"""What every learner process does, whichever part of the model it learns, on the bus.

A learner learns the rows of its learn messages, entry by entry of the training log, and
publishes its part to ``{prefix}/model/...`` on a period and after a count of updates,
answers queries for it (late joiners), and writes it, with what learning goes on from, to
``--state-dir``, from which it resumes after a crash or restart. :class:`LearnerWorker` is
all of that; its two workers say what they learn: :class:`~worker.shard.CodeShardWorker`
(``--shard i/n``, the code learners of a shard) and :class:`~worker.context.ContextWorker`
(``--role context``, the final classifier, and the fleet's authority on the encoding).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from pathlib import Path

import zenoh

from stacklsh import codec, parts
from stacklsh.arrays import all_finite
from stacklsh.encoding import Encoding
from stacklsh.io import write_atomic
from stacklsh.online import CodeLearners, ContextLearner, RowsRefused
from stacklsh.snapshot import SnapshotError, load_model
from worker.bus import BLOCK, DROP, Keys, Presence, Stats, undeclare
from worker.messages import MessageError, read_array, unpack
from worker.metrics import Metrics
from worker.trainlog import LogProgress

log = logging.getLogger(__name__)

# a batch stops taking messages at this many payload bytes (about five of a b=4 fleet's
# ~6 MB messages). Larger batches cost more CPU a row, not less: the shuffled pass over a
# slot's rows then reads them from memory, not cache (docs/BENCHMARKS.md)
_MAX_BATCH_BYTES = 32 << 20

LEARN_FIELDS = {"encoding", "rows", "labels", "folds", "frame", "seq", "lsn", "part", "parts"}
CONTEXT_FIELDS = {"encoding", "rows", "labels", "frame", "seq", "lsn", "part", "parts"}
#: seconds an entry of the log waits for its missing parts before they are given up on (the
#: log puts the entry out again)
_PENDING_S = 120.0
#: seconds between two puts of a learner's progress when it has not changed (a restarted log
#: hears of every learner within this)
_PROGRESS_EVERY_S = 5.0


def decode_rows(payload: bytes, *, with_folds: bool) -> dict:
    """A learn message: ``{"encoding": id, "rows": f32 n x d, "labels": u1 n, "folds": u1 n}``."""
    doc = unpack(payload)
    allowed = LEARN_FIELDS if with_folds else CONTEXT_FIELDS
    unknown = set(doc) - allowed
    if unknown:
        raise MessageError("unknown_field", f"unknown fields {sorted(map(str, unknown))}")
    if not isinstance(doc.get("encoding"), int):
        raise MessageError("schema", "a learn message needs its encoding id")
    rows = read_array(doc.get("rows"), "rows", "f", 2)
    labels = read_array(doc.get("labels"), "labels", "u", 1)
    if len(labels) != len(rows):
        raise MessageError("shape", f"{len(labels)} labels for {len(rows)} rows")
    if not all_finite(rows):
        raise MessageError("nan", "rows hold NaN or infinite values")
    out = {"encoding": doc["encoding"], "rows": rows, "labels": labels}
    if "lsn" in doc:  # an entry of the training log: part ``part`` of its ``parts`` messages
        lsn, part, n = doc.get("lsn"), doc.get("part"), doc.get("parts")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (lsn, part, n)) or not (lsn >= 1 and 0 <= part < n <= 1 << 20):
            raise MessageError("schema", "lsn, part and parts must be integers with lsn >= 1 and 0 <= part < parts")
        out.update(lsn=lsn, part=part, parts=n)
    if with_folds:
        folds = read_array(doc.get("folds"), "folds", "u", 1)
        if len(folds) != len(rows):
            raise MessageError("shape", f"{len(folds)} folds for {len(rows)} rows")
        out["folds"] = folds
    return out


class LearnerWorker(ABC):
    """One learner process's state and loop; a subclass says what it learns and how it takes
    the fleet's encoding.

    Parameters
    ----------
    session, keys
        The bus and its keys.
    ident
        The learner's name in the training log's progress, its status and its state file.
    part_key
        Where its part is published and answered for.
    learn_key
        The learn messages it subscribes to.
    state_dir
        Where its state is written and resumed from (None: nowhere).
    bootstrap
        A model file to start from when there is no state.
    publish_period, publish_updates
        Seconds between publications while learning, and the learner updates that force one.
    queue_size
        Learn messages waiting for the loop at most (the subscriber blocks beyond).
    metrics_port, metrics_host
        Where its Prometheus metrics are served (None: not served).
    """

    #: whether its learn messages carry the rows' folds
    with_folds: bool

    def __init__(
        self, session: zenoh.Session, keys: Keys, *, ident: str, part_key: str, learn_key: str, state_dir: Path | None = None,
        bootstrap: str | None = None, publish_period: float = 1.0, publish_updates: int = 2_000_000, queue_size: int = 64,
        metrics_port: int | None = None, metrics_host: str = "127.0.0.1",
    ):
        self.session, self.keys = session, keys
        self.ident, self.part_key, self.learn_key = ident, part_key, learn_key
        self.state_path = Path(state_dir) / f"{self.ident}.part" if state_dir else None
        self.publish_period, self.publish_updates = publish_period, publish_updates
        self.metrics = Metrics("learner")
        self.metrics.serve(metrics_port, metrics_host)
        self.stats = Stats(self.metrics)
        self._lock = threading.Lock()  # guards the learner state against the queryable threads
        self._publishing = threading.Lock()  # one save and publication at a time
        self.encoding: Encoding | None = None
        self.learner: CodeLearners | ContextLearner | None = None
        self._inbox: queue.Queue = queue.Queue(maxsize=queue_size)
        self._published = b""
        self._pending_updates = 0
        self._last_publish = 0.0
        self.progress = LogProgress()  # how far into the training log this learner has learned
        self._pending: dict[int, dict] = {}  # lsn -> the parts of an entry that are in
        self._progress_saved = self.progress.to_doc()
        self._progress_put = 0.0
        self._resume(bootstrap)
        self._handles = []

    # -- what a worker learns -----------------------------------------------------------------
    @abstractmethod
    def _new_learner(self, encoding: Encoding) -> CodeLearners | ContextLearner:
        """A learner of this worker's part on ``encoding`` that has learned nothing."""

    @abstractmethod
    def _learner_of_state(self, encoding: Encoding, part: dict | None) -> CodeLearners | ContextLearner:
        """The learner of a state file's part (checked against ``encoding``)."""

    @abstractmethod
    def _learner_of_model(self, model) -> CodeLearners | ContextLearner:
        """This worker's part of a batch-trained model."""

    @abstractmethod
    def _points_learned(self) -> int:
        """The rows the learner has learned (its status's ``points_learned``)."""

    @abstractmethod
    def _code(self, name: str) -> int | str | None:
        """The code of a learn message sent to ``learn/{name}``, None for one not to learn."""

    @abstractmethod
    def _check_rows(self, learner, code, doc: dict) -> None:
        """:class:`RowsRefused` unless the rows of message ``doc`` fit ``learner``."""

    @abstractmethod
    def _learn_rows(self, docs: list[dict], codes: list) -> int:
        """Learn the checked messages of a batch (the lock held); the updates made."""

    @abstractmethod
    def _take_encoding(self, encoding: Encoding, *, asked: bool) -> None:
        """What it does with an encoding put on ``model/encoding``, or one it ``asked`` for."""

    @abstractmethod
    def _on_encoding_query(self, query) -> None:
        """Answer a query of ``model/encoding``."""

    @abstractmethod
    def _join(self) -> None:
        """What it does once its subscriptions and queryables are up, before it first publishes."""

    def _after_bootstrap(self) -> None:
        """What follows the adoption of a model put on ``model/bootstrap``."""

    # -- state --------------------------------------------------------------------------------
    def _resume(self, bootstrap: str | None) -> None:
        if self.state_path is not None and self.state_path.exists():
            try:
                self._adopt_state(read_state(self.state_path.read_bytes()))
                log.info("resumed %s from %s (version %d)", self.ident, self.state_path, self.learner.version)
                return
            except (SnapshotError, KeyError, ValueError) as exc:
                log.error("state file %s is unreadable (%s): starting afresh", self.state_path, exc)
        if bootstrap:
            self.adopt_model(load_model(bootstrap, estimator=False))

    def _adopt_state(self, doc: dict) -> None:
        encoding = parts.check_encoding(doc["encoding"])
        progress = LogProgress.from_doc(doc.get("log"))
        # the encoding only with its learner: a state whose part is bad starts afresh, its
        # encoding not half taken (one held without a learner would never build one)
        learner = self._learner_of_state(encoding, doc["part"])
        self.encoding, self.learner = encoding, learner
        self.progress = progress
        self._progress_saved = progress.to_doc()

    def adopt_model(self, model) -> None:
        """Take this learner's part of a batch-trained model (``stacklsh publish-model``);
        :class:`SnapshotError` for one a fleet cannot learn (per-point attributes, k-NN)."""
        parts.estimator_for(model.encoding().params)
        with self._lock:
            previous = self.learner.version if self.learner is not None else 0
            self.learner = self._learner_of_model(model)
            self.encoding = self.learner.encoding
            self.learner.version = previous  # the publication below counts one more
            self._pending_updates = self.publish_updates  # publish at once
        log.info("adopted a model (encoding %x)", self.encoding.id)

    def _other_encoding(self, encoding_id: int) -> Encoding | None:
        """What a learn message of another encoding than this learner's makes it do before it
        is refused: nothing here (a code shard asks, :class:`~worker.shard.CodeShardWorker`);
        the encoding to check it against if that changed."""
        return None

    def _has_learned(self) -> bool:
        return self.learner is not None and (self.learner.version > 0 or self._points_learned() > 0)

    def _adopt_encoding(self, encoding: Encoding) -> bool:
        """Learn on ``encoding`` from now on. A learner that has learned on another keeps
        what it learned: it takes ``encoding`` only if it is its own after changes of the
        class table (:meth:`~stacklsh.encoding.Encoding.changes_since`: the context learner
        made them, :meth:`_change_classes`), else the refusal is counted (a new encoding
        comes with ``stacklsh publish-model``, by ``model/bootstrap``)."""
        with self._lock:
            if self.encoding is not None and self.encoding.id == encoding.id:
                return True
            if self._has_learned():
                changes = encoding.changes_since(self.encoding)
                if changes:
                    self._change_classes(changes)
                    return True
                self.stats.reject("model", "encoding_conflict")
                log.warning("refused encoding %x: this learner has learned on %x", encoding.id, self.encoding.id)
                return False
            self.encoding = encoding
            self.learner = self._new_learner(encoding)
            return True

    def _change_classes(self, changes) -> None:
        """Make the class ``changes`` to the learner, one at a time (the lock held), and save
        and publish it at the next turn of the loop. Parts of log entries waiting for the rest
        are dropped: made on the encoding before, they come again from the log."""
        for change in changes:
            after = self.encoding.with_class_change(change)
            self.learner.change_classes(after)
            self.encoding = after
            log.info("%s: %s (encoding %x)", self.ident, change.describe(), after.id)
        self._pending.clear()
        self._pending_updates = max(self._pending_updates, self.publish_updates)  # saved and published at once
        self.stats.add("class_changes", len(changes))

    def _save(self, part_doc: dict | None, progress: dict, encoding: Encoding | None = None) -> None:
        if self.state_path is not None:
            # the part and how far into the log it has learned, in one atomic write: a restart
            # learns again exactly what the saved part lacks
            write_atomic(self.state_path, write_state(encoding or self.encoding, part_doc, progress), mode=0o600)  # the model: its owner only

    # -- the bus ------------------------------------------------------------------------------
    def start(self) -> None:
        s = self.session
        self._handles.append(s.declare_subscriber(self.learn_key, self._on_learn))
        self._handles.append(s.declare_queryable(self.keys.model("encoding"), self._on_encoding_query))
        self._handles.append(s.declare_subscriber(self.keys.model("encoding"), self._on_encoding))
        self._handles.append(s.declare_subscriber(self.keys.model("bootstrap"), self._on_bootstrap))
        self._handles.append(s.declare_queryable(self.part_key, self._on_part_query))
        self._presence = Presence(s, self.keys, "learner", self.ident, self.stats, self._status)
        self._join()
        self._publish(force=True)

    def _status(self) -> dict:
        with self._lock:
            doc = {"encoding": f"{self.encoding.id:x}" if self.encoding else None, "queue": self._inbox.qsize(),
                   "log": self.progress.to_doc() | {"saved": self._progress_saved["through"], "pending_entries": len(self._pending)}}
            if self.learner is not None:
                doc["version"] = self.learner.version
                doc["points_learned"] = self._points_learned()
        return doc

    def _ask_encoding(self) -> None:
        """The fleet's encoding, from those that answer for ``model/encoding``."""
        for reply in self.session.get(self.keys.model("encoding"), timeout=2.0):
            if reply.ok is not None:
                self._on_encoding_payload(reply.ok.payload.to_bytes(), asked=True)

    def _on_encoding(self, sample) -> None:
        self._on_encoding_payload(sample.payload.to_bytes())

    def _on_encoding_payload(self, payload: bytes, *, asked: bool = False) -> None:
        try:
            enc = parts.check_encoding(parts.unpack_part(payload))
        except SnapshotError as exc:
            self.stats.reject("model", "bad_encoding")
            log.warning("dropped an encoding: %s", exc)
            return
        self._take_encoding(enc, asked=asked)

    def _on_bootstrap(self, sample) -> None:
        from stacklsh.snapshot import model_from_bytes

        try:
            model = model_from_bytes(sample.payload.to_bytes(), estimator=False)
            self.adopt_model(model)
        except (SnapshotError, ValueError) as exc:
            self.stats.reject("bootstrap", "bad_model")
            log.warning("refused a bootstrap model: %s", exc)
            return
        self._after_bootstrap()

    def _on_part_query(self, query) -> None:
        if self._published:
            query.reply(self.part_key, self._published)

    def _on_learn(self, sample) -> None:
        code = self._code(str(sample.key_expr).rsplit("/", 1)[-1])
        if code is None:
            return
        # blocks when the learner lags: with BLOCK congestion control the hashers slow down
        self._inbox.put((code, sample.payload.to_bytes()))

    # -- the loop -----------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        self.start()
        try:
            while not stop.is_set():
                batch = self._drain(timeout=0.2)
                try:
                    if batch:
                        self._learn(batch)
                    self._publish()
                except Exception:  # noqa: BLE001 - one bad batch must not stop the learner
                    log.exception("a batch failed; the learner goes on")
                    self.stats.reject("learner", "internal_error")
                if self._last_publish:
                    self.metrics.snapshot_age.labels("learner").set(time.monotonic() - self._last_publish)
        finally:
            self._publish(force=True)
            self.close()

    def _drain(self, timeout: float, max_messages: int = 512, max_bytes: int = _MAX_BATCH_BYTES):
        """The messages waiting (after up to ``timeout`` s for the first), at most
        ``max_messages`` and, past the first, ``max_bytes`` of payload."""
        try:
            first = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return []
        batch, size = [first], len(first[1])
        while len(batch) < max_messages and size < max_bytes:
            try:
                batch.append(self._inbox.get_nowait())
            except queue.Empty:
                break
            size += len(batch[-1][1])
        return batch

    def _encoding_of_rows(self) -> Encoding | None:
        """The encoding learn messages are checked against: this learner's."""
        with self._lock:
            return self.encoding

    def _checked(self, code, payload: bytes) -> dict:
        """A learn message decoded and checked against this learner's encoding and model
        (:class:`MessageError` naming the reason, else the message's map)."""
        doc = decode_rows(payload, with_folds=self.with_folds)
        enc = self._encoding_of_rows()
        if enc is not None and doc["encoding"] != enc.id:
            enc = self._other_encoding(doc["encoding"]) or enc
        if enc is None or doc["encoding"] != enc.id:
            raise MessageError("encoding", "rows of another encoding than this learner's" if enc else "no encoding yet")
        with self._lock:
            learner = self.learner
        try:
            self._check_rows(learner, code, doc)
        except RowsRefused as exc:
            raise MessageError(exc.reason, str(exc)) from None
        return doc

    def _entry_part(self, code, doc: dict, completing: set[int]):
        """Keep one part of an entry of the log; all its ``(code, message)`` once the last is
        in, else None. A part of an entry already learned, or that the batch being made
        learns (``completing``: two hashers made it), is dropped."""
        lsn = doc["lsn"]
        if self.progress.has(lsn) or lsn in completing:
            self.stats.add("parts_already_learned")
            return None
        entry = self._pending.setdefault(lsn, {"parts": doc["parts"], "in": {}, "since": time.monotonic()})
        if entry["parts"] != doc["parts"]:  # another hasher's cut of it, with another model: start the entry again
            entry.update(parts=doc["parts"], since=time.monotonic())
            entry["in"].clear()
        entry["in"][doc["part"]] = (code, doc)
        if len(entry["in"]) < entry["parts"]:
            return None
        del self._pending[lsn]
        return [entry["in"][i] for i in range(entry["parts"])]

    def _forget_stale_entries(self) -> None:
        now = time.monotonic()
        for lsn in [k for k, e in self._pending.items() if now - e["since"] > _PENDING_S]:
            del self._pending[lsn]
            self.stats.add("entries_given_up")

    def _learn(self, batch) -> None:
        # every message is checked on its own, so one bad message never costs the others of
        # its batch, and what is refused never reaches the saved state
        docs, codes, completed = [], [], set()
        for code, payload in batch:
            try:
                doc = self._checked(code, payload)
            except MessageError as exc:
                self.stats.reject("learn", exc.reason)
                log.warning("dropped a learn message: %s", exc)
                continue
            if "lsn" not in doc:  # not of the log: learned as it comes
                docs.append(doc)
                codes.append(code)
                continue
            entry = self._entry_part(code, doc, completed)
            if entry is not None:  # the entry's last part: all of it learns in this batch
                for c, d in entry:
                    docs.append(d)
                    codes.append(c)
                completed.add(doc["lsn"])
        self._forget_stale_entries()
        if not any(len(d["labels"]) for d in docs):  # entries with no rows (clouds learned before a model): done all the same
            with self._lock:
                for lsn in completed:
                    self.progress.add(lsn)
            self.stats.add("entries_learned", len(completed))
            return
        with self._lock:
            try:
                made = self._learn_rows(docs, codes)
                self._pending_updates += made
                for lsn in completed:
                    self.progress.add(lsn)
            except ValueError as exc:  # not seen here: every message was checked on its own
                self.stats.reject("learn", "mismatch")
                log.error("dropped %d checked learn messages: %s", len(docs), exc)
                return
        self.stats.add("entries_learned", len(completed))
        rows = int(sum(len(d["labels"]) for d in docs))
        self.stats.add("messages_learned", len(docs))
        self.stats.add("rows_learned", rows)
        m = self.metrics
        m.trained.labels("learner").inc(rows)
        m.updates.labels(self.ident).inc(made)
        m.queue.labels("learner", "learn").set(self._inbox.qsize())

    def _publish(self, force: bool = False) -> None:
        """Save and publish the part when it changed and is due, or when ``force``d; then put
        how far into the log the saved state has learned (also every few seconds unchanged).
        One at a time: the loop publishes, and so does a change of the class table."""
        with self._publishing:
            self._publish_now(force)

    def _publish_now(self, force: bool) -> None:
        now = time.monotonic()
        with self._lock:
            if self.learner is None:
                return
            progress = self.progress.to_doc()
            learned = self._pending_updates > 0
            changed = learned or progress != self._progress_saved  # entries may be learned with no rows
            due = changed and (now - self._last_publish >= self.publish_period or self._pending_updates >= self.publish_updates)
            save = due or (force and (changed or not self._published))
            if save:
                if learned:
                    self.learner.version += 1
                part = self.learner.part()
                saved = None
                if part is not None:  # None: a context learner that has learned no rows yet
                    part["stamp"] = time.time()
                    saved = {**self.learner.part(with_sgd=True), "stamp": part["stamp"]}
                    self._published = parts.pack_part(part)
                self._pending_updates = 0
                self._last_publish = now
        if save:
            # the part and its progress saved before either goes out: nothing is published
            # that a restart would forget
            try:
                self._save(saved, progress)
            except OSError as exc:  # a full disk, say: what it learned stays in memory, saved at a next publication
                self.stats.reject("learner", "store")
                log.error("cannot save this learner's state (%s): its part is published once it can", exc)
                with self._lock:
                    self._pending_updates = max(self._pending_updates, 1)
                return
            self._progress_saved = progress
            if saved is not None:
                self.session.put(self.part_key, self._published, congestion_control=BLOCK)
                self.stats.add("snapshots_published")
                self.metrics.published.labels(self.ident).inc()
                self.metrics.version.labels("learner").set(saved["version"])
        elif now - self._progress_put < _PROGRESS_EVERY_S:
            return
        # DROP: a training log stopped or hung must not hold this learner's session (the router
        # would wait on it, reading nothing else of this session); a later put says the same
        self.session.put(self.keys.log_progress(self.ident), json.dumps(self._progress_saved), congestion_control=DROP)
        self._progress_put = now

    def close(self) -> None:
        undeclare(self._handles)
        self._handles.clear()
        if hasattr(self, "_presence"):
            self._presence.close()


STATE_FORMAT = "stacklsh-learner-state"


def write_state(encoding: Encoding, part: dict | None, progress: dict | None = None) -> bytes:
    """A learner's state file: its part (with the SGD iterates; None for a context learner
    that has learned no rows), the encoding it rests on, and how far into the training log
    it has learned (:class:`~worker.trainlog.LogProgress`)."""
    doc = {"format": STATE_FORMAT, "encoding": parts.pack_part(encoding.to_doc()), "part": None if part is None else parts.pack_part(part)}
    if progress is not None:
        doc["log"] = progress
    return codec.pack(doc)


def read_state(data: bytes) -> dict:
    """The encoding and part of a state file; :class:`SnapshotError` if it is not one."""
    doc = codec.unpack(data, what="learner state file")
    if doc.get("format") != STATE_FORMAT or not {"encoding", "part"} <= doc.keys():
        raise SnapshotError("not a learner state file")
    return {"encoding": parts.unpack_part(doc["encoding"]), "part": None if doc["part"] is None else parts.unpack_part(doc["part"]), "log": doc.get("log")}
