"""The context learner: the final classifier, and the fleet's encoding, on the bus
(``stacklsh learner --role context``).

It learns the context rows of ``{prefix}/learn/context`` with
:class:`stacklsh.online.ContextLearner` and publishes its part to ``{prefix}/model/context``.
It is the fleet's authority on the encoding: the first hasher to see a labelled cloud
proposes one, by a query of ``{prefix}/model/encoding`` with the proposal as payload; the
context learner adopts the first, answers every later proposal with the one adopted and puts
it on ``model/encoding``. Started without one, it first asks the shards for the encoding
they have learned on.

It also keeps the class table: ``{prefix}/classes/change`` answers a query without payload
with the table, and makes the class change of one with a payload (``{"change": {...},
"encoding": id}``, :func:`worker.client.change_classes`): the encoding after it
(:meth:`~stacklsh.encoding.Encoding.with_class_change`), its own learner changed with it,
saved to its state file before the answer and put on ``model/encoding``, where the shards
take it (:meth:`~worker.learner.LearnerWorker._adopt_encoding`) and hashers, the training
log and the gateway follow.
"""

from __future__ import annotations

import copy
import json
import logging

import numpy as np
import zenoh

from stacklsh import parts
from stacklsh.classes import ClassChange
from stacklsh.encoding import Encoding
from stacklsh.online import ContextLearner
from stacklsh.snapshot import SnapshotError
from worker.bus import BLOCK, Keys
from worker.learner import LearnerWorker

log = logging.getLogger(__name__)


class ContextWorker(LearnerWorker):
    """The context learner; the parameters are those of :class:`~worker.learner.LearnerWorker`
    but its names and keys."""

    with_folds = False

    def __init__(self, session: zenoh.Session, keys: Keys, **options):
        super().__init__(session, keys, ident="context", part_key=keys.model("context"), learn_key=keys.learn_context, **options)

    def _new_learner(self, encoding: Encoding) -> ContextLearner:
        return ContextLearner(encoding)

    def _learner_of_state(self, encoding: Encoding, part: dict | None) -> ContextLearner:
        if part is not None and part.get("part") == "context":
            return parts.context_learner(encoding, part)
        return ContextLearner(encoding)  # saved before it learned any rows

    def _learner_of_model(self, model) -> ContextLearner:
        return model.context_learner()

    def _points_learned(self) -> int:
        return self.learner.rows_learned

    def start(self) -> None:
        if self.encoding is None:
            self._ask_encoding()  # before it answers proposals: the shards' encoding wins
        super().start()
        self._handles.append(self.session.declare_queryable(self.keys.classes(), self._on_classes_query))

    # -- the class table ----------------------------------------------------------------------
    def _table_answer(self, enc: Encoding) -> dict:
        return {"encoding": f"{enc.id:x}", "class_table": enc.class_table().to_doc(), "class_changes": list(enc.class_changes)}

    def _on_classes_query(self, query) -> None:
        """The class table, or a class change made: see the module notes. A refusal is an
        error reply ``{"reason", "message"}``: ``bad_change`` (malformed, or a change the
        table cannot take), ``no_model`` (no encoding yet), ``conflict`` (the table changed
        since the sender read it), ``store`` (the state could not be saved: nothing changed)."""
        def refuse(reason: str, message: str) -> None:
            self.stats.reject("classes", reason)
            query.reply_err(json.dumps({"reason": reason, "message": message}))

        payload = query.payload.to_bytes() if query.payload is not None else b""
        with self._lock:
            enc = self.encoding
        if not payload:
            if enc is None:
                return refuse("no_model", "the fleet has no model yet: its class table is the one it was started with")
            try:
                return query.reply(self.keys.classes(), json.dumps(self._table_answer(enc)))
            except SnapshotError as exc:
                return refuse("no_model", str(exc))
        try:
            request = json.loads(payload)
            if not isinstance(request, dict) or set(request) - {"change", "encoding"}:
                raise ValueError('a class change request is {"change": {...}, "encoding": id (optional)}')
            change = ClassChange.from_doc(request.get("change"))
        except ValueError as exc:
            return refuse("bad_change", str(exc))
        with self._publishing:  # the loop's publications wait: the change is saved first
            with self._lock:
                enc = self.encoding
                if enc is None:
                    return refuse("no_model", "the fleet has no model yet: start it with the class table it needs (--classes)")
                if request.get("encoding") not in (None, f"{enc.id:x}"):
                    return refuse("conflict", f"the class table changed since (encoding {enc.id:x}): read it again")
                try:
                    after = enc.with_class_change(change)
                except (ValueError, SnapshotError) as exc:
                    return refuse("bad_change", str(exc))
                learner = copy.deepcopy(self.learner)  # changed apart, taken only once saved
                learner.change_classes(after)
                progress = self.progress.to_doc()
                part = learner.part(with_sgd=True)
            try:
                self._save(part, progress, after)
            except OSError as exc:
                return refuse("store", f"the context learner cannot save its state ({exc}): the table is unchanged")
            with self._lock:
                self.encoding, self.learner = after, learner
                self._progress_saved = progress
                self._pending.clear()  # context rows of the narrower table: the log sends them again
                self._pending_updates = max(self._pending_updates, self.publish_updates)
        self.stats.add("class_changes")
        log.info("%s (encoding %x)", change.describe(), after.id)
        self._put_encoding()
        query.reply(self.keys.classes(), json.dumps({**self._table_answer(after), "made": change.describe()}))

    def _join(self) -> None:
        if self.encoding is not None:
            self._put_encoding()

    def _after_bootstrap(self) -> None:
        self._put_encoding()

    def _take_encoding(self, encoding: Encoding, *, asked: bool) -> None:
        if not asked:
            return  # the context learner is where encodings come from (its own puts come back)
        if self._adopt_encoding(encoding):  # the shards' one, or theirs after class changes it lost
            log.info("took the fleet's encoding %x from its shards", encoding.id)

    def _on_encoding_query(self, query) -> None:
        """The authority: adopt the first proposal, answer every query with the adopted one."""
        proposal = query.payload.to_bytes() if query.payload is not None else b""
        adopted = False
        if proposal:
            try:
                enc = parts.check_encoding(parts.unpack_part(proposal))
                with self._lock:
                    if self.encoding is None:
                        self.encoding = enc
                        self.learner = self._new_learner(enc)
                        adopted = True
            except SnapshotError as exc:
                self.stats.reject("model", "bad_encoding")
                log.warning("refused an encoding proposal: %s", exc)
        with self._lock:
            enc = self.encoding
        if enc is not None:
            query.reply(self.keys.model("encoding"), parts.pack_part(enc.to_doc()))
        if adopted:
            log.info("adopted encoding %x for the fleet", enc.id)
            self._put_encoding()

    def _put_encoding(self) -> None:
        self.session.put(self.keys.model("encoding"), parts.pack_part(self.encoding.to_doc()), congestion_control=BLOCK)

    def _code(self, name: str) -> str:
        return name

    def _check_rows(self, learner: ContextLearner, code: str, doc: dict) -> None:
        learner.check(doc["rows"], doc["labels"])

    def _learn_rows(self, docs: list[dict], codes: list[str]) -> int:
        X = np.concatenate([d["rows"] for d in docs]).astype(np.float32, copy=False)
        y = np.concatenate([d["labels"] for d in docs])
        self.learner.learn(X, y, overwrite=True, checked=True)  # X is this batch's own copy
        return len(y)
