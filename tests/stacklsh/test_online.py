"""One online method: ``partial_fit`` learns exactly as a fleet's learners do."""

import numpy as np
import pytest

from stacklsh import parts
from stacklsh.classes import UNLABELLED
from stacklsh.model import StackedLSHClassifier
from stacklsh.online import CodeLearners, ContextLearner, point_folds
from stacklsh.synthetic import street_scene

PARAMS = dict(bits=4, folds=3, min_code_points=50)


def clouds(n=3, size=6000):
    for seed in range(n):
        points, labels = street_scene(size, seed=300 + seed)
        labels = labels.astype(np.int64)
        labels[::7] = UNLABELLED  # geometry-only points travel too
        yield points, labels


def test_partial_fit_is_the_fleets_online_method_with_one_shard():
    online = StackedLSHClassifier(**PARAMS)
    for points, labels in clouds():
        online.partial_fit(points, labels, classes=np.arange(5))

    # the same clouds the way a fleet takes them: the hasher's rows and context rows from the
    # model it holds (the one before the cloud; none before the first), one shard's learners,
    # the context learner, and the assembly of the parts
    model = StackedLSHClassifier(**PARAMS)
    codes = context = encoding = None
    for points, labels in clouds():
        F = model.compute_features(points)[0]
        if encoding is None:
            model.classes_ = np.arange(5)
            encoding = model.init_encoding(F).encoding()
            codes, context = CodeLearners(encoding), ContextLearner(encoding)
        coder = parts.model_from_encoding(encoding) if not hasattr(model, "table_") else model
        rows = coder.training_rows(points, labels, point_features=F)
        y = labels[rows.labelled]
        context_rows = model.context_rows(points, rows).astype(np.float32) if hasattr(model, "table_") else None
        codes.learn(rows.codes[rows.labelled], rows.X[rows.labelled], y, rows.folds[rows.labelled])
        if context_rows is not None:
            context.learn(context_rows, y)
        model = parts.model_from_encoding(encoding).serve_parts({0: codes.part()}, context.part())

    assert online.encoding().id == encoding.id
    assert online.points_learned_ == model.points_learned_ == sum(int((l != UNLABELLED).sum()) for _, l in clouds())
    np.testing.assert_array_equal(online.slot_of_code_, model.slot_of_code_)
    np.testing.assert_array_equal(online.table_.coef_, model.table_.coef_)
    np.testing.assert_array_equal(online.final_coef_, model.final_coef_)
    test_points, _ = street_scene(4000, seed=9)
    np.testing.assert_array_equal(online.predict(test_points), model.predict(test_points))


def test_fit_and_partial_fit_draw_folds_from_the_points_themselves():
    points, labels = street_scene(4000, seed=3)
    model = StackedLSHClassifier(**PARAMS).fit(points, labels)
    rows = model.training_rows(points, labels)
    np.testing.assert_array_equal(rows.folds, point_folds(points, PARAMS["folds"], model.random_state))
    # a point keeps its fold in another cloud, in another order
    shuffled = np.random.default_rng(0).permutation(len(points))
    np.testing.assert_array_equal(model.training_rows(points[shuffled], labels[shuffled]).folds, rows.folds[shuffled])


def test_partial_fit_goes_on_from_a_batch_fit():
    points, labels = street_scene(6000, seed=4)
    model = StackedLSHClassifier(**PARAMS).fit(points, labels)
    test_points, test_labels = street_scene(4000, seed=6)
    batch = (model.predict(test_points) == test_labels).mean()
    more, more_labels = street_scene(6000, seed=5)
    model.partial_fit(more, more_labels)
    assert model.points_learned_ == len(labels) + len(more_labels)
    # from the batch solution, not from zeros: one more cloud does not undo the fit, which a
    # model that learned that cloud alone, online, is far below
    after = (model.predict(test_points) == test_labels).mean()
    alone = StackedLSHClassifier(**PARAMS).partial_fit(more, more_labels, classes=model.classes_)
    assert after > batch - 0.01
    assert after > (alone.predict(test_points) == test_labels).mean() + 0.02


def test_partial_fit_refuses_tables_it_cannot_learn_online():
    import pytest

    points, labels = street_scene(2000, seed=1)
    with pytest.raises(ValueError, match="linear local learners"):
        StackedLSHClassifier(local="knn", **PARAMS).partial_fit(points, labels, classes=np.arange(5))


def test_a_fleet_model_without_its_context_part_saves_and_loads():
    from stacklsh.snapshot import model_from_bytes, model_to_bytes

    points, labels = street_scene(4000, seed=8)
    model = StackedLSHClassifier(**PARAMS)
    model.classes_ = np.arange(5)
    encoding = model.init_encoding(model.compute_features(points)[0]).encoding()
    codes = CodeLearners(encoding)
    rows = model.training_rows(points, labels)
    codes.learn(rows.codes, rows.X, labels.astype(np.int64), rows.folds)
    local_only = parts.assemble(encoding, {0: codes.part()})[0]
    assert local_only.stacked and not local_only.serves_stacked
    loaded = model_from_bytes(model_to_bytes(local_only))
    assert not loaded.serves_stacked
    np.testing.assert_array_equal(loaded.predict(points), local_only.predict(points))


def _rows_with_bad_values(rng, n, k, nan_at=(), inf_at=(), far_at=()):
    X = rng.uniform(-1, 1, (n, k)).astype(np.float32)
    for at, value in ((nan_at, np.nan), (inf_at, np.inf), (far_at, 5.0)):
        for i, j in at:
            X[i, j] = value
    return X


def test_rows_outside_counts_the_rows_numpy_finds_outside_or_not_finite():
    from stacklsh.arrays import rows_outside

    rng = np.random.default_rng(0)
    lo, hi = np.full(7, -1.0, np.float32), np.full(7, 1.0, np.float32)
    X = _rows_with_bad_values(rng, 200, 7, nan_at=[(3, 0), (3, 6)], inf_at=[(10, 2)], far_at=[(50, 6), (199, 1)])
    X[20] = hi  # on the bounds is inside
    X[21] = lo
    expected = int((~((X >= lo) & (X <= hi)).all(axis=1)).sum())
    assert rows_outside(X, lo, hi) == expected == 4
    assert rows_outside(X[[20, 21, 0]], lo, hi) == 0
    # the other dtypes a message may carry, and a view that is not contiguous
    assert rows_outside(X.astype(np.float16), lo, hi) == rows_outside(X.astype(np.float64), lo, hi) == 4
    assert rows_outside(np.asfortranarray(X), lo, hi) == 4


def test_all_finite_is_the_same_below_and_above_the_size_that_goes_parallel():
    from stacklsh.arrays import PARALLEL_FROM, all_finite

    for n in (PARALLEL_FROM // 8 - 1, PARALLEL_FROM // 8 + 1):  # rows of 8 values
        X = np.ones((n, 8), np.float32)
        assert all_finite(X)
        X[n // 2, 3] = -np.inf
        assert not all_finite(X)


def test_a_learner_refuses_rows_with_nan_or_out_of_their_bounds_by_reason():
    import pytest

    from stacklsh.online import RowsRefused, row_bounds

    model = StackedLSHClassifier(**PARAMS)
    model.classes_ = np.arange(5)
    learners = CodeLearners(model.init_encoding(model.compute_features(street_scene(2000, seed=1)[0])[0]).encoding())
    lo, hi = row_bounds(learners.encoding)
    X = np.random.default_rng(1).uniform(lo, hi, size=(40, len(lo))).astype(np.float32)
    y, folds = np.zeros(40, np.int64), np.zeros(40, np.int64)
    learners.check(0, X, y, folds)  # within the bounds: taken
    for bad, reason in ((np.nan, "nan"), (np.inf, "nan"), (lo[2] - 1.0, "out_of_range")):
        rows = X.copy()
        rows[17, 2] = bad
        with pytest.raises(RowsRefused) as refused:
            learners.learn(0, rows, y, folds)
        assert refused.value.reason == reason


def test_a_learned_clouds_features_and_context_rows_are_the_same_from_one_shared_grid_cache():
    model = StackedLSHClassifier(**PARAMS, C=0.001)
    points, labels = street_scene(8000, seed=310)
    model.fit(points, labels)
    cloud, cloud_labels = street_scene(5000, seed=311)
    order, grids = model.voxel_ordered_grids(cloud)
    assert np.array_equal(np.sort(order), np.arange(len(cloud)))
    ordered = cloud[order]
    F = model.compute_features(ordered, grids=grids)[0]
    assert np.array_equal(F, model.compute_features(ordered)[0])
    rows = model.training_rows(ordered, cloud_labels[order], point_features=F)
    assert np.array_equal(model.context_rows(ordered, rows, grids=grids), model.context_rows(ordered, rows))
    with pytest.raises(ValueError, match="grid cache holds 5000 points, the cloud 10"):
        model.compute_features(ordered[:10], grids=grids)
    with pytest.raises(ValueError, match="grid cache holds 5000 points"):
        model.context_rows(ordered[:10], rows, grids=grids)
