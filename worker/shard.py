"""A code shard: the code learners of shard i of n, on the bus (``stacklsh learner --shard i/n``).

The shard owns the codes with ``code % n == i`` (shard 0 also the global learner) and learns
the rows of ``{prefix}/learn/{code}`` with :class:`stacklsh.online.CodeLearners`, the online
method of ``partial_fit`` too; it publishes its part to ``{prefix}/model/shard/{i}``. It takes
the fleet's encoding from the context learner and, once it has learned on one, answers for
it too: a context learner that lost its state takes the encoding back from the shards.
"""

from __future__ import annotations

import numpy as np
import zenoh

from stacklsh import parts
from stacklsh.arrays import KeptRows
from stacklsh.encoding import Encoding
from stacklsh.online import CodeLearners
from worker.bus import Keys
from worker.learner import LearnerWorker

_MAX_KEPT_ROW_BYTES = 512 << 20  # the batch buffer kept between batches, at most


class CodeShardWorker(LearnerWorker):
    """The code learners of shard ``shard`` of ``shards``; the other parameters are those of
    :class:`~worker.learner.LearnerWorker` but its names and keys."""

    with_folds = True

    def __init__(self, session: zenoh.Session, keys: Keys, *, shard: int = 0, shards: int = 1, **options):
        self.shard, self.shards = shard, shards
        self._rows = KeptRows()  # the batch's rows, kept between batches (see _stack_rows)
        self._asked_about: set[int] = set()  # encodings of learn messages it asked the fleet for
        super().__init__(session, keys, ident=f"shard-{shard}-of-{shards}", part_key=keys.model(f"shard/{shard}"),
                         learn_key=keys.learn("*"), **options)

    def _new_learner(self, encoding: Encoding) -> CodeLearners:
        return CodeLearners(encoding, self.shard, self.shards)

    def _learner_of_state(self, encoding: Encoding, part: dict | None) -> CodeLearners:
        return parts.shard_learners(encoding, part)

    def _learner_of_model(self, model) -> CodeLearners:
        return model.code_learners(self.shard, self.shards)

    def _points_learned(self) -> int:
        return self.learner.points_learned

    def _join(self) -> None:
        # also with a state: the class table may have changed while this shard was down
        self._ask_encoding()

    def _take_encoding(self, encoding: Encoding, *, asked: bool) -> None:
        self._adopt_encoding(encoding)

    def _on_encoding_query(self, query) -> None:
        """The encoding this shard has learned on, if it has."""
        with self._lock:
            enc = self.encoding if self._has_learned() else None
        if enc is not None:
            query.reply(self.keys.model("encoding"), parts.pack_part(enc.to_doc()))

    def _code(self, name: str) -> int | None:
        if name == "context":  # the context learner's rows (learn/* holds them too)
            return None
        if not name.isdigit():
            self.stats.reject("learn", "bad_key")
            return None
        return int(name)

    def _encoding_of_rows(self) -> Encoding | None:
        enc = super()._encoding_of_rows()
        if enc is None:  # rows before the encoding reached this shard: ask for it
            self._ask_encoding()
            enc = super()._encoding_of_rows()
        return enc

    def _other_encoding(self, encoding_id: int) -> Encoding | None:
        # rows of an encoding not seen: the class table may have changed while its put was on
        # the way (or this shard was down): asked once per encoding
        if encoding_id in self._asked_about:
            return None
        self._asked_about.add(encoding_id)
        self._ask_encoding()
        return super()._encoding_of_rows()

    def _check_rows(self, learner: CodeLearners, code: int, doc: dict) -> None:
        learner.check(code, doc["rows"], doc["labels"], doc["folds"])

    def _learn_rows(self, docs: list[dict], codes: list[int]) -> int:
        all_codes = np.concatenate([np.full(len(d["labels"]), c, np.int64) for d, c in zip(docs, codes, strict=True)])
        X = self._stack_rows([d["rows"] for d in docs])
        y = np.concatenate([d["labels"] for d in docs])
        folds = np.concatenate([d["folds"] for d in docs])
        return self.learner.learn(all_codes, X, y, folds, checked=True)  # each message was checked in _checked

    def _stack_rows(self, blocks: list) -> np.ndarray:
        """The rows of a batch in one float32 array, in a buffer that outlives the batch: a
        fresh array of ~100 MB a batch faults its pages in anew, a stall of a tenth of a second or more."""
        n, d = sum(len(b) for b in blocks), blocks[0].shape[1]
        if any(b.shape[1] != d for b in blocks):
            raise ValueError("the rows of a batch differ in width")
        if n * d * 4 > _MAX_KEPT_ROW_BYTES:  # a rare huge batch gets an array of its own
            return np.concatenate(blocks).astype(np.float32, copy=False)
        X = self._rows.rows(n, d)
        np.concatenate(blocks, out=X, casting="same_kind")
        return X
