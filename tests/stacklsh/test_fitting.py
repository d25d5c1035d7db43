"""The batch fit (stacklsh.fitting) through StackedLSHClassifier.fit_clouds: one model from
several clouds, each cloud's features and context computed within it. The thinning and the
encoding sample on their own: test_sampling.py."""

import numpy as np
import pytest

import stacklsh.stacked as model_module
from stacklsh import StackedLSHClassifier
from stacklsh.classes import UNLABELLED
from stacklsh.features import compute_features
from stacklsh.featureset import FeatureConfig
from stacklsh.synthetic import street_scene


def _params(**extra):
    return {"bits": 3, "folds": 2, "features": "paper", "local": "knn", "n_jobs": 1, **extra}  # k-NN: fast fits


@pytest.fixture(scope="module")
def two_streets():
    """Two streets on the same ground (they overlap in space), a third of each geometry only."""
    clouds = []
    for seed in (1, 2):
        points, labels = street_scene(3000, seed=seed)
        labels = labels.copy()
        labels[::3] = UNLABELLED
        clouds.append((points.astype(np.float64), labels))
    return clouds


def test_fit_is_fit_clouds_of_one_cloud(two_streets):
    points, labels = two_streets[0]
    test_points, _ = street_scene(2000, seed=9)
    one = StackedLSHClassifier(**_params()).fit(points, labels)
    many = StackedLSHClassifier(**_params()).fit_clouds([(points, labels)])
    np.testing.assert_array_equal(one.decision_function(test_points), many.decision_function(test_points))
    np.testing.assert_array_equal(one.feature_mean_, many.feature_mean_)
    # precomputed features, as a third element, give the same model and stay untouched
    F = compute_features(points, FeatureConfig.named("paper"))[0]
    kept = F.copy()
    given = StackedLSHClassifier(**_params()).fit_clouds([(points, labels, F)])
    np.testing.assert_array_equal(F, kept)
    np.testing.assert_array_equal(one.decision_function(test_points), given.decision_function(test_points))


def test_two_clouds_keep_their_features_apart(two_streets, monkeypatch):
    (a, la), (b, lb) = two_streets
    # k-NN keeps its training rows: they must be each cloud's own features, not those of the
    # two streets merged into one (they overlap: merged, every spin image would change)
    model = StackedLSHClassifier(**_params(stacked=False)).fit_clouds([(a, la), (b, lb)])
    config = FeatureConfig.named("paper")
    own = np.concatenate([compute_features(a, config)[0][la != UNLABELLED], compute_features(b, config)[0][lb != UNLABELLED]])
    expected = (own - model.feature_mean_.astype(np.float32)) * (1.0 / model.feature_scale_).astype(np.float32)
    np.testing.assert_array_equal(model.table_.X_, expected)
    merged = compute_features(np.concatenate([a, b]), config)[0][np.concatenate([la, lb]) != UNLABELLED]
    assert not np.allclose(merged, own, atol=1e-3)  # the test would see a merge
    # the stacked model: features and context rows each within one cloud, in both passes
    sizes = []
    context = model_module.context_features
    monkeypatch.setattr(model_module, "context_features", lambda points, *args, **kw: sizes.append(("context", len(points))) or context(points, *args, **kw))
    features = StackedLSHClassifier.compute_features
    monkeypatch.setattr(StackedLSHClassifier, "compute_features", lambda self, points, **kw: sizes.append(("features", len(points))) or features(self, points, **kw))
    StackedLSHClassifier(**_params()).fit_clouds([(a, la), (b, lb)])
    assert sizes == [("features", 3000)] * 2 + [("features", 3000), ("context", 3000)] * 2


def test_several_clouds_draw_their_encoding_across_every_cloud(two_streets):
    (a, la), (b, lb) = two_streets
    config = FeatureConfig.named("paper")
    both = np.concatenate([compute_features(a, config)[0], compute_features(b, config)[0]])
    model = StackedLSHClassifier(**_params()).fit_clouds(two_streets, encoding_points=10_000)  # every point
    np.testing.assert_allclose(model.feature_mean_, both.mean(axis=0), atol=1e-5)
    sampled = StackedLSHClassifier(**_params()).fit_clouds(two_streets, encoding_points=1500)
    again = StackedLSHClassifier(**_params()).fit_clouds(two_streets, encoding_points=1500)
    np.testing.assert_array_equal(sampled.feature_mean_, again.feature_mean_)  # deterministic
    np.testing.assert_allclose(sampled.feature_mean_, both.mean(axis=0), atol=0.05)


def test_max_points_thins_the_big_classes_and_keeps_every_class(two_streets):
    labelled = np.concatenate([lb[lb != UNLABELLED] for _, lb in two_streets])
    counts = np.bincount(labelled, minlength=5)
    steps = []
    model = StackedLSHClassifier(**_params()).fit_clouds(two_streets, max_points=1000, on_step=lambda s, i: steps.append((s, i)))
    assert model.points_learned_ == model.class_counts_.sum() <= 1000
    assert (model.class_counts_ > 0).all()
    # each class keeps min(its points, q), q as high as the cap allows: the rare ones whole
    q = model.class_counts_.max()
    np.testing.assert_array_equal(model.class_counts_, np.minimum(counts, q))
    assert np.minimum(counts, q + 1).sum() > 1000 and (model.class_counts_ == counts).any()
    assert steps == [("features", 0), ("features", 1), ("local", None), ("context", 0), ("context", 1), ("final", None)]
    again = StackedLSHClassifier(**_params()).fit_clouds(two_streets, max_points=1000)
    test_points, _ = street_scene(1000, seed=9)
    np.testing.assert_array_equal(model.decision_function(test_points), again.decision_function(test_points))
    # a cap above the labelled points changes nothing
    whole = StackedLSHClassifier(**_params()).fit_clouds(two_streets)
    capped = StackedLSHClassifier(**_params()).fit_clouds(two_streets, max_points=len(labelled))
    np.testing.assert_array_equal(whole.decision_function(test_points), capped.decision_function(test_points))


class _Changing:
    """A lazy sequence of clouds whose second reading of cloud 1 is shorter."""

    def __init__(self, clouds):
        self.clouds, self.reads = clouds, [0] * len(clouds)

    def __len__(self):
        return len(self.clouds)

    def __getitem__(self, i):
        self.reads[i] += 1
        points, labels = self.clouds[i]
        return (points[:-10], labels[:-10]) if i == 1 and self.reads[i] > 1 else (points, labels)


def test_bad_clouds_are_named(two_streets):
    (a, la), (b, lb) = two_streets
    with pytest.raises(ValueError, match="no cloud to fit on"):
        StackedLSHClassifier(**_params()).fit_clouds([])
    with pytest.raises(TypeError, match="clouds must be a sequence"):
        StackedLSHClassifier(**_params()).fit_clouds(iter(two_streets))
    with pytest.raises(ValueError, match="cloud 1: 2990 points in the second pass, 3000 in the first"):
        StackedLSHClassifier(**_params()).fit_clouds(_Changing(two_streets))
    with pytest.raises(ValueError, match="cloud 1: labels must have shape"):
        StackedLSHClassifier(**_params()).fit_clouds([(a, la), (b, lb[:-1])])
    with pytest.raises(ValueError, match="no labelled point to train on"):
        StackedLSHClassifier(**_params()).fit_clouds([(a, np.full(len(a), 255)), (b, np.full(len(b), 255))])
    with pytest.raises(ValueError, match="max_points must be an int >= 1"):
        StackedLSHClassifier(**_params()).fit_clouds(two_streets, max_points=0)
    # a cloud without labelled points shapes the encoding but is not read again
    lazy = _Changing([(a, la), (b, np.full(len(b), 255))])
    StackedLSHClassifier(**_params()).fit_clouds(lazy)
    assert lazy.reads == [2, 1]


def test_a_clouds_part_from_its_pieces_is_the_part_of_the_cloud_whole():
    """`cloud_part` of pieces of a cloud (a file's tiles, each numbering its points as the file
    does), merged, is `cloud_part` of the cloud: the rows a worker sends per tile add up."""
    import numpy as np

    from stacklsh.configs import model_for
    from stacklsh.fitting import cloud_part, merge_parts

    rng = np.random.default_rng(5)
    points = rng.uniform(0, 50, (3000, 3))
    labels = rng.integers(0, 4, 3000).astype(np.uint8)
    labels[::7] = 255
    F = rng.standard_normal((3000, 6)).astype(np.float32)
    model = model_for("stacked-lsh-svm", 4, "compact", folds=3)
    whole = cloud_part(model, 2, points, labels, F, cap=400, sample_size=500)
    pieces = [np.arange(0, 1000), np.arange(1000, 2200), np.arange(2200, 3000)]
    parts = [cloud_part(model, 2, points[r], labels[r], F[r], cap=400, sample_size=500, rows=r) for r in pieces]
    merged = merge_parts(model, 2, parts, 3000, cap=400, sample_size=500)
    for name in ("index", "F", "labels", "folds", "seen", "sample_index", "sample_F"):
        assert np.array_equal(getattr(whole, name), getattr(merged, name)), name
    assert whole.size == merged.size == 3000 and len(whole.index) < (labels != 255).sum()


def test_the_final_classifier_solves_on_the_context_rows_it_keeps_alone(two_streets, monkeypatch):
    import stacklsh.fitting as fitting

    # a bound every class passes: the rows the solver would thin away are never kept, and the
    # model is the one whose second pass keeps every row for the solver to thin
    monkeypatch.setattr(fitting, "FINAL_CLASS_ROWS", 150)
    made = []
    real = fitting.CloudsFit.second_pass
    monkeypatch.setattr(fitting.CloudsFit, "second_pass", lambda self, solved=None: made.append(real(self, solved)) or made[-1])
    kept_alone = StackedLSHClassifier(**_params()).fit_clouds(two_streets)
    monkeypatch.setattr(fitting, "final_rows", lambda model, y: (None, None))
    every_row = StackedLSHClassifier(**_params()).fit_clouds(two_streets)
    assert len(made[0]) < len(made[1]) / 2 and len(made[1]) == every_row.points_learned_
    np.testing.assert_array_equal(kept_alone.final_coef_, every_row.final_coef_)
    np.testing.assert_array_equal(kept_alone.final_intercept_, every_row.final_intercept_)
    np.testing.assert_allclose(kept_alone.context_moments_, every_row.context_moments_, rtol=1e-12)  # every row's, summed cloud by cloud
    assert kept_alone.context_moments_[0, 0] == every_row.points_learned_
    test_points, _ = street_scene(2000, seed=9)
    np.testing.assert_array_equal(kept_alone.predict(test_points), every_row.predict(test_points))
