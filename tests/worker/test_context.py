"""The context learner (worker.context) in process: the encoding's authority, its rows and its
state, no bus."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from stacklsh import parts
from stacklsh.codec import encode_array, pack
from stacklsh.online import context_row_bounds
from stacklsh.snapshot import load_model, model_to_bytes
from stacklsh.synthetic import street_scene
from worker.bus import Keys
from worker.context import ContextWorker
from worker.learner import write_state

KEYS = Keys("unit")


def sample(data: bytes):
    return SimpleNamespace(key_expr=KEYS.model("encoding"), payload=SimpleNamespace(to_bytes=lambda: data))


def query(data: bytes | None = None):
    """A query of ``data`` (None: no payload); its replies in ``replies``."""
    replies = []
    payload = None if data is None else SimpleNamespace(to_bytes=lambda: data)
    return SimpleNamespace(payload=payload, replies=replies, reply=lambda key, got: replies.append((key, got)))


def encoding_of(payload: bytes):
    return parts.check_encoding(parts.unpack_part(payload))


@pytest.fixture(scope="module")
def encodings(street_rows):
    """The street's encoding and another one (of another cloud)."""
    enc = street_rows[0]
    points, _ = street_scene(2000, seed=5)
    other = parts.new_encoding(enc.params, parts.estimator_for(enc.params).compute_features(points)[0], enc.n_classes)
    assert other.id != enc.id
    return enc, other


def context_message(enc, n: int = 300, seed: int = 0) -> bytes:
    lo, hi = context_row_bounds(enc)
    rng = np.random.default_rng(seed)
    rows = (lo + (hi - lo) * rng.uniform(0.1, 0.9, size=(n, len(lo)))).astype(np.float32)  # well within: float32 rounds
    labels = rng.integers(0, enc.n_classes, n).astype(np.uint8)
    return pack({"encoding": enc.id, "frame": "f", "seq": 1, "rows": encode_array(rows), "labels": encode_array(labels)})


def test_the_context_learner_takes_the_rows_of_learn_context():
    ctx = ContextWorker(None, KEYS)
    assert (ctx.ident, ctx.part_key, ctx.learn_key) == ("context", "unit/model/context", "unit/learn/context")
    ctx._on_learn(SimpleNamespace(key_expr=KEYS.learn_context, payload=SimpleNamespace(to_bytes=lambda: b"rows")))
    assert ctx._drain(timeout=0.1) == [("context", b"rows")]


def test_the_first_proposal_is_adopted_and_answers_every_later_one(encodings, session):
    enc, other = encodings
    ctx = ContextWorker(session, KEYS)
    first = query(parts.pack_part(enc.to_doc()))
    ctx._on_encoding_query(first)
    assert [encoding_of(p) for _, p in first.replies] == [enc] and ctx.encoding == enc
    assert [(key, encoding_of(p)) for key, p in session.puts] == [(KEYS.model("encoding"), enc)]  # put for the fleet
    for later in (query(parts.pack_part(other.to_doc())), query(), query(b"\xc1 not an encoding")):
        ctx._on_encoding_query(later)
        assert [(key, encoding_of(p)) for key, p in later.replies] == [(KEYS.model("encoding"), enc)]
    assert len(session.puts) == 1 and ctx.stats.rejected == {"model:bad_encoding": 1}


def test_without_an_encoding_there_is_no_answer(session):
    ctx = ContextWorker(session, KEYS)
    asked = query()
    ctx._on_encoding_query(asked)
    assert asked.replies == [] and session.puts == []


def test_encodings_put_on_the_bus_are_not_taken(encodings):
    enc, _ = encodings
    ctx = ContextWorker(None, KEYS)
    ctx._on_encoding(sample(parts.pack_part(enc.to_doc())))  # its own put, come back
    ctx._on_encoding(sample(b"\xc1 not an encoding"))
    assert ctx.encoding is None and ctx.stats.rejected == {"model:bad_encoding": 1}


def test_started_without_an_encoding_it_takes_the_shards(encodings, session):
    enc, other = encodings
    session.replies.append(parts.pack_part(enc.to_doc()))
    ctx = ContextWorker(session, KEYS)
    ctx._ask_encoding()
    assert ctx.encoding == enc and ctx.learner.rows_learned == 0
    ctx._learn([("context", context_message(enc))])
    assert ctx.learner.rows_learned == 300 and ctx._status()["points_learned"] == 300
    session.replies[:] = [parts.pack_part(other.to_doc())]
    ctx._ask_encoding()  # it has learned on its own: kept
    assert ctx.encoding == enc and ctx.stats.rejected == {"model:encoding_conflict": 1}


def test_context_rows_of_another_encoding_or_with_folds_are_refused(encodings):
    enc, other = encodings
    ctx = ContextWorker(None, KEYS)
    assert ctx._adopt_encoding(enc)
    with_folds = pack({"encoding": enc.id, "rows": encode_array(np.zeros((1, 2), np.float32)), "labels": encode_array(np.zeros(1, np.uint8)),
                       "folds": encode_array(np.zeros(1, np.uint8))})
    ctx._learn([("context", context_message(other)), ("context", with_folds)])
    assert ctx.learner.rows_learned == 0 and ctx.stats.rejected == {"learn:encoding": 1, "learn:unknown_field": 1}


def test_a_context_learner_with_no_rows_yet_saves_its_encoding_and_resumes_on_it(encodings, session, tmp_path):
    enc, _ = encodings
    ctx = ContextWorker(session, KEYS, state_dir=tmp_path)
    ctx._adopt_encoding(enc)
    ctx._publish(force=True)
    assert [key for key, _ in session.puts] == [KEYS.log_progress("context")]  # no part to publish yet
    again = ContextWorker(None, KEYS, state_dir=tmp_path)
    assert again.encoding == enc and again.learner.rows_learned == 0 and again._published == b""


def test_a_context_learner_resumes_from_what_it_saved(encodings, session, tmp_path):
    enc, _ = encodings
    ctx = ContextWorker(session, KEYS, state_dir=tmp_path)
    ctx._adopt_encoding(enc)
    ctx._learn([("context", context_message(enc))])
    ctx._publish(force=True)
    assert [key for key, _ in session.puts] == [KEYS.model("context"), KEYS.log_progress("context")]
    again = ContextWorker(None, KEYS, state_dir=tmp_path)
    assert again.learner.version == 1 and again.learner.rows_learned == 300
    assert parts.pack_part(again.learner.part(with_sgd=True)) == parts.pack_part(ctx.learner.part(with_sgd=True))


def test_a_state_of_no_context_part_resumes_a_fresh_learner(encodings, tmp_path):
    enc, _ = encodings
    (tmp_path / "context.part").write_bytes(write_state(enc, None, {"through": 3, "done": []}))
    ctx = ContextWorker(None, KEYS, state_dir=tmp_path)
    assert ctx.encoding == enc and ctx.learner.rows_learned == 0 and ctx.progress.through == 3


def test_a_bootstrap_model_is_taken_and_its_encoding_put_for_the_fleet(tiny_model, session):
    _, path = tiny_model
    model = load_model(path, estimator=False)
    ctx = ContextWorker(session, KEYS)
    ctx._on_bootstrap(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: model_to_bytes(model))))
    assert ctx.encoding == model.encoding()
    assert [(key, encoding_of(p)) for key, p in session.puts] == [(KEYS.model("encoding"), model.encoding())]
    ctx._on_bootstrap(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b"\xc1 not a model")))
    assert ctx.stats.rejected == {"bootstrap:bad_model": 1} and len(session.puts) == 1
