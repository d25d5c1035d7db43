"""The whole estimator on synthetic streets: fit, predict, online learning, snapshots."""

import numpy as np
import pytest

from stacklsh import StackedLSHClassifier, load_model, save_model
from stacklsh.codec import encode_array
from stacklsh.snapshot import SnapshotError, model_from_bytes, model_to_bytes
from stacklsh.synthetic import street_scene

TRAIN = street_scene(20_000, seed=11)
TEST = street_scene(20_000, seed=12)


@pytest.fixture(scope="module")
def fitted():
    # C=0.001 and 2 folds: 9 s of fit where 3 folds take 14 s (the default C, more), as accurate
    return StackedLSHClassifier(bits=4, folds=2, C=0.001).fit(*TRAIN)


def test_fit_predict_labels_every_point(fitted):
    points, labels = TEST
    predicted = fitted.predict(points)
    assert predicted.shape == (len(points),) and predicted.dtype == np.uint8
    assert (predicted == labels).mean() > 0.85
    proba = fitted.predict_proba(points)
    assert proba.shape == (len(points), 5)
    assert np.allclose(proba.sum(axis=1), 1.0, atol=1e-4)
    assert np.array_equal(proba.argmax(axis=1), predicted)


def test_prediction_does_not_change_its_input(fitted):
    points = TEST[0].copy()
    fitted.predict(points)
    assert np.array_equal(points, TEST[0])


def test_geometry_only_points_are_not_trained_on():
    points, labels = TRAIN
    hidden = labels.copy()
    hidden[::2] = 255
    model = StackedLSHClassifier(bits=4, folds=3, stacked=False, C=0.001).fit(points, hidden)  # C=0.001: 2 s of fit, the default 3 s
    assert model.points_learned_ == int((hidden != 255).sum())


@pytest.mark.parametrize("local", ["svm", "knn", "majority"])
def test_snapshot_round_trip_predicts_identically(tmp_path, fitted, local):
    # the svm model is the module's: fitting it again cost a minute of CI
    model = fitted if local == "svm" else StackedLSHClassifier(bits=4, folds=2, local=local).fit(*TRAIN)
    path = tmp_path / "model.slh"
    save_model(model, path)
    loaded = load_model(path)
    points = TEST[0]
    assert np.array_equal(loaded.predict(points), model.predict(points))
    assert loaded.get_params() == model.get_params()


def test_loading_a_snapshot_never_unpickles(tmp_path, fitted, monkeypatch):
    # a snapshot file may be hostile: a pickle in its place is refused, not run, and reading
    # a good snapshot never reaches pickle (nor numpy's pickle path)
    import pickle

    class Boom:
        def __reduce__(self):
            return (pytest.fail, ("a pickle in a snapshot file was unpickled",))

    path = tmp_path / "model.slh"
    for payload in (pickle.dumps(fitted), pickle.dumps(Boom()), pickle.dumps(Boom(), protocol=0)):
        path.write_bytes(payload)
        with pytest.raises(SnapshotError):
            load_model(path)

    def refuse(*args, **kwargs):
        raise AssertionError("snapshot decoding called pickle")

    save_model(fitted, path)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(np, "load", refuse)
    assert np.array_equal(load_model(path).predict(TEST[0]), fitted.predict(TEST[0]))


def test_a_snapshot_of_another_feature_revision_is_refused(fitted):
    # a model must not be fed features it never learned from: snapshots name their revision
    import msgpack

    doc = msgpack.unpackb(model_to_bytes(fitted))
    assert doc["feature_revision"] == 2 and fitted.features == "paper"
    assert np.array_equal(model_from_bytes(msgpack.packb(doc)).predict(TEST[0]), fitted.predict(TEST[0]))
    del doc["feature_revision"]  # snapshots from before revisions: revision 1, since changed (the lattice)
    with pytest.raises(SnapshotError, match="revision 1 of the 'paper' features.*retrain"):
        model_from_bytes(msgpack.packb(doc))
    doc["feature_revision"] = 2
    doc["params"]["features"] = "extended"  # an extended model of revision 2: since changed
    with pytest.raises(SnapshotError, match="revision 2 of the 'extended' features.*retrain"):
        model_from_bytes(msgpack.packb(doc))


def test_hostile_snapshots_are_refused(fitted):
    with pytest.raises(SnapshotError, match="msgpack"):
        model_from_bytes(b"\xc1 not msgpack")
    import msgpack

    with pytest.raises(SnapshotError, match="not a stacklsh-model"):
        model_from_bytes(msgpack.packb({"format": "something else"}))
    doc = msgpack.unpackb(model_to_bytes(fitted))
    doc["version"] = 99
    with pytest.raises(SnapshotError, match="newer"):
        model_from_bytes(msgpack.packb(doc))
    doc = msgpack.unpackb(model_to_bytes(fitted))
    doc["params"]["context_rounds"] = 2  # a parameter of a later version: named, not "malformed"
    with pytest.raises(SnapshotError, match=r"^parameter 'context_rounds' unknown to this version of stacklsh: written by a newer one"):
        model_from_bytes(msgpack.packb(doc))
    doc = msgpack.unpackb(model_to_bytes(fitted))
    doc["fitted"]["hyperplanes_"]["__array__"]["dtype"] = "|O"
    with pytest.raises(SnapshotError, match="not allowed"):
        model_from_bytes(msgpack.packb(doc))
    doc = msgpack.unpackb(model_to_bytes(fitted))
    doc["fitted"]["feature_mean_"] = {"__array__": encode_array(np.zeros(3))} | {}
    doc["fitted"]["feature_mean_"]["__array__"]["shape"] = [7]
    with pytest.raises(SnapshotError, match="bytes do not make"):
        model_from_bytes(msgpack.packb(doc))


def test_online_learning_approaches_batch():
    points, labels = TRAIN
    online = StackedLSHClassifier(bits=4, folds=3)
    for seed in range(3):
        p, l = street_scene(20_000, seed=100 + seed)
        online.partial_fit(p, l, classes=np.arange(5))
    assert online.points_learned_ == 60_000
    accuracy = (online.predict(TEST[0]) == TEST[1]).mean()
    assert accuracy > 0.8


def test_partial_fit_needs_classes_first():
    with pytest.raises(ValueError, match="classes="):
        StackedLSHClassifier().partial_fit(*TRAIN)


@pytest.mark.parametrize("bad,match", [
    (np.zeros((10, 2)), "shape"),
    (np.full((10, 3), np.nan), "non-finite"),
    (np.zeros((0, 3)), "empty"),
])
def test_bad_clouds_are_refused_clearly(fitted, bad, match):
    with pytest.raises(ValueError, match=match):
        fitted.predict(bad)


def test_labels_must_match_the_cloud():
    with pytest.raises(ValueError, match="labels must have shape"):
        StackedLSHClassifier().fit(TRAIN[0], TRAIN[1][:10])
    with pytest.raises(ValueError, match="no labelled point"):
        StackedLSHClassifier().fit(TRAIN[0], np.full(len(TRAIN[0]), 255, np.uint8))


def test_parameters_are_checked_at_fit_time():
    model = StackedLSHClassifier(bits=99)  # __init__ stores, fit validates
    assert model.bits == 99
    with pytest.raises(ValueError, match=r"bits must be in \[0, 16\], got 99"):
        model.fit(*TRAIN)
    assert not hasattr(model, "classes_")  # nothing learned from a refused fit


@pytest.mark.parametrize("features, with_features", [("paper", False), ("paper", True), ("compact", True), ("extended", True)])
def test_fused_inference_scores_as_the_stage_by_stage_path(fitted, features, with_features):
    # decision_function scores each row as its spin image is built (the other features read
    # beside it); the staged path (local_scores, then the context) writes the rows and
    # standardises a copy first: they must agree
    model = fitted
    if with_features:  # the final classifier reads the point's own features too
        points, labels = street_scene(8000, seed=4)  # online: a batch final SVM this wide is slow
        model = StackedLSHClassifier(bits=4, folds=3, features=features, context_with_features=True)
        model.partial_fit(points, labels, classes=np.arange(5))
    points, _ = street_scene(8000, seed=5)
    fused = model.decision_function(points)
    staged = model._decision_by_stages(points, None, None, None, None)
    np.testing.assert_allclose(fused, staged, rtol=1e-4, atol=1e-4)
    assert (fused.argmax(axis=1) == staged.argmax(axis=1)).mean() > 0.999


def test_an_unfitted_model_says_so():
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        StackedLSHClassifier().predict(np.zeros((10, 3)))


def test_an_array_map_without_a_copy_packs_to_the_same_bytes():
    import msgpack

    a = np.arange(12, dtype=np.float32).reshape(4, 3)[1:3]
    view = encode_array(a, copy=False)
    assert np.shares_memory(np.frombuffer(view["data"], np.float32), a)
    assert msgpack.packb(view, use_bin_type=True) == msgpack.packb(encode_array(a), use_bin_type=True)
    big_endian = encode_array(a.astype(">f4"), copy=False)  # converted first: still little-endian bytes
    assert big_endian["dtype"] == "<f4" and bytes(big_endian["data"]) == a.tobytes()
    for copy in (True, False):  # a 0-d array keeps its empty shape
        assert encode_array(np.float32(3.0), copy=copy)["shape"] == []


def test_a_model_loaded_to_label_is_the_same_model_without_scikit_learn(fitted, tmp_path):
    """``load_model(..., estimator=False)`` gives a StackedLSH: the same parameters, labels and
    snapshot as the estimator, and labelling with it imports no scikit-learn (a fresh process)."""
    import subprocess
    import sys

    from stacklsh.stacked import StackedLSH

    path = tmp_path / "m.slh"
    save_model(fitted, path)
    bare = load_model(path, estimator=False)
    assert type(bare) is StackedLSH and not isinstance(bare, StackedLSHClassifier)
    assert bare.params() == fitted.get_params()
    assert np.array_equal(bare.predict(TEST[0]), fitted.predict(TEST[0]))
    assert model_to_bytes(bare) == model_to_bytes(fitted)
    script = (
        "import sys; import numpy as np; from stacklsh.snapshot import load_model; from stacklsh.synthetic import street_scene; "
        f"m = load_model({str(path)!r}, estimator=False); m.predict(street_scene(3000, seed=3)[0]); "
        "print(sorted(n for n in sys.modules if n.split('.')[0] == 'sklearn' or n.startswith('scipy.linalg')))"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
    # nor scipy.linalg, which numba's start imports to probe for BLAS (stacklsh.jit)
    assert done.stdout.strip() == "[]", f"labelling imported scikit-learn or scipy.linalg: {done.stdout.strip()}"
    with pytest.raises(AttributeError, match="not fitted"):
        StackedLSH().predict(TEST[0])


def test_a_configurations_parameters_are_its_estimators_and_need_no_scikit_learn():
    """What a fleet's processes take instead of an estimator (they never import scikit-learn):
    ``Config.params`` is the estimator's ``get_params``, overrides included, and neither it nor
    the model a fleet builds from the parts imports scikit-learn (a fresh process)."""
    import subprocess
    import sys

    from stacklsh.configs import CONFIGS

    for config in CONFIGS.values():
        assert config.params() == config.estimator().get_params()
        assert config.params(folds=3, final_C=2.0) == config.estimator(folds=3, final_C=2.0).get_params()
    script = (
        "import sys; from stacklsh import parts; from stacklsh.configs import FLEET; from stacklsh.synthetic import street_scene; "
        "params = FLEET.params(); points, _ = street_scene(3000, seed=3); "
        "enc = parts.new_encoding(params, parts.estimator_for(params).compute_features(points)[0], 5); "
        "parts.model_from_encoding(enc).compute_features(points); "
        "print(sorted(n for n in sys.modules if n.split('.')[0] == 'sklearn'))"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
    assert done.stdout.strip() == "[]", f"a fleet's model imported scikit-learn: {done.stdout.strip()}"
