"""A model's scale: every length of its features and context times a power of two, "auto"
from the training clouds' point spacing; kept in snapshots and encodings, 1 for the named
configurations and for every model from before scales."""

import numpy as np
import pytest

from cli.info import format_description
from stacklsh import parts
from stacklsh.codec import pack, unpack
from stacklsh.configs import BEST, CONFIGS
from stacklsh.featureset import REFERENCE_SPACING, FeatureConfig, feature_names, scale_for_spacing
from stacklsh.model import StackedLSHClassifier
from stacklsh.snapshot import SnapshotError, load_model, model_from_bytes, model_to_bytes, save_model
from stacklsh.spacing import SpacingSample
from stacklsh.stacked import StackedLSH
from stacklsh.synthetic import street_scene


def centimetres(points):
    """Coordinates in whole centimetres (as LAS files hold them): times any power of two they
    stay whole lattice quanta, so a cloud blown up lies on the blown-up lattice exactly."""
    return np.round(np.asarray(points, np.float64), 2)


TRAIN = street_scene(20_000, seed=21)
TEST = street_scene(15_000, seed=22)
TRAIN_POINTS, TEST_POINTS = centimetres(TRAIN[0]), centimetres(TEST[0])
PARAMS = dict(bits=4, folds=2, features="compact", C=0.001, final_C=0.01)
#: how much sparser the blown-up street is: its spacing, and its scale, 4 times the street's
BLOW_UP = 4.0


def street_spacing(points):
    sample = SpacingSample()
    sample.add(points)
    return sample.spacing()


@pytest.fixture(scope="module")
def street():
    """A model of scale "auto" fitted on the street as it is."""
    return StackedLSHClassifier(scale="auto", **PARAMS).fit(TRAIN_POINTS, TRAIN[1])


@pytest.fixture(scope="module")
def blown_up():
    """The same, on the street blown up 4 times (a survey 16 times sparser a square metre)."""
    return StackedLSHClassifier(scale="auto", **PARAMS).fit(TRAIN_POINTS * BLOW_UP, TRAIN[1])


def test_auto_measures_the_training_cloud_and_takes_the_power_of_two_of_its_spacing(street, blown_up):
    spacing = street_spacing(TRAIN_POINTS)
    assert street.point_spacing_ == pytest.approx(spacing) and street.scale_ == scale_for_spacing(spacing)
    assert blown_up.point_spacing_ == pytest.approx(BLOW_UP * spacing)
    assert blown_up.scale_ == BLOW_UP * street.scale_
    assert blown_up.lattice_unit == BLOW_UP * street.lattice_unit and blown_up.reach == pytest.approx(BLOW_UP * street.reach)
    assert street.params()["scale"] == "auto"  # the parameter stays: a refit measures again


def test_a_scaled_model_on_a_cloud_scaled_as_much_computes_the_same_features():
    points = TRAIN_POINTS[:6000]
    for features in ("compact", "paper"):
        at_one = StackedLSH(features=features).compute_features(points)[0]
        at_four = StackedLSH(features=features, scale=4.0).compute_features(points * 4.0)[0]
        apart = ~np.isclose(at_four, at_one, atol=1e-3)
        # but for the spread of a block of a point or two, whose eigenvalues are floored at
        # 1e-12 m2 whatever the scale: its log against the scale is up to log 4 lower
        names = np.array(feature_names(FeatureConfig.named(features)))
        assert all(name.startswith("log_spread@") for name in names[apart.any(axis=0)])
        assert (at_four[apart] - at_one[apart] >= -np.log(4.0) - 1e-4).all() and apart.mean() < 0.01
    assert FeatureConfig.named("compact", 4.0).spins[0].radius == 4.0


def test_a_street_blown_up_labels_as_the_street(street, blown_up):
    # the same features, so the same learners: a method whose lengths follow the spacing
    # labels a sparser survey of a street as it labels the street
    same = (blown_up.predict(TEST_POINTS * BLOW_UP) == street.predict(TEST_POINTS)).mean()
    assert same > 0.995


def test_the_scale_and_spacing_are_kept_in_snapshots_and_shown(tmp_path, blown_up):
    save_model(blown_up, tmp_path / "m.slh")
    loaded = load_model(tmp_path / "m.slh")
    assert (loaded.scale_, loaded.point_spacing_) == (blown_up.scale_, blown_up.point_spacing_)
    assert np.array_equal(loaded.predict(TEST_POINTS * BLOW_UP), blown_up.predict(TEST_POINTS * BLOW_UP))
    doc = loaded.describe()["scale"]
    assert doc == {"factor": blown_up.scale_, "by": "point spacing", "point_spacing_m": blown_up.point_spacing_, "reference_spacing_m": REFERENCE_SPACING}
    text = format_description(loaded.describe())
    assert f"scale: {blown_up.scale_:g} (" in text and f"{blown_up.point_spacing_:.3f} m, against Oakland's" in text
    assert f"lattice unit {8 * blown_up.scale_:g} m" in text
    # a scale given by hand says so
    given = StackedLSHClassifier(scale=2.0, **PARAMS).fit(TRAIN_POINTS[:5000], TRAIN[1][:5000])
    assert "scale: 2 (every length of the features and the context times this; given)" in format_description(model_from_bytes(model_to_bytes(given)).describe())


def test_a_snapshot_from_before_scales_loads_at_scale_1_and_labels_the_same():
    model = StackedLSHClassifier(**PARAMS).fit(TRAIN_POINTS[:8000], TRAIN[1][:8000])
    doc = unpack(model_to_bytes(model))
    del doc["params"]["scale"], doc["fitted"]["scale_"]  # what a snapshot held before scales
    old = model_from_bytes(pack(doc))
    assert old.scale == 1.0 and old.scale_ == 1.0
    assert np.array_equal(old.predict(TEST_POINTS), model.predict(TEST_POINTS))


def test_a_snapshot_whose_scale_is_not_a_scale_is_refused():
    model = StackedLSHClassifier(**PARAMS).fit(TRAIN_POINTS[:5000], TRAIN[1][:5000])
    for bad in (3.0, 64.0, "4"):
        doc = unpack(model_to_bytes(model))
        doc["fitted"]["scale_"] = bad
        with pytest.raises(SnapshotError, match="scale_ must be a power of two"):
            model_from_bytes(pack(doc))
    doc = unpack(model_to_bytes(model))
    doc["fitted"]["scale_"] = 2.0  # a scale other than the parameter's
    with pytest.raises(SnapshotError, match="scale_ must be a power of two"):
        model_from_bytes(pack(doc))


def test_the_named_configurations_are_at_scale_1_with_the_encodings_of_before():
    for config in CONFIGS.values():
        model = config.estimator()
        assert model.scale == 1.0 and model.lattice_unit == 8.0
        assert model.feature_config() == FeatureConfig.named(config.features)
    F = StackedLSH(features="compact").compute_features(TRAIN_POINTS[:5000])[0]
    # scale 1 is left out of an encoding: its parameters, and id, are those from before scales
    encoding = parts.new_encoding(BEST.params(), F, 5)
    assert "scale" not in encoding.params
    before = dict(BEST.params())
    del before["scale"]
    assert encoding.id == parts.new_encoding(before, F, 5).id
    # another scale is recorded, and a fleet model made from it computes its features
    scaled = parts.new_encoding(BEST.params(scale=2.0), F, 5)
    assert scaled.params["scale"] == 2.0 and scaled.id != encoding.id
    assert parts.model_from_encoding(scaled).feature_config() == FeatureConfig.named("compact", 2.0)


def test_an_auto_fit_records_the_scale_chosen_in_its_encoding_and_a_fleet_refuses_auto(street):
    assert street.encoding().params.get("scale", 1.0) == street.scale_
    with pytest.raises(SnapshotError, match="a fleet's scale is a number"):
        parts.estimator_for(BEST.params(scale="auto"))


def test_partial_fit_measures_an_auto_scale_on_its_first_cloud():
    points, labels = TRAIN_POINTS[:8000] * BLOW_UP, TRAIN[1][:8000]
    model = StackedLSHClassifier(scale="auto", **PARAMS)
    model.partial_fit(points, labels, classes=np.arange(5))
    assert model.point_spacing_ == pytest.approx(street_spacing(points))
    scale = model.scale_
    model.partial_fit(points[:4000] / BLOW_UP, labels[:4000])  # later clouds never move it
    assert model.scale_ == scale


@pytest.mark.parametrize("bad, error", [(3.0, ValueError), (32.0, ValueError), (0.5, ValueError), ("big", ValueError), (True, TypeError), (None, TypeError)])
def test_a_scale_that_is_not_a_power_of_two_in_range_is_refused(bad, error):
    with pytest.raises(error, match="scale must be"):
        StackedLSHClassifier(scale=bad).validate_params()


def test_lengths_of_an_auto_model_are_unknown_until_it_is_fitted():
    model = StackedLSHClassifier(scale="auto")
    with pytest.raises(ValueError, match="scale 'auto' is chosen from the training clouds' point spacing"):
        model.reach  # noqa: B018
    assert model.describe()["scale"]["factor"] == "auto" and "reach_m" not in model.describe()
    assert model.choose_scale(REFERENCE_SPACING * 2.2).scale_ == 2.0 and model.reach == pytest.approx(2 * StackedLSHClassifier().reach)
