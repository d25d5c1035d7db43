"""Unit tests of the learner's message decoding and state files (worker.learner), no bus."""

import msgpack
import numpy as np
import pytest

from stacklsh import parts
from stacklsh.codec import encode_array
from stacklsh.online import CodeLearners, ContextLearner, context_row_bounds
from stacklsh.snapshot import SnapshotError
from worker.bus import Keys
from worker.context import ContextWorker
from worker.learner import STATE_FORMAT, decode_rows, read_state, write_state
from worker.messages import MessageError
from worker.shard import CodeShardWorker

RNG = np.random.default_rng(11)
ROWS = RNG.normal(size=(40, 6)).astype(np.float32)
LABELS = RNG.integers(0, 5, 40).astype(np.uint8)
FOLDS = RNG.integers(0, 3, 40).astype(np.uint8)


def learn_doc(**changes):
    doc = {"encoding": 12345, "frame": "f", "seq": 2, "rows": encode_array(ROWS), "labels": encode_array(LABELS), "folds": encode_array(FOLDS)}
    for k, v in changes.items():
        if v is None:
            doc.pop(k, None)
        else:
            doc[k] = v
    return msgpack.packb(doc, use_bin_type=True)


def reason_of(payload, with_folds=True) -> str:
    with pytest.raises(MessageError) as info:
        decode_rows(payload, with_folds=with_folds)
    return info.value.reason


# -- decode_rows ------------------------------------------------------------------------------
def test_decode_rows_of_a_code_learner():
    doc = decode_rows(learn_doc(), with_folds=True)
    assert set(doc) == {"encoding", "rows", "labels", "folds"}
    assert doc["encoding"] == 12345
    assert doc["rows"].dtype == np.float32 and np.array_equal(doc["rows"], ROWS)
    assert np.array_equal(doc["labels"], LABELS) and np.array_equal(doc["folds"], FOLDS)


def test_decode_rows_of_the_context_learner():
    doc = decode_rows(learn_doc(folds=None), with_folds=False)
    assert set(doc) == {"encoding", "rows", "labels"}
    assert np.array_equal(doc["rows"], ROWS) and np.array_equal(doc["labels"], LABELS)


def test_decode_rows_rejects_unknown_fields():
    assert reason_of(learn_doc(colour=1)) == "unknown_field"
    assert reason_of(learn_doc(), with_folds=False) == "unknown_field"  # context rows carry no folds


@pytest.mark.parametrize("encoding", [None, "12345", 1.5, [1]])
def test_decode_rows_needs_an_integer_encoding_id(encoding):
    assert reason_of(learn_doc(encoding=encoding)) == "schema"  # None: no encoding at all


def test_decode_rows_needs_rows_labels_and_folds():
    assert reason_of(learn_doc(rows=None)) == "schema"
    assert reason_of(learn_doc(labels=None)) == "schema"
    assert reason_of(learn_doc(folds=None)) == "schema"


def test_decode_rows_rejects_length_mismatches():
    assert reason_of(learn_doc(labels=encode_array(LABELS[:-1]))) == "shape"
    assert reason_of(learn_doc(labels=encode_array(np.append(LABELS, np.uint8(1))))) == "shape"
    assert reason_of(learn_doc(folds=encode_array(FOLDS[:-2]))) == "shape"
    assert reason_of(learn_doc(folds=None, labels=encode_array(LABELS[:-1])), with_folds=False) == "shape"
    assert reason_of(learn_doc(rows=encode_array(ROWS.ravel()))) == "shape"
    short = {"dtype": "<f4", "shape": [40, 6], "data": ROWS.tobytes()[:-1]}
    assert reason_of(learn_doc(rows=short)) == "shape"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_decode_rows_rejects_non_finite_rows(bad):
    rows = ROWS.copy()
    rows[3, 4] = bad
    assert reason_of(learn_doc(rows=encode_array(rows))) == "nan"
    assert reason_of(learn_doc(rows=encode_array(rows), folds=None), with_folds=False) == "nan"


def test_decode_rows_rejects_bad_dtypes_and_garbage():
    assert reason_of(learn_doc(rows=encode_array(ROWS.astype(np.int32)))) == "dtype"
    assert reason_of(learn_doc(labels=encode_array(LABELS.astype(np.float32)))) == "dtype"
    assert reason_of(learn_doc(folds=encode_array(FOLDS.astype(np.int8)))) == "dtype"
    assert reason_of(b"\xc1 garbage") == "not_msgpack"
    assert reason_of(msgpack.packb([1, 2])) == "schema"


# -- state files ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def learned(street_rows):
    """An encoding, a shard 1 of 2 and a context learner that have learned a small cloud."""
    enc, labels, rows = street_rows
    train = rows.labelled
    shard = CodeLearners(enc, 1, 2)
    shard.learn(rows.codes[train], rows.X[train], labels[train], rows.folds[train])
    shard.version = 3
    ctx = ContextLearner(enc)
    ctx.learn(np.random.default_rng(0).uniform(size=(500, len(context_row_bounds(enc)[0]))), labels[train][:500])
    ctx.version = 2
    return enc, shard, ctx


def assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k, v in a.items():
        if isinstance(v, np.ndarray):
            assert b[k].dtype == v.dtype and np.array_equal(b[k], v), k
        else:
            assert b[k] == v, k


def test_state_round_trip_of_a_shard(learned):
    enc, shard, _ = learned
    part = {**shard.part(with_sgd=True), "stamp": 1700000000.5}
    data = write_state(enc, part, {"through": 4, "done": [6]})
    assert isinstance(data, bytes)
    state = read_state(data)
    assert set(state) == {"encoding", "part", "log"} and state["log"] == {"through": 4, "done": [6]}
    assert parts.check_encoding(state["encoding"]) == enc
    assert_same(part, state["part"])
    restored = parts.shard_learners(parts.check_encoding(state["encoding"]), state["part"])
    assert restored.version == 3 and restored.points_learned == shard.points_learned and restored.updates == shard.updates
    assert np.array_equal(restored.table.sgd_coef_, shard.table.sgd_coef_)
    assert np.array_equal(restored.table.coef_, shard.table.coef_)


def test_state_round_trip_of_the_context(learned):
    enc, _, ctx = learned
    state = read_state(write_state(enc, ctx.part(with_sgd=True)))
    assert_same(ctx.part(with_sgd=True), state["part"])
    restored = parts.context_learner(parts.check_encoding(state["encoding"]), state["part"])
    assert restored.rows_learned == ctx.rows_learned and restored.version == 2
    assert_same(ctx.part(with_sgd=True), restored.part(with_sgd=True))


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\xc1 not msgpack",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"format": "stacklsh-model", "encoding": b"", "part": b""}),
        msgpack.packb({"format": STATE_FORMAT}),
        msgpack.packb({"format": STATE_FORMAT, "encoding": b"\xc1", "part": b"\xc1"}),
        msgpack.packb({"format": STATE_FORMAT, "encoding": 5, "part": 5}),
        msgpack.packb({"format": STATE_FORMAT, "encoding": msgpack.packb({"part": "nope"}), "part": msgpack.packb({"part": "nope"})}),
    ],
)
def test_read_state_rejects_garbage(data):
    with pytest.raises(SnapshotError):
        read_state(data)


def test_read_state_rejects_a_state_missing_its_part(learned):
    enc, _, ctx = learned
    doc = msgpack.unpackb(write_state(enc, ctx.part()))
    del doc["part"]
    with pytest.raises(SnapshotError):
        read_state(msgpack.packb(doc))


def test_read_state_rejects_a_truncated_file(learned):
    enc, shard, _ = learned
    data = write_state(enc, shard.part(with_sgd=True))
    with pytest.raises(SnapshotError):
        read_state(data[: len(data) - 100])


# -- resuming from the state file (no session is used before start) --------------------------
def test_a_learner_resumes_from_its_state_file(learned, tmp_path):
    enc, shard, _ = learned
    (tmp_path / "shard-1-of-2.part").write_bytes(write_state(enc, shard.part(with_sgd=True)))
    learner = CodeShardWorker(None, Keys("unit"), shard=1, shards=2, state_dir=tmp_path)
    assert learner.encoding.id == enc.id
    assert learner.learner.version == shard.version
    assert np.array_equal(learner.learner.table.coef_, shard.table.coef_)


def test_a_learner_with_an_unreadable_state_file_starts_afresh(learned, tmp_path):
    (tmp_path / "context.part").write_bytes(b"\xc1 broken")
    learner = ContextWorker(None, Keys("unit"), state_dir=tmp_path)
    assert learner.encoding is None and learner.learner is None


def test_a_state_whose_part_is_bad_leaves_no_half_taken_encoding(learned, tmp_path):
    enc, _, ctx = learned
    (tmp_path / "shard-1-of-2.part").write_bytes(write_state(enc, ctx.part()))  # the context's part where a shard's belongs
    learner = CodeShardWorker(None, Keys("unit"), shard=1, shards=2, state_dir=tmp_path)
    assert learner.encoding is None and learner.learner is None
    assert learner._adopt_encoding(enc) and learner.learner is not None  # so the encoding is taken, with a learner, when it comes


def test_half_and_double_precision_rows_are_checked_for_nan_too():
    for dtype in (np.float16, np.float64):
        assert decode_rows(learn_doc(rows=encode_array(ROWS.astype(dtype))), with_folds=True)["rows"].dtype == dtype
        bad = ROWS.astype(dtype)
        bad[3, 2] = np.nan
        assert reason_of(learn_doc(rows=encode_array(bad))) == "nan"


def test_a_batch_stops_at_its_byte_budget():
    learner = CodeShardWorker(None, Keys("unit"))
    for code in range(5):
        learner._inbox.put((code, bytes(1000)))
    first = learner._drain(timeout=0.1, max_bytes=2500)
    assert [code for code, _ in first] == [0, 1, 2]  # over 2500 bytes after the third
    assert [code for code, _ in learner._drain(timeout=0.1, max_bytes=2500)] == [3, 4]
    assert learner._drain(timeout=0.01) == []
