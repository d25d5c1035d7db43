"""The model in parts (stacklsh.parts): cutting, checking, packing, online shards, assembly.

A fleet is simulated in-process: no bus, no processes. Synthetic streets keep it small.
"""

import warnings

import msgpack
import numpy as np
import pytest

from stacklsh import parts
from stacklsh.classes import UNLABELLED
from stacklsh.model import StackedLSHClassifier
from stacklsh.online import CodeLearners, ContextLearner, context_row_bounds, point_folds
from stacklsh.snapshot import SnapshotError
from stacklsh.synthetic import street_scene

PARAMS = {"bits": 4, "folds": 3, "features": "paper"}
N_CLASSES = 5


# -- fixtures -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def batch():
    """A batch-fitted model whose codes are partly populated (so slots have gaps)."""
    points, labels = street_scene(4000, seed=1)
    model = StackedLSHClassifier(**PARAMS, min_code_points=400).fit(points, labels)
    populated = int((model.slot_of_code_ > 0).sum())
    assert 0 < populated < 1 << model.bits, "the test wants populated and empty codes"
    test_points, _ = street_scene(3000, seed=2)
    return {"model": model, "test_points": test_points, "predicted": model.predict(test_points)}


def cut(model, n):
    return {i: model.code_learners(i, n).part() for i in range(n)}


def hide_some(labels, step=7):
    labels = labels.copy()
    labels[::step] = UNLABELLED
    return labels


@pytest.fixture(scope="module")
def online():
    """Six labelled clouds streamed through two shards and a context learner, as a fleet does."""
    params = StackedLSHClassifier(**PARAMS).get_params()
    enc, model = None, None
    shards, ctx = None, None
    streamed, batches, context_batches = 0, [], []
    for s in range(6):
        points, labels = street_scene(8000, seed=100 + s)
        labels = hide_some(labels)
        if enc is None:  # the first hasher to see a labelled cloud proposes the encoding
            F = parts.estimator_for(params).compute_features(points)[0]
            enc = parts.new_encoding(params, F, N_CLASSES)
            shards = [CodeLearners(enc, i, 2) for i in range(2)]
            ctx = ContextLearner(enc)
        F = parts.model_from_encoding(enc).compute_features(points)[0]
        coder = model if model is not None else parts.model_from_encoding(enc)
        rows = coder.training_rows(points, labels, point_features=F)
        train = rows.labelled
        batch_rows = (rows.codes[train], rows.X[train], labels[train], rows.folds[train])
        batches.append(batch_rows)
        for shard in shards:
            shard.learn(*batch_rows)
        streamed += int(train.sum())
        if model is not None:  # context rows need a model to score with
            C = model.context_rows(points, rows)
            context_batches.append((C, labels[train]))
            ctx.learn(C, labels[train])
        model, _ = parts.assemble(enc, {i: sh.part() for i, sh in enumerate(shards)}, ctx.part())
    return {
        "encoding": enc, "shards": shards, "context": ctx, "model": model, "streamed": streamed,
        "batches": batches, "context_batches": context_batches, "params": params,
    }


def assert_same_part(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k, v in a.items():
        if isinstance(v, np.ndarray):
            assert isinstance(b[k], np.ndarray), k
            assert b[k].dtype == v.dtype and b[k].shape == v.shape, k
            assert np.array_equal(b[k], v), k
        else:
            assert b[k] == v, k


# -- cutting and assembling a batch model ---------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3])
def test_assembled_parts_predict_like_the_batch_model(batch, n):
    model = batch["model"]
    encoding = model.encoding()
    shards = cut(model, n)
    context = model.context_learner().part()
    assembled, version = parts.assemble(encoding, shards, context)
    assert assembled.stacked
    assert np.array_equal(assembled.predict(batch["test_points"]), batch["predicted"])
    assert np.allclose(assembled.decision_function(batch["test_points"]), model.decision_function(batch["test_points"]), atol=1e-4)
    # the same codes have learners, and the global learner's count is the fleet's
    assert np.array_equal(assembled.slot_of_code_ > 0, model.slot_of_code_ > 0)
    assert assembled.points_learned_ == model.points_learned_
    # the version is the sum of the parts' versions
    assert version == encoding.version + sum(p["version"] for p in shards.values()) + context["version"]


def test_each_shard_holds_the_learners_of_its_own_codes(batch):
    model = batch["model"]
    per = model.folds + 1
    for i, part in cut(model, 3).items():
        codes = np.arange(i, 1 << model.bits, 3)
        assert part["coef"].shape[0] == (len(codes) + 1) * per
        for local_slot, code in enumerate(codes, start=1):
            slot = model.slot_of_code_[code]
            mine = slice(local_slot * per, (local_slot + 1) * per)
            if slot > 0:
                theirs = slice(slot * per, (slot + 1) * per)
                assert np.array_equal(part["coef"][mine], model.table_.coef_[theirs])
                assert np.array_equal(part["n_seen"][mine], model.table_.n_seen_[theirs])
            else:
                assert not part["n_seen"][mine].any()
        if i == 0:  # shard 0 also holds the global learners
            assert np.array_equal(part["coef"][:per], model.table_.coef_[:per])
            assert np.array_equal(part["n_seen"][:per], model.table_.n_seen_[:per])
            assert part["points_learned"] == model.points_learned_
        else:
            assert not part["coef"][:per].any() and not part["n_seen"][:per].any()
            assert part["points_learned"] == 0


def test_assemble_waits_for_shard_zero(batch):
    model = batch["model"]
    encoding = model.encoding()
    shards = cut(model, 2)
    context = model.context_learner().part()
    assert parts.assemble(encoding, {1: shards[1]}, context) == (None, 0)
    assert parts.assemble(encoding, {}, None) == (None, 0)


def test_assemble_without_context_labels_by_the_local_learners(batch):
    model = batch["model"]
    encoding = model.encoding()
    shards = cut(model, 2)
    assembled, version = parts.assemble(encoding, shards)
    assert assembled.stacked and not assembled.serves_stacked  # the parameter stays; no final classifier yet
    predicted = assembled.predict(batch["test_points"])
    assert predicted.shape == (len(batch["test_points"]),) and predicted.dtype == np.uint8
    local = model.local_scores(batch["test_points"])[0].argmax(axis=1)
    assert np.array_equal(predicted, local)
    assert version == encoding.version + shards[0]["version"] + shards[1]["version"]


def test_assemble_ignores_parts_of_another_split(batch):
    model = batch["model"]
    encoding = model.encoding()
    context = model.context_learner().part()
    shards = cut(model, 2)
    stale = model.code_learners(2, 3).part()
    stale["version"] = 50
    assembled, version = parts.assemble(encoding, {**shards, 2: stale}, context)
    assert np.array_equal(assembled.predict(batch["test_points"]), batch["predicted"])
    assert version == parts.assemble(encoding, shards, context)[1]


def test_a_missing_shard_leaves_its_codes_to_the_global_learner(batch):
    model = batch["model"]
    encoding = model.encoding()
    shards = cut(model, 3)
    del shards[2]
    assembled, _ = parts.assemble(encoding, shards, model.context_learner().part())
    codes = np.arange(1 << model.bits)
    assert not assembled.slot_of_code_[codes % 3 == 2].any()
    assert np.array_equal(assembled.slot_of_code_[codes % 3 != 2] > 0, model.slot_of_code_[codes % 3 != 2] > 0)
    predicted = assembled.predict(batch["test_points"])
    assert predicted.shape == batch["predicted"].shape and predicted.max() < N_CLASSES


def test_context_from_a_model_without_moments_rebuilds_them(batch):
    model = batch["model"]
    saved = model.context_moments_
    try:
        del model.context_moments_
        rebuilt = model.context_learner().part()
    finally:
        model.context_moments_ = saved
    encoding = model.encoding()
    assembled, _ = parts.assemble(encoding, cut(model, 1), rebuilt)
    assert np.allclose(assembled.context_mean_, model.context_mean_)
    assert np.allclose(assembled.context_scale_, model.context_scale_, rtol=1e-4)


# -- the encoding ---------------------------------------------------------------------------
def test_the_encoding_id_follows_its_content(batch):
    a = batch["model"].encoding()
    b = batch["model"].encoding()
    assert a.id == b.id and a.id >= 0 and a.id < 1 << 63
    other = StackedLSHClassifier(**PARAMS, min_code_points=400, random_state=1)
    other.classes_ = np.arange(N_CLASSES)
    other.init_encoding(np.asarray(np.random.default_rng(0).normal(size=(100, a.n_point_features)), np.float32))
    assert other.encoding().id != a.id


def test_new_encoding_fixes_the_scaling_from_a_first_cloud(online):
    enc = online["encoding"]
    assert parts.check_encoding(enc.to_doc()) == enc
    assert enc.n_classes == N_CLASSES
    model = parts.model_from_encoding(enc)
    assert model.params() == parts.estimator_for(online["params"]).params() == online["params"]
    assert enc.hyperplanes.shape == (PARAMS["bits"], enc.n_point_features)
    assert enc.feature_mean.shape == enc.feature_scale.shape == (enc.n_point_features,)
    assert (enc.feature_scale > 0).all()


def test_new_encoding_refuses_what_a_fleet_cannot_learn(online):
    F = np.random.default_rng(0).normal(size=(100, 8)).astype(np.float32)
    for bad in ({"local": "knn"}, {"stacked": False}, {"bits": 99}, {"no_such_param": 1}):
        with pytest.raises(SnapshotError):
            parts.new_encoding({**online["params"], **bad}, F, N_CLASSES)
    with pytest.raises(SnapshotError, match="parameter 'no_such_param' unknown to this version of stacklsh: written by a newer one"):
        parts.check_encoding(tampered_encoding(online["encoding"], params={**online["params"], "no_such_param": 1}))


def tampered_encoding(enc, **changes):
    doc = parts.unpack_part(parts.pack_part(enc.to_doc()))  # a deep copy
    doc.update(changes)
    return doc


def test_check_encoding_rejects_tampering(batch):
    enc = batch["model"].encoding()
    assert parts.check_encoding(parts.unpack_part(parts.pack_part(enc.to_doc()))).id == enc.id

    moved = tampered_encoding(enc)
    moved["feature_mean"][0] += 1.0  # the arrays no longer match the id
    with pytest.raises(SnapshotError, match="id"):
        parts.check_encoding(moved)
    planes = tampered_encoding(enc)
    planes["hyperplanes"] = planes["hyperplanes"][::-1].copy()
    with pytest.raises(SnapshotError, match="id"):
        parts.check_encoding(planes)
    with pytest.raises(SnapshotError, match="id"):
        parts.check_encoding(tampered_encoding(enc, params={**enc.params, "C": 0.5}))
    with pytest.raises(SnapshotError, match="revision 7 of the 'paper' features"):
        parts.check_encoding({**enc.to_doc(), "feature_revision": 7})
    with pytest.raises(SnapshotError):  # 5 bits need 5 hyperplanes
        parts.check_encoding(tampered_encoding(enc, params={**enc.params, "bits": 5}))
    with pytest.raises(SnapshotError):
        parts.check_encoding(tampered_encoding(enc, feature_scale=enc.feature_scale[:-1]))
    with pytest.raises(SnapshotError):
        parts.check_encoding(tampered_encoding(enc, n_classes=1))
    with pytest.raises(SnapshotError):
        parts.check_encoding(tampered_encoding(enc, id="12"))
    with pytest.raises(SnapshotError):
        parts.check_encoding(tampered_encoding(enc, part="shard"))
    missing = tampered_encoding(enc)
    del missing["masks"]
    with pytest.raises(SnapshotError):
        parts.check_encoding(missing)


# -- the wire form --------------------------------------------------------------------------
def part_of_kind(kind, batch, online):
    model = batch["model"]
    if kind == "encoding":
        return model.encoding().to_doc()
    if kind == "shard":
        return model.code_learners(1, 2).part()
    if kind == "online shard with sgd":
        return online["shards"][0].part(with_sgd=True)
    if kind == "context":
        return model.context_learner().part()
    return online["context"].part(with_sgd=True)


@pytest.mark.parametrize("kind", ["encoding", "shard", "online shard with sgd", "context", "online context with sgd"])
def test_pack_unpack_round_trip(kind, batch, online):
    part = part_of_kind(kind, batch, online)
    data = parts.pack_part(part)
    assert isinstance(data, bytes)
    back = parts.unpack_part(data)
    assert_same_part(part, back)
    enc = batch["model"].encoding() if "online" not in kind else online["encoding"]
    if back["part"] == "encoding":
        parts.check_encoding(back)
    elif back["part"] == "shard":
        parts.check_shard(enc, back)
        assert ("sgd_coef" in back) == ("sgd" in kind)
    else:
        parts.check_context(enc, back)
        assert ("sgd_coef" in back) == ("sgd" in kind)


def test_pack_part_turns_numpy_scalars_and_tuples_into_plain_values():
    back = parts.unpack_part(parts.pack_part({"part": "context", "n": np.int64(3), "x": np.float32(0.5), "t": (1, 2)}))
    assert back["n"] == 3 and type(back["n"]) is int
    assert back["x"] == 0.5 and back["t"] == [1, 2]


@pytest.mark.parametrize(
    "data",
    [
        b"\xc1 not msgpack",
        b"",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"coef": 1}),
        msgpack.packb({"part": "model"}),
        msgpack.packb({"part": "shard", "coef": {"__array__": {"dtype": "|O", "shape": [1], "data": b"\0" * 8}}}),
        msgpack.packb({"part": "shard", "coef": {"__array__": {"dtype": "<f4", "shape": [3], "data": b"\0" * 4}}}),
        msgpack.packb({"part": "shard", "coef": {"__array__": {"dtype": "<f4", "shape": [1]}}}),
    ],
)
def test_unpack_part_rejects_garbage(data):
    with pytest.raises(SnapshotError):
        parts.unpack_part(data)


def test_unpack_part_rejects_truncated_parts(batch):
    data = parts.pack_part(batch["model"].encoding().to_doc())
    with pytest.raises(SnapshotError):
        parts.unpack_part(data[: len(data) // 2])


# -- checking shards and contexts -----------------------------------------------------------
@pytest.fixture(scope="module")
def other_encoding(online):
    """An encoding of the same shapes as the online one, but another id."""
    enc = online["encoding"]
    F = np.random.default_rng(3).normal(size=(200, enc.n_point_features)).astype(np.float32)
    other = parts.new_encoding(online["params"], F, N_CLASSES)
    assert other.id != enc.id
    return other


def test_check_shard_rejects_a_part_of_another_encoding(online, other_encoding):
    enc = online["encoding"]
    part = CodeLearners(other_encoding, 0, 2).part()
    parts.check_shard(other_encoding, part)
    with pytest.raises(SnapshotError, match="another encoding"):
        parts.check_shard(enc, part)
    with pytest.raises(SnapshotError):
        parts.shard_learners(enc, part)


def test_check_shard_rejects_misshapen_parts(online):
    enc = online["encoding"]
    good = online["shards"][1].part()
    parts.check_shard(enc, good)
    for changes in (
        {"coef": good["coef"][:, :, :-1]},
        {"coef": good["coef"][:-1]},
        {"coef": good["coef"].ravel()},
        {"coef": good["coef"].tolist()},
        {"intercept": good["intercept"][:-1]},
        {"n_seen": good["n_seen"][:-1]},
        {"shard": 2},
        {"shard": -1},
        {"shards": 3},  # shard 1 of 3 owns another number of codes
        {"version": "1"},
        {"points_learned": True},
        {"rows_replayed": "12"},
        {"rows_replayed": -1},
        {"part": "context"},
    ):
        with pytest.raises(SnapshotError):
            parts.check_shard(enc, {**good, **changes})
    missing = dict(good)
    del missing["intercept"]
    with pytest.raises(SnapshotError):
        parts.check_shard(enc, missing)


def test_from_part_rejects_misshapen_sgd_iterates(online):
    enc = online["encoding"]
    doc = online["shards"][0].part(with_sgd=True)
    with pytest.raises(SnapshotError):
        parts.shard_learners(enc, {**doc, "sgd_coef": doc["sgd_coef"][:-1]})
    without = {k: v for k, v in doc.items() if k != "sgd_intercept"}
    with pytest.raises(SnapshotError):
        parts.shard_learners(enc, without)


def test_from_part_rejects_a_bad_replay_sample(online):
    enc = online["encoding"]
    doc = online["shards"][0].part(with_sgd=True)
    assert doc["replay_seen"] > len(doc["replay_rows"]) > 0  # the stream outgrew the sample
    parts.shard_learners(enc, doc)
    rows, labels = doc["replay_rows"], doc["replay_labels"]
    nan_rows = rows.copy()
    nan_rows[0, 0] = np.nan
    for changes, match in (
        ({"replay_rows": rows[:-1]}, "replay_rows"),
        ({"replay_rows": rows[:, :-1]}, "replay_rows"),
        ({"replay_labels": labels[:-1]}, "replay_labels"),
        ({"replay_seen": 10}, "replay_codes"),  # 10 rows seen hold 10
        ({"replay_seen": -1}, "negative"),
        ({"replay_draws": "2"}, "replay_draws"),
        ({"replay_rows": nan_rows}, "NaN"),
        ({"replay_labels": np.full_like(labels, N_CLASSES)}, "labels"),
        ({"replay_codes": np.full_like(doc["replay_codes"], 1 << PARAMS["bits"])}, "codes"),
    ):
        with pytest.raises(SnapshotError, match=match):
            parts.shard_learners(enc, {**doc, **changes})


def test_check_context_rejects_bad_parts(online, other_encoding):
    enc = online["encoding"]
    good = online["context"].part()
    parts.check_context(enc, good)
    with pytest.raises(SnapshotError, match="another encoding"):
        parts.check_context(other_encoding, good)
    for changes in (
        {"coef": good["coef"][:, :-1]},
        {"coef": good["coef"][:-1]},
        {"intercept": good["intercept"][:-1]},
        {"moments": good["moments"][:2]},
        {"moments": good["moments"][0]},
        {"steps": 1.5},
        {"part": "shard"},
        {"class_rows": good["class_rows"][:-1]},
        {"class_rows": good["class_rows"] - good["class_rows"].max() - 1},
        {"class_rows": good["class_rows"].astype(np.float64)},
    ):
        with pytest.raises(SnapshotError):
            parts.check_context(enc, {**good, **changes})


# -- online learning ------------------------------------------------------------------------
def test_a_fleet_learns_online(online):
    model = online["model"]
    assert model.stacked
    points, labels = street_scene(8000, seed=999)
    accuracy = float((model.predict(points) == labels).mean())
    assert accuracy > 0.8, accuracy
    # every labelled point was learned once by the global learner, and only once
    assert model.points_learned_ == online["streamed"]
    shard0, shard1 = online["shards"]
    assert shard0.points_learned == online["streamed"] and shard1.points_learned == 0
    per = PARAMS["folds"] + 1
    # the global full learner steps on every row once, and on the rows replayed beside them
    replayed = shard0.rows_replayed
    assert 0 < replayed < online["streamed"] and shard0.table.n_seen_[per - 1] == online["streamed"] + replayed
    # a global fold learner steps on the rows outside its fold: each row outside all but one
    assert shard0.table.n_seen_[:per - 1].sum() == (PARAMS["folds"] - 1) * shard0.table.n_seen_[per - 1]
    assert not shard1.table.n_seen_[:per].any()  # shard 1 leaves the global learner alone
    # the context learner saw the labelled rows of every cloud but the first (no model yet)
    assert online["context"].rows_learned == online["streamed"] - len(online["batches"][0][2])
    # only codes whose ball holds enough rows have their own learners
    populated = np.flatnonzero(model.slot_of_code_ > 0)
    assert len(populated) > 0
    assert (model.code_counts_[populated] >= model.min_code_points).all()


def test_each_shard_learns_only_its_own_codes(online):
    per = PARAMS["folds"] + 1
    for shard in online["shards"]:
        seen = shard.table.n_seen_.reshape(-1, per)[1:, per - 1]
        assert len(seen) == len(shard.codes)
        assert (shard.codes % 2 == shard.shard).all()
        assert seen.sum() > 0


@pytest.fixture()
def fresh(online):
    """A fresh shard 0 and a batch of valid rows."""
    codes, X, y, folds = online["batches"][0]
    n = 200
    return CodeLearners(online["encoding"], 0, 2), (codes[:n], X[:n], y[:n], folds[:n])


def test_learn_accepts_valid_rows(fresh):
    shard, rows = fresh
    assert shard.learn(*rows) > 0
    assert shard.points_learned == len(rows[2])
    assert shard.learn(rows[0][:1], rows[1][:0], rows[2][:0], rows[3][:0]) == 0  # nothing to learn


def bad_rows(rows, case):
    codes, X, y, folds = (np.array(a) for a in rows)
    if case == "wide rows":
        X = np.hstack([X, X[:, :1]])
    elif case == "narrow rows":
        X = X[:, :-1]
    elif case == "flat rows":
        X = X.ravel()
    elif case == "fewer labels":
        y = y[:-1]
    elif case == "fewer folds":
        folds = folds[:-1]
    elif case == "label of n_classes":
        y[5] = N_CLASSES
    elif case == "negative label":
        y = y.astype(np.int64)
        y[5] = -1
    elif case == "fold of folds":
        folds[5] = PARAMS["folds"]
    elif case == "negative fold":
        folds = folds.astype(np.int64)
        folds[5] = -1
    elif case == "NaN row":
        X[5, 3] = np.nan
    elif case == "inf row":
        X[5, 0] = np.inf
    elif case == "code too big":
        codes[5] = 1 << PARAMS["bits"]
    elif case == "negative code":
        codes[5] = -1
    return codes, X, y, folds


@pytest.mark.parametrize(
    "case",
    [
        "wide rows", "narrow rows", "flat rows", "fewer labels", "fewer folds", "label of n_classes", "negative label",
        "fold of folds", "negative fold", "NaN row", "inf row", "code too big", "negative code",
    ],
)
def test_learn_rejects_bad_rows_and_learns_nothing(fresh, case):
    shard, rows = fresh
    before = shard.part()
    before = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in before.items()}
    with pytest.raises(ValueError):
        shard.learn(*bad_rows(rows, case))
    assert_same_part(before, shard.part())


def test_context_learn_rejects_bad_rows(online):
    C, y = online["context_batches"][0]
    ctx = ContextLearner(online["encoding"])
    assert ctx.part() is None  # nothing to serve yet
    bad_label = y.astype(np.int64)
    bad_label[0] = N_CLASSES
    nan = C.copy()
    nan[0, 0] = np.nan
    for rows, labels in ((C, bad_label), (nan, y), (C.ravel(), y), (C, y[:-1])):
        with pytest.raises(ValueError):
            ctx.learn(rows, labels)
    assert ctx.part() is None and ctx.rows_learned == 0
    ctx.learn(C, y)
    assert ctx.rows_learned == len(y)
    with pytest.raises(ValueError):  # the stacker's width is fixed by its first rows
        ctx.learn(C[:, :-1], y)


def test_a_restored_shard_goes_on_learning_identically(online):
    enc = online["encoding"]
    first, second = online["batches"][0], online["batches"][1]
    for i in range(2):
        original = CodeLearners(enc, i, 2)
        original.learn(*first)
        original.version = 4
        state = parts.pack_part(original.part(with_sgd=True))
        restored = parts.shard_learners(enc, parts.unpack_part(state))
        assert restored.updates == original.updates and restored.version == 4
        coef_before = original.table.coef_.copy()
        assert original.learn(*second) == restored.learn(*second) > 0
        assert not np.array_equal(original.table.coef_, coef_before)  # the batch changed something
        assert np.array_equal(original.table.coef_, restored.table.coef_)
        assert np.array_equal(original.table.intercept_, restored.table.intercept_)
        assert np.array_equal(original.table.sgd_coef_, restored.table.sgd_coef_)
        assert np.array_equal(original.table.n_seen_, restored.table.n_seen_)
        assert original.points_learned == restored.points_learned
        assert original.updates == restored.updates
        # the replay sample came back with it: the second batch replayed the same rows
        assert original.rows_replayed == restored.rows_replayed > 0


def test_a_restored_context_goes_on_learning_identically(online):
    enc = online["encoding"]
    (C1, y1), (C2, y2) = online["context_batches"][:2]
    original = ContextLearner(enc)
    original.learn(C1, y1)
    restored = parts.context_learner(enc, parts.unpack_part(parts.pack_part(original.part(with_sgd=True))))
    original.learn(C2, y2)
    restored.learn(C2, y2)
    assert_same_part(original.part(with_sgd=True), restored.part(with_sgd=True))


def test_classes_no_context_row_has_carried_are_never_predicted_until_one_does(online):
    # their hinge steps on other classes' rows leave their scores just under -1; where every
    # learned class scores lower one of them would win, as a batch fit's absent class never does
    enc, shards = online["encoding"], {i: sh.part() for i, sh in enumerate(online["shards"])}
    (C1, y1), (C2, y2) = online["context_batches"][:2]
    points, _ = street_scene(3000, seed=7)
    learned = np.isin(y1, [0, 1])  # the others, never in the rows
    learner = ContextLearner(enc)
    learner.learn(C1[learned], y1[learned])
    part = learner.part()
    assert part["class_rows"].tolist() == [int((y1 == c).sum()) if c < 2 else 0 for c in range(N_CLASSES)]
    as_held, _ = parts.assemble(enc, shards, {k: v for k, v in part.items() if k != "class_rows"})
    served, _ = parts.assemble(enc, shards, part)
    held, scores = as_held.decision_function(points), served.decision_function(points)
    assert np.array_equal(scores[:, :2], held[:, :2])
    # as the learner holds them, they score near the learned classes (on a street of 19 classes, above all of them at some points)
    assert (held[:, 2:].max(axis=1) > held[:, :2].max(axis=1) - 3).mean() > 0.5
    assert (scores[:, 2:].max(axis=1) < scores[:, :2].max(axis=1) - 5).all()
    learner.learn(C2, y2)  # rows of every class: each learned, and predicted
    served, _ = parts.assemble(enc, shards, learner.part())
    assert (served.predict(points) >= 2).any()


# -- folds and groups -----------------------------------------------------------------------
def test_point_folds_follow_the_coordinates_not_the_position():
    rng = np.random.default_rng(5)
    points = rng.uniform(-50, 50, size=(2000, 3))
    folds = point_folds(points, 5)
    assert folds.dtype == np.int64 and folds.shape == (2000,)
    assert folds.min() >= 0 and folds.max() < 5
    order = rng.permutation(len(points))
    assert np.array_equal(point_folds(points[order], 5), folds[order])
    twice = np.vstack([points, points[::-1]])
    assert np.array_equal(point_folds(twice, 5), np.concatenate([folds, folds[::-1]]))
    assert np.array_equal(point_folds(points[17:18], 5), folds[17:18])  # alone, too


def test_point_folds_have_centimetre_cells():
    rng = np.random.default_rng(6)
    centres = (rng.integers(-5000, 5000, size=(500, 3)) + 0.5) / 100.0
    jitter = rng.uniform(-0.004, 0.004, size=centres.shape)
    assert np.array_equal(point_folds(centres + jitter, 4), point_folds(centres, 4))


@pytest.mark.parametrize("k", [3, 5])
def test_point_folds_are_roughly_uniform(k):
    points = np.random.default_rng(k).uniform(-100, 100, size=(30_000, 3))
    counts = np.bincount(point_folds(points, k), minlength=k)
    expected = len(points) / k
    assert len(counts) == k
    assert (np.abs(counts - expected) < 0.06 * expected).all(), counts


def test_point_folds_depend_on_the_seed_without_warnings():
    points = np.random.default_rng(8).uniform(-100, 100, size=(5000, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the hash's wrap-around must not warn, whatever the seed
        by_seed = [point_folds(points, 5, seed=s) for s in (0, 1, 2, 12345)]
    for other in by_seed[1:]:
        assert (other != by_seed[0]).mean() > 0.6
    assert np.array_equal(point_folds(points, 5, seed=2), by_seed[2])


def test_wanted_follows_the_hamming_ball(online):
    enc = online["encoding"]
    assert all(CodeLearners(enc, 0, 4).wanted(c) for c in range(16))  # the global learner wants all
    shard = CodeLearners(enc, 1, 4)
    masks = parts.model_from_encoding(enc).masks_
    for code in range(16):
        assert shard.wanted(code) == bool(((code ^ masks) % 4 == 1).any())
    with pytest.raises(ValueError):
        CodeLearners(enc, 4, 4)


def test_training_rows_may_standardise_the_callers_features_in_place(online):
    points, labels = street_scene(3000, seed=7)
    coder = parts.model_from_encoding(online["encoding"])
    F = coder.compute_features(points)[0]
    kept = coder.training_rows(points, labels, point_features=F.copy())
    mine = F.copy()
    overwritten = coder.training_rows(points, labels, point_features=mine, overwrite=True)
    assert np.array_equal(kept.X, overwritten.X) and np.array_equal(kept.codes, overwritten.codes)
    assert np.shares_memory(overwritten.X, mine)  # no copy of the wide rows
    assert not np.shares_memory(coder.training_rows(points, labels, point_features=F).X, F)


def test_the_context_learner_may_standardise_its_rows_in_place(batch):
    # the learner worker hands over a batch it owns: scaling it in place learns the same
    enc = batch["model"].encoding()
    rng = np.random.default_rng(3)
    width = len(context_row_bounds(enc)[0])
    rows, y = rng.uniform(0.0, 1.0, (500, width)).astype(np.float32), rng.integers(0, enc.n_classes, 500)
    kept, owned = ContextLearner(enc), ContextLearner(enc)
    untouched, scratch = rows.copy(), rows.copy()
    kept.learn(untouched, y)
    owned.learn(scratch, y, overwrite=True)
    assert np.array_equal(untouched, rows)  # without overwrite the caller's rows stay as they were
    assert not np.array_equal(scratch, rows)
    for k in ("coef", "intercept", "sgd_coef", "sgd_intercept"):
        assert np.array_equal(kept.state[k], owned.state[k])
    read_only = rows.copy()
    read_only.flags.writeable = False
    ContextLearner(enc).learn(read_only, y, overwrite=True)  # not writable: copied, no error
