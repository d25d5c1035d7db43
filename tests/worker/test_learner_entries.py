"""A learner learns an entry of the training log once, when all its parts are in, in process
(no bus: the messages are handed to its batch loop as the subscriber would)."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh.codec import encode_array, pack
from worker.bus import Keys
from worker.shard import CodeShardWorker


@pytest.fixture(scope="module")
def entry(street_rows):
    """An encoding and the code messages a hasher makes of one labelled cloud (lsn 7)."""
    enc, labels, rows = street_rows
    t = rows.labelled
    X, y, f, c = rows.X[t], labels[t], rows.folds[t].astype(np.uint8), rows.codes[t]
    codes = np.unique(c)
    messages = []
    for i, code in enumerate(codes):
        m = c == code
        doc = {"encoding": enc.id, "frame": "f", "seq": 1, "rows": encode_array(X[m]), "labels": encode_array(y[m]),
               "folds": encode_array(f[m]), "lsn": 7, "part": i, "parts": len(codes)}
        messages.append((int(code), pack(doc)))
    return enc, messages, int(t.sum())


def learner(enc) -> CodeShardWorker:
    got = CodeShardWorker(None, Keys("unit"), shard=0, shards=1)
    assert got._adopt_encoding(enc)
    return got


def test_an_entry_learns_once_all_its_parts_are_in(entry):
    enc, messages, n = entry
    a = learner(enc)
    a._learn(messages[:-1])
    assert a.learner.points_learned == 0 and not a.progress.has(7)  # a part is missing: nothing learned yet
    a._learn(messages[-1:])
    assert a.learner.points_learned == n and a.progress.has(7)
    a._learn(messages)  # the log sent it again
    assert a.learner.points_learned == n


def test_two_copies_of_an_entry_in_one_batch_learn_once(entry):
    enc, messages, n = entry
    b = learner(enc)
    b._learn(messages + messages)  # two hashers made it (one thought the other gone)
    assert b.learner.points_learned == n and b.progress.through == 0 and b.progress.done == {7}
