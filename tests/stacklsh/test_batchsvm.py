"""The batch SVM solver: liblinear's problem, its answer, in bulk and on threads."""

from types import SimpleNamespace

import numpy as np
import pytest

from stacklsh import batchsvm
from stacklsh.batchsvm import _buckets, class_weights, fit_svms, thin_groups
from stacklsh.fitting import _fit_final

RNG = np.random.default_rng(0)


def blobs(n, classes, d, spread, seed):
    """``classes`` Gaussian blobs in ``d`` dimensions, centres 4 apart on the axes."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, classes, n)
    centres = 4.0 * np.eye(classes, d)
    return (centres[y] + spread * rng.standard_normal((n, d))).astype(np.float32), y


def one_group(n):
    return np.array([0, n]), np.arange(n)


def primal(w, b, X, sign, C):
    """liblinear's objective of one class: the intercept a feature of 1, regularised."""
    hinge = np.maximum(0.0, 1.0 - sign * (X.astype(np.float64) @ w + b))
    return 0.5 * (w @ w + b * b) + C * (hinge**2).sum()


@pytest.mark.parametrize("C", [0.01, 1.0])
def test_reaches_liblinears_solution(C):
    from sklearn.svm import LinearSVC

    X, y = blobs(3000, 4, 10, 1.2, seed=1)
    ref = LinearSVC(C=C, dual=True, tol=1e-6, max_iter=100_000).fit(X, y)
    # solved far enough, the same minimum, to a ten-thousandth
    coef, intercept, seen = fit_svms(X, y, *one_group(len(y)), 4, C, tol=1e-3, max_epochs=5000)
    for k in range(4):
        sign = np.where(y == k, 1.0, -1.0)
        ours, theirs = primal(coef[0, 0, k], intercept[0, 0, k], X, sign, C), primal(ref.coef_[k], ref.intercept_[k], X, sign, C)
        assert ours <= theirs * 1.0001 + 1e-6
    assert seen[0, 0] == len(y)
    # within the default pass budget (short of the minimum at a large C), liblinear's accuracy
    # on new points, to half a percent
    coef, intercept, _ = fit_svms(X, y, *one_group(len(y)), 4, C)
    X_test, y_test = blobs(3000, 4, 10, 1.2, seed=2)
    accuracy = ((X_test @ coef[0, 0].T + intercept[0, 0]).argmax(axis=1) == y_test).mean()
    assert accuracy >= (ref.predict(X_test) == y_test).mean() - 0.005


def test_separable_classes_are_separated():
    X, y = blobs(2000, 3, 6, 0.3, seed=3)
    coef, intercept, _ = fit_svms(X, y, *one_group(len(y)), 3, 1.0)
    assert ((X @ coef[0, 0].T + intercept[0, 0]).argmax(axis=1) == y).all()


def test_absent_lone_and_pairs_of_classes():
    X, y = blobs(600, 3, 5, 0.5, seed=4)
    y = np.where(y == 1, 2, y)  # classes 0 and 2 of 5: a pair
    lone = np.flatnonzero(y == 2)
    starts = np.array([0, len(y), len(y) + len(lone)])
    rows = np.concatenate([np.arange(len(y)), lone])
    coef, intercept, seen = fit_svms(X, y, starts, rows, 5, 0.1, absent=-10.0, tol=1e-3)
    coef, intercept, seen = coef[:, 0], intercept[:, 0], seen[:, 0]
    for c in (1, 3, 4):  # absent: zero weights, the absent intercept
        assert not coef[:, c].any() and (intercept[:, c] == -10.0).all()
    # a pair is liblinear's binary problem: one vector, and its opposite
    np.testing.assert_allclose(coef[0, 0], -coef[0, 2], atol=2e-3)
    assert intercept[0, 0] == pytest.approx(-intercept[0, 2], abs=2e-3)
    # one class alone: "surely this one", no weights
    assert not coef[1].any() and intercept[1, 2] == 1.0 and intercept[1, 0] == -10.0
    assert seen.tolist() == [len(y), len(lone)]


def test_fold_learners_learn_their_groups_rows_outside_the_fold():
    X, y = blobs(900, 3, 5, 1.0, seed=5)
    folds = RNG.integers(0, 3, len(y))
    starts, rows = np.array([0, 500, 900]), np.arange(900)
    coef, intercept, seen = fit_svms(X, y, starts, rows, 3, 0.1, row_fold=folds, n_folds=3, tol=1e-3)
    for g, members in enumerate((rows[:500], rows[500:])):
        assert seen[g].tolist() == [(folds[members] != f).sum() for f in range(3)] + [len(members)]
        # a fold learner, started from the full one's answer, ends at the answer of its rows alone
        for f in range(3):
            own = members[folds[members] != f]
            alone = fit_svms(X, y, np.array([0, len(own)]), own, 3, 0.1, tol=1e-3)
            np.testing.assert_allclose(coef[g, f], alone[0][0, 0], atol=0.02)
            np.testing.assert_allclose(intercept[g, f], alone[1][0, 0], atol=0.02)
    with pytest.raises(ValueError, match="row_fold"):
        fit_svms(X, y, starts, rows, 3, 0.1, n_folds=3)


def test_the_answer_is_the_same_on_any_number_of_threads():
    X, y = blobs(1500, 5, 8, 1.5, seed=6)
    starts, rows = np.array([0, 700, 1100, 1500]), RNG.permutation(1500)
    folds = RNG.integers(0, 2, 1500)
    args = (X, y, starts, rows, 6, 0.05)
    for split in (False, True):
        one = fit_svms(*args, row_fold=folds, n_folds=2, n_threads=1, split_classes=split)
        for a, b in zip(one, fit_svms(*args, row_fold=folds, n_folds=2, n_threads=2, split_classes=split), strict=True):
            np.testing.assert_array_equal(a, b)


def test_thinning_keeps_small_classes_whole_and_weighs_the_sample_to_the_count():
    y = np.repeat([0, 1, 2], [5000, 300, 40])
    order = RNG.permutation(len(y))
    starts, rows = np.array([0, len(y), len(y) + 2000]), np.concatenate([order, order[:2000]])
    folds = RNG.integers(0, 3, len(y))
    kept_starts, kept, weights, seen = thin_groups(y, starts, rows, folds, 4, 3, 400, seed=0)
    for g in range(2):
        members, sample = rows[starts[g]:starts[g + 1]], kept[kept_starts[g]:kept_starts[g + 1]]
        assert np.isin(sample, members).all()
        counts, sampled = np.bincount(y[members], minlength=4), np.bincount(y[sample], minlength=4)
        for c in range(4):
            if counts[c] <= 400:  # under the bound: every row, weight 1
                assert sampled[c] == counts[c] and weights[g, c] == 1.0
            else:  # about the bound, weighed up to the count
                assert 300 < sampled[c] < 500 and weights[g, c] * sampled[c] == pytest.approx(counts[c])
        assert seen[g].tolist() == [(folds[members] != f).sum() for f in range(3)] + [len(members)]
    again = thin_groups(y, starts, rows, folds, 4, 3, 400, seed=0)
    assert all(np.array_equal(a, b) for a, b in zip(again, (kept_starts, kept, weights, seen), strict=True))
    assert not np.array_equal(thin_groups(y, starts, rows, folds, 4, 3, 400, seed=1)[1], kept)


def test_a_thinned_fit_labels_as_the_fit_of_every_row():
    # classes of 30,000 to 400 rows: a sample of 500 a class, unweighed, would be a balanced
    # problem, and label the test rows worse
    X, y = blobs(50_000, 4, 10, 2.0, seed=9)
    X, y = X[np.argsort(y, kind="stable")], np.sort(y)
    keep = np.concatenate([np.flatnonzero(y == c)[:n] for c, n in enumerate((30_000, 6000, 1500, 400))])
    X, y = X[keep], y[keep]
    X_test, y_test = X[::7], y[::7]
    folds = RNG.integers(0, 2, len(y))
    group = one_group(len(y))
    every = fit_svms(X, y, *group, 4, 0.01, row_fold=folds, n_folds=2)
    thinned = fit_svms(X, y, *group, 4, 0.01, row_fold=folds, n_folds=2, class_rows=500)
    for f in range(3):
        a, b = ((X_test @ fit[0][0, f].T + fit[1][0, f]).argmax(axis=1) for fit in (every, thinned))
        assert (b == y_test).mean() >= (a == y_test).mean() - 0.01
    np.testing.assert_array_equal(thinned[2], every[2])  # each learner stands for every row of its group
    with pytest.raises(ValueError, match="class_rows"):
        fit_svms(X, y, *group, 4, 0.01, class_rows=0)


@pytest.mark.parametrize("class_weight", [None, "balanced"])
def test_groups_thinned_before_the_solver_give_its_own_thinnings_answer(class_weight):
    X, y = blobs(6000, 3, 5, 1.5, seed=4)
    y = np.where(RNG.random(len(y)) < 0.6, 0, y)  # a large class 0
    order = RNG.permutation(len(y))
    starts, rows = np.array([0, len(y), len(y) + 2500]), np.concatenate([np.arange(len(y)), np.sort(order[:2500])])
    folds = RNG.integers(0, 2, len(y))
    solved = fit_svms(X, y, starts, rows, 4, 0.1, row_fold=folds, n_folds=2, class_weight=class_weight, class_rows=500)
    kept_starts, kept, weights, _ = thin_groups(y, starts, rows, folds, 4, 2, 500, seed=0)
    counts = np.zeros((2, 3, 4), np.int64)  # each learner's rows of each class, before the thinning
    for g in range(2):
        members = rows[starts[g]:starts[g + 1]]
        counts[g] = [np.bincount(y[members[folds[members] != f]], minlength=4) for f in range(2)] + [np.bincount(y[members], minlength=4)]
    given = fit_svms(X, y, kept_starts, kept, 4, 0.1, row_fold=folds, n_folds=2, class_weight=class_weight, thinned=(weights, counts))
    for a, b in zip(solved, given, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="not both"):
        fit_svms(X, y, kept_starts, kept, 4, 0.1, row_fold=folds, n_folds=2, thinned=(weights, counts), class_rows=500)
    with pytest.raises(ValueError, match="thinned groups need"):
        fit_svms(X, y, kept_starts, kept, 4, 0.1, row_fold=folds, n_folds=2, thinned=(weights, counts[:, :2]))


def test_buckets_balance_the_work_and_keep_every_item():
    costs = np.array([9.0, 1.0, 7.0, 3.0, 3.0, 5.0, 2.0])
    order, starts = _buckets(costs, 3)
    assert sorted(order.tolist()) == list(range(len(costs))) and len(starts) == 4
    loads = [costs[order[a:b]].sum() for a, b in zip(starts[:-1], starts[1:], strict=True)]
    assert max(loads) <= costs.sum() / 3 + costs.max() / 3 + 1e-9  # LPT's bound: within a third of the largest item of the ideal


def test_the_estimators_threads_reach_the_solvers(monkeypatch):
    from stacklsh.local import LinearTable

    asked = []
    real = batchsvm.fit_svms

    def spy(*args, **kwargs):
        asked.append(kwargs["n_threads"])
        return real(*args, **kwargs)

    monkeypatch.setattr("stacklsh.local.fit_svms", spy)
    monkeypatch.setattr("stacklsh.fitting.fit_svms", spy)
    X, y = blobs(400, 3, 4, 1.0, seed=7)
    codes = (X[:, 0] > 0).astype(np.int64)
    LinearTable(3, 2, n_jobs=1).fit(X, y, RNG.integers(0, 2, 400), codes, np.array([0]), np.array([0, 1]), 2)
    model = SimpleNamespace(final="svm", classes_=np.arange(3), final_C=0.1, class_weight=None, random_state=0, n_jobs=2, learner_passes=None)
    _fit_final(model, X, y)
    assert asked == [1, 2]


@pytest.mark.parametrize("passes, expected", [(None, [(30, 30), (30, None)]), (3, [(3, 2), (3, None)])])
def test_a_models_pass_budget_reaches_the_solvers(monkeypatch, passes, expected):
    from stacklsh import StackedLSH
    from stacklsh.synthetic import street_scene

    asked = []
    real = batchsvm.fit_svms

    def spy(*args, **kwargs):
        asked.append((kwargs["max_epochs"], kwargs.get("fold_epochs")))
        return real(*args, **kwargs)

    monkeypatch.setattr("stacklsh.local.fit_svms", spy)
    monkeypatch.setattr("stacklsh.fitting.fit_svms", spy)
    StackedLSH(bits=3, folds=2, features="compact", learner_passes=passes).fit(*street_scene(3000, seed=2))
    assert asked == expected  # the local table's (full, fold), then the final classifier's


def test_the_final_classifier_gives_an_absent_class_minus_ten():
    X, y = blobs(1200, 3, 6, 0.8, seed=8)
    model = SimpleNamespace(final="svm", classes_=np.arange(4), final_C=0.01, class_weight=None, random_state=0, n_jobs=2, learner_passes=None)
    _fit_final(model, X, y)
    assert model.final_coef_.shape == (4, 6) and model.final_coef_.dtype == np.float32
    assert model.final_intercept_[3] == -10.0 and not model.final_coef_[3].any()
    assert ((X @ model.final_coef_.T + model.final_intercept_).argmax(axis=1) == y).mean() > 0.97


def test_balanced_weights_are_scikit_learns_and_lift_the_small_class():
    from sklearn.utils.class_weight import compute_class_weight

    y = np.array([0] * 90 + [2] * 10)
    np.testing.assert_allclose(class_weights(y, 3, "balanced")[[0, 2]], compute_class_weight("balanced", classes=np.array([0, 2]), y=y))
    assert class_weights(y, 3, "balanced")[1] == 1.0 and (class_weights(y, 3, None) == 1.0).all()
    rng = np.random.default_rng(9)
    y = (rng.random(4000) < 0.1).astype(np.int64)
    X = (y[:, None] * 1.0 + rng.standard_normal((4000, 2))).astype(np.float32)
    recall = {}
    for weight in (None, "balanced"):
        coef, b, _ = fit_svms(X, y, *one_group(len(y)), 2, 0.1, class_weight=weight)
        recall[weight] = ((X @ coef[0, 0].T + b[0, 0]).argmax(axis=1)[y == 1] == 1).mean()
    assert recall["balanced"] > recall[None] + 0.2


def test_bad_input_is_refused():
    X, y = blobs(50, 2, 3, 1.0, seed=10)
    group = one_group(50)
    with pytest.raises(ValueError, match="class indices"):
        fit_svms(X, y + 5, *group, 2, 1.0)
    with pytest.raises(ValueError, match="C must be > 0"):
        fit_svms(X, y, *group, 2, 0.0)
    with pytest.raises(ValueError, match="n_threads"):
        fit_svms(X, y, *group, 2, 1.0, n_threads=0)
    with pytest.raises(ValueError, match="group rows"):
        fit_svms(X, y, np.array([0, 50]), np.arange(50) + 1, 2, 1.0)
    with pytest.raises(ValueError, match="group_starts"):
        fit_svms(X, y, np.array([0, 30, 20]), np.arange(20), 2, 1.0)
    with pytest.raises(ValueError, match="row folds"):
        fit_svms(X, y, *group, 2, 1.0, row_fold=np.full(50, 3), n_folds=2)
    with pytest.raises(ValueError, match="class_weight"):
        fit_svms(X, y, *group, 2, 1.0, class_weight="even")
