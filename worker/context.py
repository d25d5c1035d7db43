"""The context learner: the final classifier, and the fleet's encoding, on the bus
(``stacklsh learner --role context``).

It learns the context rows of ``{prefix}/learn/context`` with
:class:`stacklsh.online.ContextLearner` and publishes its part to ``{prefix}/model/context``.
It is the fleet's authority on the encoding: the first hasher to see a labelled cloud
proposes one, by a query of ``{prefix}/model/encoding`` with the proposal as payload; the
context learner adopts the first, answers every later proposal with the one adopted and puts
it on ``model/encoding``. Started without one, it first asks the shards for the encoding
they have learned on.
"""

from __future__ import annotations

import logging

import numpy as np
import zenoh

from stacklsh import parts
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

    def _join(self) -> None:
        if self.encoding is not None:
            self._put_encoding()

    def _after_bootstrap(self) -> None:
        self._put_encoding()

    def _take_encoding(self, encoding: Encoding, *, asked: bool) -> None:
        if not asked:
            return  # the context learner is where encodings come from (its own puts come back)
        if self._adopt_encoding(encoding):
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
