"""A code shard (worker.shard) in process: its keys, its encoding, its rows and its state, no bus."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from stacklsh import parts
from stacklsh.codec import encode_array, pack
from stacklsh.snapshot import load_model
from worker.bus import Keys
from worker.shard import CodeShardWorker

KEYS = Keys("unit")


def sample(key: str, data: bytes):
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: data))


def query():
    """A query with no payload; its replies in ``replies``."""
    replies = []
    return SimpleNamespace(payload=None, replies=replies, reply=lambda key, payload: replies.append((key, payload)))


@pytest.fixture(scope="module")
def messages(street_rows):
    """An encoding and the code messages of a small cloud (not of the log), for shard 0 of 1."""
    enc, labels, rows = street_rows
    t = rows.labelled
    X, y, f, c = rows.X[t], labels[t], rows.folds[t].astype(np.uint8), rows.codes[t]
    got = []
    for code in np.unique(c):
        m = c == code
        doc = {"encoding": enc.id, "frame": "f", "seq": 1, "rows": encode_array(X[m]), "labels": encode_array(y[m]), "folds": encode_array(f[m])}
        got.append((int(code), pack(doc)))
    return enc, got, int(t.sum())


def test_a_shard_takes_the_codes_of_learn_keys_and_skips_the_context_rows():
    shard = CodeShardWorker(None, KEYS, shard=1, shards=2)
    assert (shard.ident, shard.part_key, shard.learn_key) == ("shard-1-of-2", "unit/model/shard/1", "unit/learn/*")
    shard._on_learn(sample(KEYS.learn(7), b"seven"))
    shard._on_learn(sample(KEYS.learn_context, b"context rows"))  # learn/* holds them too: not this shard's
    shard._on_learn(sample(KEYS.learn("x7"), b"bad"))
    assert shard._drain(timeout=0.1) == [(7, b"seven")]
    assert shard.stats.rejected == {"learn:bad_key": 1}


def test_a_shard_answers_for_its_encoding_once_it_has_learned_on_it(messages):
    enc, batch, n = messages
    shard = CodeShardWorker(None, KEYS)
    assert shard._adopt_encoding(enc)
    before = query()
    shard._on_encoding_query(before)
    assert before.replies == []  # an encoding it has not learned on is not the fleet's yet
    shard._learn(batch)
    assert shard.learner.points_learned == n and shard._status()["points_learned"] == n
    after = query()
    shard._on_encoding_query(after)
    [(key, payload)] = after.replies
    assert key == KEYS.model("encoding") and parts.check_encoding(parts.unpack_part(payload)) == enc


def test_rows_that_come_before_the_encoding_ask_the_fleet_for_it(messages, session):
    enc, batch, n = messages
    session.replies.append(parts.pack_part(enc.to_doc()))
    shard = CodeShardWorker(session, KEYS)
    shard._learn(batch)
    assert shard.encoding == enc and shard.learner.points_learned == n


def test_rows_with_no_encoding_anywhere_are_refused(messages, session):
    _, batch, _ = messages
    shard = CodeShardWorker(session, KEYS)
    shard._learn(batch[:1])
    assert shard.learner is None and shard.stats.rejected == {"learn:encoding": 1}


def test_a_batch_of_rows_is_stacked_into_one_kept_buffer():
    rows = np.random.default_rng(11).normal(size=(40, 6)).astype(np.float32)
    shard = CodeShardWorker(None, KEYS)
    first = shard._stack_rows([rows[:10], rows[10:]])
    assert first.dtype == np.float32 and np.array_equal(first, rows)
    second = shard._stack_rows([rows[:5].astype(np.float16)])  # narrower floats are widened
    assert np.shares_memory(first, second)  # the same buffer: no fresh pages each batch
    np.testing.assert_allclose(second, rows[:5], atol=1e-2)
    with pytest.raises(ValueError, match="differ in width"):
        shard._stack_rows([rows, rows[:, :3]])


def test_a_shard_saves_before_it_publishes_and_resumes_from_what_it_saved(messages, session, tmp_path):
    enc, batch, n = messages
    shard = CodeShardWorker(session, KEYS, state_dir=tmp_path)
    shard._adopt_encoding(enc)
    shard._learn(batch)
    shard._publish(force=True)
    assert [key for key, _ in session.puts] == [KEYS.model("shard/0"), KEYS.log_progress("shard-0-of-1")]
    assert parts.unpack_part(session.puts[0][1])["version"] == 1
    again = CodeShardWorker(None, KEYS, state_dir=tmp_path)
    assert again.encoding == enc and again.learner.version == 1 and again.learner.points_learned == n
    assert np.array_equal(again.learner.table.coef_, shard.learner.table.coef_)
    assert np.array_equal(again.learner.table.sgd_coef_, shard.learner.table.sgd_coef_)


def test_a_shard_bootstrapped_from_a_model_takes_its_own_codes(tiny_model):
    _, path = tiny_model
    shard = CodeShardWorker(None, KEYS, shard=1, shards=2, bootstrap=str(path))
    assert shard.encoding == load_model(path, estimator=False).encoding()
    assert (shard.learner.shard, shard.learner.shards) == (1, 2)
    assert shard._pending_updates == shard.publish_updates  # published at once
