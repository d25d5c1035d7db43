"""StackedLSHClassifier against scikit-learn's estimator checks, and cloud-shaped stand-ins for
the checks that feed it something other than an (n, 3) cloud."""

import copy
import pathlib
import pickle
import re

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.utils.estimator_checks import parametrize_with_checks
from sklearn.utils.validation import check_is_fitted

from stacklsh import StackedLSHClassifier
from stacklsh.synthetic import street_scene

#: small and fast: the checks fit it dozens of times
ESTIMATOR = StackedLSHClassifier(bits=2, folds=2, features="paper", n_jobs=1)

NOT_A_CLOUD = "feeds X that is not an (n, 3) cloud of x, y, z points, which fit refuses with a ValueError"

#: every check expected to fail, with its reason (and the test here that checks the same on a cloud).
#: check_array_api_input is skipped by scikit-learn itself unless SCIPY_ARRAY_API=1: the
#: estimator takes NumPy arrays only.
EXPECTED_FAILED = {
    "check_estimators_overwrite_params": f"{NOT_A_CLOUD} (2 features); see test_fit_leaves_the_params_alone",
    "check_estimators_fit_returns_self": f"{NOT_A_CLOUD} (2 features); see test_fit_returns_self_and_sets_the_fitted_attributes",
    "check_readonly_memmap_input": f"{NOT_A_CLOUD} (2 features); see test_read_only_and_other_dtypes_of_points",
    "check_n_features_in_after_fitting": f"{NOT_A_CLOUD} (4 features); n_features_in_ is always 3",
    "check_positive_only_tag_during_fit": f"{NOT_A_CLOUD} (iris, 4 features); see test_negative_coordinates",
    "check_estimators_dtypes": f"{NOT_A_CLOUD} (5 features); see test_read_only_and_other_dtypes_of_points",
    "check_dtype_object": f"{NOT_A_CLOUD} (10 features), and object arrays are refused; see test_bad_points_are_refused",
    "check_classifier_data_not_an_array": f"{NOT_A_CLOUD} (2 features)",
    "check_classifiers_classes": f"{NOT_A_CLOUD} (2 features), with string labels: labels are class indices 0 .. C - 1",
    "check_estimators_partial_fit_n_features": f"{NOT_A_CLOUD} (2 features); see test_partial_fit_refuses_points_of_another_shape",
    "check_classifiers_train": f"{NOT_A_CLOUD} (2 features)",
    "check_class_weight_classifiers": f"{NOT_A_CLOUD} (2 features), with a dict class_weight: only None or 'balanced'",
    "check_decision_proba_consistency": f"{NOT_A_CLOUD} (4 features); see test_predict_proba_ranks_as_decision_function",
    "check_fit_idempotent": f"{NOT_A_CLOUD} (2 features); see test_fit_forgets_an_earlier_fit",
    "check_fit_check_is_fitted": f"{NOT_A_CLOUD} (2 features); see test_fit_returns_self_and_sets_the_fitted_attributes",
    "check_n_features_in": f"{NOT_A_CLOUD} (2 features); see test_fit_returns_self_and_sets_the_fitted_attributes",
    "check_fit_score_takes_y": "fit and partial_fit take (points, labels), not (X, y), and partial_fit's first call needs classes=",
}


@parametrize_with_checks([ESTIMATOR], expected_failed_checks=lambda est: EXPECTED_FAILED, xfail_strict=True)
def test_sklearn_check(estimator, check):
    check(estimator)


CLOUD = street_scene(600, seed=1)
OTHER = street_scene(600, seed=2)


def fresh():
    return clone(ESTIMATOR)


@pytest.fixture(scope="module")
def fitted():
    return fresh().fit(*CLOUD)


@pytest.fixture(scope="module")
def expected(fitted):
    return fitted.predict(CLOUD[0])


def test_fit_returns_self_and_sets_the_fitted_attributes(fitted):
    points, labels = CLOUD
    model = fresh()
    assert not hasattr(model, "n_features_in_")
    with pytest.raises(NotFittedError):
        check_is_fitted(model)
    assert model.fit(points, labels) is model
    check_is_fitted(model)
    assert model.n_features_in_ == 3
    assert np.array_equal(model.classes_, np.arange(5))
    assert model.predict(points).shape == (len(points),)
    assert model.decision_function(points).shape == model.predict_proba(points).shape == (len(points), 5)


def test_fit_forgets_an_earlier_fit(fitted):
    test_points = OTHER[0]
    once = fresh().fit(*OTHER)
    scores = once.decision_function(test_points)
    np.testing.assert_array_equal(copy.deepcopy(fitted).fit(*OTHER).decision_function(test_points), scores)
    np.testing.assert_array_equal(once.fit(*OTHER).decision_function(test_points), scores)


def test_fit_leaves_the_params_alone():
    model = fresh()
    before = pickle.dumps(model.get_params())
    model.fit(*CLOUD)
    assert pickle.dumps(model.get_params()) == before


def test_predict_proba_ranks_as_decision_function(fitted):
    scores, proba = fitted.decision_function(OTHER[0]), fitted.predict_proba(OTHER[0])
    assert np.array_equal(np.argsort(scores, axis=1), np.argsort(proba, axis=1))
    assert np.array_equal(proba.argmax(axis=1), fitted.predict(OTHER[0]))


def test_read_only_and_other_dtypes_of_points(tmp_path, expected):
    points, labels = CLOUD
    np.save(tmp_path / "points.npy", points)
    read_only = np.load(tmp_path / "points.npy", mmap_mode="r")
    assert np.array_equal(fresh().fit(read_only, labels).predict(read_only), expected)
    assert np.array_equal(fresh().fit(points.astype(np.float32), labels.astype(np.int32)).predict(points), expected)
    centimetres = np.round(points * 100)
    for dtype in (np.int64, np.int32):
        assert fresh().fit(centimetres.astype(dtype), labels).predict(centimetres.astype(dtype)).shape == (len(points),)


def test_negative_coordinates(expected):
    points, labels = CLOUD
    shifted = points - points.max(axis=0) - 1.0
    # features are translation invariant; the stacking folds are drawn from the coordinates
    # (the same point keeps its fold in any cloud), so the context learners differ a little
    agreement = (fresh().fit(shifted, labels).predict(shifted) == expected).mean()
    assert agreement > 0.95, agreement


def test_integral_float_labels_and_a_column_of_labels(expected):
    points, labels = CLOUD
    assert np.array_equal(fresh().fit(points, labels.astype(np.float64)).predict(points), expected)
    with pytest.warns(UserWarning, match="column-vector"):
        column = fresh().fit(points, labels[:, None])
    assert np.array_equal(column.predict(points), expected)


@pytest.mark.parametrize("points, match", [
    (np.zeros((10, 3), dtype=object), "numeric"),
    (np.array([[0.0, np.nan, 0.0]] * 10), "NaN or inf"),
    (np.array([[0.0, np.inf, 0.0]] * 10), "NaN or inf"),
    (np.zeros((10, 2)), "shape"),
    (np.zeros(3), "Reshape"),
    (np.zeros((10, 3, 1)), "shape"),
    (np.zeros((10, 3), dtype=complex), "Complex"),
])
def test_bad_points_are_refused(fitted, points, match):
    with pytest.raises(ValueError, match=match):
        fresh().fit(points, np.zeros(len(points), np.int64))
    with pytest.raises(ValueError, match=match):
        fitted.predict(points)


@pytest.mark.parametrize("labels, match", [
    (None, "requires y"),
    (np.full(600, 0.5), "continuous"),
    (np.array(["a"] * 600), "Unknown label type"),
    (np.full(600, 256), r"\[0, 255\]"),
    (np.full(600, -1), r"\[0, 255\]"),
    (np.zeros((600, 2), np.int64), "1d array"),
])
def test_bad_labels_are_refused(labels, match):
    with pytest.raises(ValueError, match=match):
        fresh().fit(CLOUD[0], labels)


def test_partial_fit_refuses_points_of_another_shape():
    points, labels = CLOUD
    model = fresh().partial_fit(points, labels, classes=np.arange(5))
    with pytest.raises(ValueError, match="shape"):
        model.partial_fit(points[:, :2], labels)


@pytest.mark.parametrize("param, value, error, match", [
    ("bits", 17, ValueError, r"bits must be in \[0, 16\]"),
    ("bits", 2.0, TypeError, "bits must be an int"),
    ("bits", True, TypeError, "bits must be an int"),
    ("hamming_radius", -1, ValueError, "hamming_radius"),
    ("folds", 1, ValueError, "folds must be >= 2"),
    ("local", "tree", ValueError, "local must be one of 'svm'"),
    ("features", "all", ValueError, "features must be one of 'paper'"),
    ("stacked", 1, TypeError, "stacked must be a bool"),
    ("context_radii", 1.0, TypeError, "context_radii must be a tuple or list"),
    ("context_radii", (1.0, -2.0), ValueError, "a context_radii entry must be a finite number > 0"),
    ("context_with_features", "yes", TypeError, "context_with_features must be a bool"),
    ("final", "tree", ValueError, "final must be one of 'svm', 'logistic'"),
    ("C", 0.0, ValueError, "C must be a finite number > 0"),
    ("final_C", float("nan"), ValueError, "final_C must be a finite number > 0"),
    ("online_alpha", "0.1", TypeError, "online_alpha must be a float"),
    ("final_alpha", -1e-3, ValueError, "final_alpha"),
    ("knn_k", 0, ValueError, "knn_k must be >= 1"),
    ("min_code_points", 0, ValueError, "min_code_points must be >= 1"),
    ("learner_rows", 0, ValueError, "learner_rows must be >= 1"),
    ("learner_rows", 1000.0, TypeError, "learner_rows must be an int"),
    ("learner_passes", 0, ValueError, "learner_passes must be >= 1"),
    ("class_weight", {0: 1.0}, ValueError, "class_weight must be one of None, 'balanced'"),
    ("random_state", -1, ValueError, "random_state must be >= 0"),
    ("random_state", np.random.RandomState(0), TypeError, "random_state must be an int"),
    ("n_jobs", 0, ValueError, "n_jobs must be >= 1"),
])
def test_every_parameter_is_validated(param, value, error, match):
    model = fresh().set_params(**{param: value})
    with pytest.raises(error, match=match):
        model.validate_params()
    with pytest.raises(error, match=match):
        model.fit(*CLOUD)
    with pytest.raises(error, match=match):
        model.partial_fit(*CLOUD, classes=np.arange(5))


def test_the_defaults_and_numpy_scalars_are_valid():
    StackedLSHClassifier().validate_params()
    StackedLSHClassifier(bits=np.int64(3), C=np.float32(0.5), stacked=np.bool_(False), context_radii=[1.0, 2]).validate_params()


def test_no_private_scikit_learn_imports():
    root = pathlib.Path(__file__).resolve().parents[2]
    private = re.compile(r"^\s*(from\s+sklearn(\.\w+)*\._\w*|import\s+sklearn(\.\w+)*\._\w*|from\s+sklearn[\w.]*\s+import\s+.*\b_\w+)", re.M)
    found = [
        f"{path.relative_to(root)}: {m.group(0).strip()}"
        for path in root.rglob("*.py")
        if not any(part.startswith(".") or part in ("node_modules", "build") for part in path.relative_to(root).parts)
        for m in private.finditer(path.read_text(errors="replace"))
    ]
    assert found == []
