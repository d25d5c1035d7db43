"""bits="auto" and hamming_radius="auto": the code shape chosen by held-out information gain,
the simplest within one standard error of the best."""

import numpy as np
import pytest

from cli.info import format_description
from stacklsh import StackedLSHClassifier, load_model, save_model
from stacklsh.hashing import (
    AUTO_BITS,
    AUTO_RULE,
    ball_masks,
    code_shape_candidates,
    hash_codes,
    held_out_information_gain,
    information_gain,
    make_hyperplanes,
    one_standard_error_choice,
)
from stacklsh.parts import estimator_for
from stacklsh.snapshot import SnapshotError
from stacklsh.synthetic import street_scene

TRAIN = street_scene(12_000, seed=21)
TEST = street_scene(8_000, seed=22)


def _direct_gain(codes, labels, folds, bits, radius, n_classes, alpha=1.0):
    """The held-out gain row by row: each row's label under the Laplace-smoothed counts of
    the other folds' rows whose code lies in its code's ball; and its standard error, the
    rows' log-losses' standard deviation over sqrt(n)."""
    codes = codes & ((1 << bits) - 1)
    prior = np.bincount(labels, minlength=n_classes) / len(labels)
    entropy = -sum(p * np.log2(p) for p in prior if p > 0)
    masks = ball_masks(bits, radius)
    losses = np.empty(len(labels))
    for i in range(len(labels)):
        near = np.isin(codes, codes[i] ^ masks) & (folds != folds[i])
        counts = np.bincount(labels[near], minlength=n_classes)
        losses[i] = -np.log2((counts[labels[i]] + alpha) / (counts.sum() + alpha * n_classes))
    return entropy - losses.mean(), losses.std(ddof=1) / np.sqrt(len(losses))


def test_the_gain_is_the_row_by_row_held_out_gain():
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 1 << 5, 300)
    labels = (codes & 3) % 3
    noisy = rng.random(300) < 0.3
    labels[noisy] = rng.integers(0, 3, noisy.sum())
    folds = rng.integers(0, 4, 300)
    candidates = [(0, 0), (2, 0), (3, 1), (5, 0), (5, 2), (5, 5)]
    gains, stderr = held_out_information_gain(codes, labels, folds, candidates, n_classes=3, n_folds=4, return_stderr=True)
    assert np.array_equal(gains, held_out_information_gain(codes, labels, folds, candidates, n_classes=3, n_folds=4))
    for (b, h), g, e in zip(candidates, gains, stderr, strict=True):
        direct_gain, direct_stderr = _direct_gain(codes, labels, folds, b, h, 3)
        assert g == pytest.approx(direct_gain, abs=1e-9)
        assert e == pytest.approx(direct_stderr, abs=1e-9)
    assert stderr[0] > 0  # one cell: the rows of the rarer classes lose more


def test_labels_independent_of_the_codes_gain_nothing():
    rng = np.random.default_rng(1)
    codes = rng.integers(0, 1 << 8, 20_000)
    labels = rng.integers(0, 3, 20_000)
    folds = rng.integers(0, 5, 20_000)
    gains = held_out_information_gain(codes, labels, folds, [(b, h) for b in range(9) for h in range(min(b, 2) + 1)])
    assert gains.max() < 0.005  # nothing to gain; the smoothing of small cells costs a little
    assert gains.min() > -0.1
    assert abs(gains[0]) < 1e-3  # one cell: the smoothed prior, nearly H(y)


def test_a_code_that_separates_the_classes_gains_their_entropy():
    rng = np.random.default_rng(2)
    codes = rng.integers(0, 1 << 6, 10_000)
    labels = codes & 1  # bit 0 is the class
    folds = rng.integers(0, 5, 10_000)
    b1, b6, b6_ball = held_out_information_gain(codes, labels, folds, [(1, 0), (6, 0), (6, 1)])
    assert b1 == pytest.approx(1.0, abs=0.01)
    assert 0.9 < b6 < b1  # the noise bits cost a little: smaller cells
    # a radius-1 ball of 7 codes reaches across bit 0 once: 6/7 of its rows are of the class
    assert b6_ball == pytest.approx(1 + np.log2(6 / 7), abs=0.02)


def test_more_bits_eventually_lower_the_held_out_gain_on_noisy_data():
    rng = np.random.default_rng(3)
    X = rng.standard_normal((2000, 8)).astype(np.float32)
    labels = (X[:, 0] > 0).astype(np.int64)
    flip = rng.random(2000) < 0.2
    labels[flip] = 1 - labels[flip]
    folds = rng.integers(0, 5, 2000)
    codes = hash_codes(X, make_hyperplanes(8, 12, seed=0))
    bits = list(range(1, 13))
    held_out = held_out_information_gain(codes, labels, folds, [(b, 0) for b in bits])
    in_sample = [information_gain(codes & ((1 << b) - 1), labels, 2) for b in bits]
    assert all(a <= b + 1e-12 for a, b in zip(in_sample, in_sample[1:]))  # in sample, more bits never lose
    assert held_out.max() > 0.03
    assert held_out.argmax() < len(bits) - 3  # held out, the best b is well below 12
    assert held_out[-1] < held_out.max() - 0.03
    assert in_sample[-1] > held_out[-1] + 0.2  # in-sample gain at 12 bits is mostly noise


def test_one_standard_error_takes_the_simplest_within_one_se_of_the_best():
    gains = [0.10, 0.30, 0.36, 0.20, 0.38, 0.40, 0.39]
    stderr = [0.01, 0.01, 0.01, 0.01, 0.01, 0.02, 0.01]
    assert one_standard_error_choice(gains, stderr) == (5, 4)  # 0.38 >= 0.40 - 0.02; 0.36 is not
    assert one_standard_error_choice(gains, [0.0] * 7) == (5, 5)  # no noise: the argmax
    assert one_standard_error_choice(gains, [0.5] * 7) == (5, 0)  # all noise: the simplest
    assert one_standard_error_choice([0.2, 0.3, 0.3], [0.0] * 3) == (1, 1)  # a tie: the simpler
    with pytest.raises(ValueError, match="one non-zero length"):
        one_standard_error_choice([], [])
    with pytest.raises(ValueError, match=">= 0"):
        one_standard_error_choice([0.1, 0.2], [0.01, -0.01])


def test_a_flat_gain_curve_chooses_fewer_bits_than_its_argmax():
    rng = np.random.default_rng(4)
    codes = rng.integers(0, 1 << 6, 20_000)
    # bit 0 is the class, 25% of labels wrong; each other set bit takes 2% of the errors off:
    # a little to gain from more bits, and a little more lost to smaller cells
    flip = 0.25 - 0.02 * np.array([bin(c >> 1).count("1") for c in codes])
    labels = (codes & 1) ^ (rng.random(len(codes)) < flip)
    folds = rng.integers(0, 5, len(codes))
    gains, stderr = held_out_information_gain(codes, labels, folds, [(b, 0) for b in range(1, 7)], return_stderr=True)
    best, chosen = one_standard_error_choice(gains, stderr)
    assert best > 0 and gains[best] - gains.min() < stderr.min()  # flat: all within one SE
    assert chosen == 0  # the argmax is more bits, the rule takes one


def test_bad_gain_inputs_are_refused():
    with pytest.raises(ValueError, match="radius"):
        held_out_information_gain(np.zeros(4, int), np.zeros(4, int), np.zeros(4, int), [(2, 3)])
    with pytest.raises(ValueError, match="largest bits"):
        held_out_information_gain(np.full(4, 8), np.zeros(4, int), np.zeros(4, int), [(2, 0)])
    with pytest.raises(ValueError, match="no labelled row"):
        held_out_information_gain(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), [(2, 0)])


def test_hyperplanes_are_prefix_stable():
    big = make_hyperplanes(378, 16, seed=4)
    for b in range(1, 17):
        assert np.array_equal(make_hyperplanes(378, b, seed=4), big[:b])


def test_the_candidates():
    assert code_shape_candidates("auto", "auto") == [(b, h) for b in AUTO_BITS for h in range(min(3, b) + 1)]
    assert code_shape_candidates("auto", 5)[:2] == [(2, 5), (3, 5)]
    assert code_shape_candidates(0, "auto") == [(0, 0)]
    assert code_shape_candidates(8, 1) == [(8, 1)]


@pytest.fixture(scope="module")
def train_features():
    return StackedLSHClassifier().compute_features(TRAIN[0])[0]


@pytest.fixture(scope="module")
def test_features():
    return StackedLSHClassifier().compute_features(TEST[0])[0]


@pytest.fixture(scope="module")
def auto_model(train_features):
    # majority tables: count tables fit in a second whatever the shape chosen (many bits:
    # linear SVMs take most of a minute on this street)
    return StackedLSHClassifier(bits="auto", hamming_radius="auto", folds=3, local="majority").fit(*TRAIN, point_features=train_features)


@pytest.fixture(scope="module")
def svm_model(train_features):
    return StackedLSHClassifier(bits=4, hamming_radius="auto", folds=3).fit(*TRAIN, point_features=train_features)


def test_auto_fits_and_chooses_a_shape_in_range(auto_model, test_features):
    m = auto_model
    assert m.get_params()["bits"] == "auto" and m.get_params()["hamming_radius"] == "auto"
    assert m.bits_ in AUTO_BITS and 0 <= m.hamming_radius_ <= min(3, m.bits_)
    assert [(g["bits"], g["hamming_radius"]) for g in m.information_gains_] == code_shape_candidates("auto", "auto")
    gains = m.information_gains_
    best = max(gains, key=lambda g: g["gain_bits"])
    chosen = next(g for g in gains if (g["bits"], g["hamming_radius"]) == (m.bits_, m.hamming_radius_))
    assert [g["best"] for g in gains] == [g is best for g in gains]
    assert [g["chosen"] for g in gains] == [g is chosen for g in gains]
    assert all(g["stderr_bits"] > 0 for g in gains)
    # the one-standard-error rule: within one SE of the best, and nothing simpler is
    threshold = best["gain_bits"] - best["stderr_bits"]
    assert best["gain_bits"] >= chosen["gain_bits"] >= threshold and chosen["gain_bits"] > 0
    assert all(g["gain_bits"] < threshold for g in gains[: gains.index(chosen)])
    # the street's curve is flat near its top: the rule takes a smaller shape than the best
    assert (chosen["bits"], chosen["hamming_radius"]) < (best["bits"], best["hamming_radius"])
    assert m.hyperplanes_.shape == (m.bits_, m.n_point_features_)
    assert len(m.slot_of_code_) == 1 << m.bits_
    assert (m.predict(TEST[0], point_features=test_features) == TEST[1]).mean() > 0.7


def test_auto_is_the_model_of_the_ints_it_chose(auto_model, train_features, test_features):
    fixed = StackedLSHClassifier(bits=auto_model.bits_, hamming_radius=auto_model.hamming_radius_, folds=3, local="majority")
    fixed.fit(*TRAIN, point_features=train_features)
    assert np.array_equal(fixed.hyperplanes_, auto_model.hyperplanes_)
    assert np.array_equal(fixed.masks_, auto_model.masks_)
    assert np.array_equal(fixed.predict(TEST[0], point_features=test_features), auto_model.predict(TEST[0], point_features=test_features))
    # the encoding records the ints: the same encoding, the same id, as the fixed model's
    encoding = auto_model.encoding()
    assert encoding.params["bits"] == auto_model.bits_
    assert encoding.params["hamming_radius"] == auto_model.hamming_radius_
    assert encoding.id == fixed.encoding().id
    assert fixed.bits_ == fixed.bits and not hasattr(fixed, "information_gains_")


def test_an_auto_svm_model_labels_the_street(svm_model, test_features):
    assert svm_model.bits_ == 4 and svm_model.hamming_radius_ in range(5)
    assert [g["hamming_radius"] for g in svm_model.information_gains_] == [0, 1, 2, 3]
    assert (svm_model.predict(TEST[0], point_features=test_features) == TEST[1]).mean() > 0.8


def test_a_fleet_model_built_from_an_auto_encoding_labels_as_the_auto_model(svm_model, test_features):
    fleet = StackedLSHClassifier.from_encoding(svm_model.encoding())
    assert (fleet.bits, fleet.hamming_radius) == (svm_model.bits_, svm_model.hamming_radius_) == (fleet.bits_, fleet.hamming_radius_)
    assert fleet.encoding().id == svm_model.encoding().id
    fleet.serve_parts({0: svm_model.code_learners().part()}, svm_model.context_learner().part())
    agree = fleet.predict(TEST[0], point_features=test_features) == svm_model.predict(TEST[0], point_features=test_features)
    assert agree.mean() > 0.99


@pytest.mark.parametrize("which", ["auto_model", "svm_model"])
def test_an_auto_model_round_trips_through_a_snapshot(tmp_path, which, request, test_features):
    model = request.getfixturevalue(which)
    path = tmp_path / "auto.slh"
    save_model(model, path)
    loaded = load_model(path)
    assert loaded.get_params() == model.get_params()
    assert (loaded.bits_, loaded.hamming_radius_) == (model.bits_, model.hamming_radius_)
    assert loaded.information_gains_ == model.information_gains_
    assert np.array_equal(loaded.predict(TEST[0], point_features=test_features), model.predict(TEST[0], point_features=test_features))
    assert loaded.describe() == model.describe()


def test_a_snapshot_of_an_auto_model_without_its_choice_is_refused(auto_model):
    import msgpack

    from stacklsh.snapshot import model_from_bytes, model_to_bytes

    doc = msgpack.unpackb(model_to_bytes(auto_model))
    del doc["fitted"]["bits_"], doc["fitted"]["hamming_radius_"]
    with pytest.raises(SnapshotError, match="bits_ must be an int"):
        model_from_bytes(msgpack.packb(doc))


def test_describe_shows_the_choice_and_the_gains(auto_model, svm_model):
    doc = auto_model.describe()
    assert doc["method"]["bits"] == auto_model.bits_ and doc["method"]["hamming_radius"] == auto_model.hamming_radius_
    choice = doc["code_choice"]
    assert choice["bits"] == choice["hamming_radius"] == "auto"
    assert choice["by"] == "held-out information gain" and choice["rule"] == AUTO_RULE == "one standard error"
    assert choice["chosen"]["bits"] == auto_model.bits_ and choice["chosen"]["chosen"]
    assert choice["best"] == next(g for g in auto_model.information_gains_ if g["best"])
    assert choice["candidates"] == auto_model.information_gains_
    text = format_description(doc)
    chosen, best = choice["chosen"], choice["best"]
    assert (f"chosen by held-out information gain, one standard error rule: b={auto_model.bits_}, h={auto_model.hamming_radius_} "
            f"(gain {chosen['gain_bits']:.3f} +/- {chosen['stderr_bits']:.3f} bits; the best of {len(choice['candidates'])} candidates: "
            f"b={best['bits']}, h={best['hamming_radius']}, {best['gain_bits']:.3f} +/- {best['stderr_bits']:.3f} bits)") in text
    # at 4 bits a wider ball only loses: the best is chosen, and the line names no other
    chosen = svm_model.describe()["code_choice"]["chosen"]
    assert chosen["best"]
    assert f"b=4, h={chosen['hamming_radius']} (gain {chosen['gain_bits']:.3f} +/- {chosen['stderr_bits']:.3f} bits; the best of 4 candidates)" in format_description(svm_model.describe())
    before = StackedLSHClassifier(bits="auto").describe()
    assert before["method"]["bits"] == "auto" and "chosen" not in before["code_choice"]
    assert "code_choice" not in StackedLSHClassifier(bits=4).describe()


def test_bits_auto_keeps_a_given_radius(train_features):
    model = StackedLSHClassifier(bits="auto", hamming_radius=0, folds=3, local="majority", stacked=False)
    model.fit(*TRAIN, point_features=train_features)
    assert model.hamming_radius_ == 0 and model.bits_ in AUTO_BITS
    assert [(g["bits"], g["hamming_radius"]) for g in model.information_gains_] == [(b, 0) for b in AUTO_BITS]


def test_partial_fit_chooses_on_its_first_cloud():
    first, second = street_scene(6000, seed=31), street_scene(6000, seed=32)
    model = StackedLSHClassifier(bits="auto", hamming_radius=0, folds=3)
    model.partial_fit(*first, classes=np.arange(5))
    assert model.bits_ in AUTO_BITS and len(model.slot_of_code_) == 1 << model.bits_
    chosen, planes = (model.bits_, model.hamming_radius_), model.hyperplanes_.copy()
    model.partial_fit(*second)
    assert (model.bits_, model.hamming_radius_) == chosen and np.array_equal(model.hyperplanes_, planes)
    assert model.points_learned_ == 12_000


def test_partial_fit_refuses_a_first_cloud_without_labels():
    model = StackedLSHClassifier(bits="auto", folds=3)
    points = street_scene(600, seed=1)[0]
    with pytest.raises(ValueError, match="'auto' is chosen from the labelled points of the first cloud"):
        model.partial_fit(points, np.full(len(points), 255), classes=np.arange(5))
    assert not hasattr(model, "classes_")


def test_a_fleet_refuses_auto():
    with pytest.raises(SnapshotError, match="'auto' is chosen by a batch fit"):
        estimator_for(StackedLSHClassifier(bits="auto").get_params())


@pytest.mark.parametrize("param", ["bits", "hamming_radius"])
@pytest.mark.parametrize("value, error, match", [
    ("Auto", ValueError, r"must be an int in \[0, 16\] or exactly 'auto'.*got 'Auto'"),
    ("", ValueError, "must be an int in .* or exactly 'auto'"),
    (-1, ValueError, r"must be in \[0, 16\], got -1; or 'auto'"),
    (17, ValueError, r"must be in \[0, 16\], got 17; or 'auto'"),
    (2.5, TypeError, r"must be an int in \[0, 16\] or 'auto', got 2.5"),
    (None, TypeError, r"must be an int in \[0, 16\] or 'auto', got None"),
])
def test_bad_values_are_refused(param, value, error, match):
    model = StackedLSHClassifier(**{param: value})
    with pytest.raises(error, match=f"{param} {match}"):
        model.validate_params()
    with pytest.raises(error, match=f"{param} {match}"):
        model.fit(*street_scene(600, seed=1))
    assert not hasattr(model, "classes_")
