"""The estimator's input checks (stacklsh.checks): clouds and labels, parameters, counts.
The estimator's own use of them: test_estimator_checks.py."""

from types import SimpleNamespace

import numpy as np
import pytest

from stacklsh.checks import check_cloud, check_count, check_int, check_int_or_auto, check_option, check_positive


def test_a_cloud_comes_back_as_float64_and_its_labels_as_int64():
    points, labels = check_cloud(np.zeros((4, 3), np.float32), np.array([0.0, 1.0, 2.0, 255.0]))
    assert points.dtype == np.float64 and labels.dtype == np.int64 and labels.tolist() == [0, 1, 2, 255]
    assert check_cloud(np.zeros((4, 3)))[1] is None


@pytest.mark.parametrize(
    "points, labels, match",
    [
        (np.zeros((0, 3)), np.zeros(0), "empty"),
        (np.zeros((4, 2)), np.zeros(4), "minimum of 3"),
        (np.zeros(3), np.zeros(1), "Reshape"),
        (np.zeros((4, 3), complex), np.zeros(4), "Complex"),
        (np.zeros((4, 3)), None, "requires y"),
        (np.zeros((4, 3)), np.zeros(3), r"labels must have shape \(4,\)"),
        (np.zeros((4, 3)), np.full(4, 0.5), "continuous"),
        (np.zeros((4, 3)), np.full(4, 256), r"\[0, 255\]"),
        (np.zeros((4, 3)), np.array(["a"] * 4), "Unknown label type"),
    ],
)
def test_a_bad_cloud_or_bad_labels_are_refused_with_the_reason(points, labels, match):
    with pytest.raises(ValueError, match=match):
        check_cloud(points, labels)


def test_parameters_are_refused_by_type_then_by_value():
    model = SimpleNamespace(bits="auto", folds=True, n_jobs=0, local="tree", class_weight=None)
    check_int_or_auto(model, "bits", 0, 16)
    check_option(model, "class_weight", (None, "balanced"))
    with pytest.raises(TypeError, match="folds must be an int"):
        check_int(model, "folds", 2)
    with pytest.raises(ValueError, match="n_jobs must be >= 1"):
        check_int(model, "n_jobs", 1)
    with pytest.raises(ValueError, match="local must be one of 'svm', 'knn'"):
        check_option(model, "local", ("svm", "knn"))
    model.bits = "Auto"
    with pytest.raises(ValueError, match="or exactly 'auto'"):
        check_int_or_auto(model, "bits", 0, 16)
    with pytest.raises(TypeError, match="C must be a float"):
        check_positive("C", "1")
    with pytest.raises(ValueError, match="finite number > 0"):
        check_positive("C", float("inf"))


@pytest.mark.parametrize("value", [0, -1, 1.5, True, "3"])
def test_a_count_is_an_int_of_at_least_one(value):
    check_count("max_points", 1)
    with pytest.raises(ValueError, match="max_points must be an int >= 1 or None"):
        check_count("max_points", value, or_none=True)
    with pytest.raises(ValueError, match="encoding_points must be an int >= 1, got"):
        check_count("encoding_points", None)
