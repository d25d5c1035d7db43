"""Per-point attributes: their columns carry from one sensor's units to another's, a model
records which it learned from, and a cloud without them is refused, naming what it lacks."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh.attributes import ATTRIBUTE_SCALES, ATTRIBUTES, attribute_columns, attribute_names, carried, neighbourhood_means, parse_attributes, rank_references
from stacklsh.codec import pack, unpack
from stacklsh.grid import UNITS_PER_METRE, GridCache
from stacklsh.parts import estimator_for
from stacklsh.snapshot import SnapshotError, model_from_bytes, model_to_bytes
from stacklsh.stacked import StackedLSH
from stacklsh.synthetic import street_scene
from stacklsh.tiles import tiled_labels

RNG = np.random.default_rng(5)


def street_with_attributes(n, seed):
    """A synthetic street whose intensity and returns follow the class (vegetation bright and
    of several returns), as the fields a LAS reader gives."""
    points, labels = street_scene(n, seed=seed)
    rng = np.random.default_rng(seed)
    level = np.array([0.8, 0.3, 0.4, 0.2, 0.5])[labels]
    intensity = np.clip(level + rng.normal(0, 0.05, n), 0, 1) * 65535
    returns = np.where(labels == 0, rng.integers(2, 4, n), 1)
    fields = {"intensity": intensity.astype(np.uint16), "number_of_returns": returns.astype(np.uint8),
              "return_number": np.minimum(rng.integers(1, 4, n), returns).astype(np.uint8)}
    return points, labels, fields


@pytest.fixture(scope="module")
def with_attributes():
    points, labels, fields = street_with_attributes(6_000, 1)
    model = StackedLSH(bits=4, folds=3, features="compact", C=0.001, attributes=("intensity", "returns"))
    return model.fit(points, labels, fields=fields)


def test_intensity_ranks_are_the_same_in_any_units():
    intensity = RNG.integers(0, 4096, 5_000)
    ranks = attribute_columns({"intensity": intensity}, ("intensity",), len(intensity))
    assert ranks.shape == (5_000, 1) and 0 <= ranks.min() and ranks.max() <= 1
    # twice the gain, a 0..1 remission, a square-root response: every increasing rescaling
    for rescaled in (intensity * 2, intensity / 4096.0, np.sqrt(intensity) + 7):
        np.testing.assert_array_equal(attribute_columns({"intensity": rescaled}, ("intensity",), len(intensity)), ranks)
    # brighter points rank higher
    order = np.argsort(intensity, kind="stable")
    assert (np.diff(ranks[order, 0]) >= 0).all()


def test_a_tile_ranked_against_its_whole_cloud_gets_the_whole_clouds_columns():
    fields = {"intensity": RNG.random(200_000).astype(np.float32)}
    whole = attribute_columns(fields, ("intensity",), 200_000)
    tile = np.flatnonzero(RNG.random(200_000) < 0.1)
    reference = rank_references(fields, ("intensity",))
    got = attribute_columns({"intensity": fields["intensity"][tile]}, ("intensity",), len(tile), reference)
    np.testing.assert_array_equal(got, whole[tile])
    # ranked against itself, a tile's columns are near the whole's, not equal
    alone = attribute_columns({"intensity": fields["intensity"][tile]}, ("intensity",), len(tile))
    assert not np.array_equal(alone, whole[tile]) and np.abs(alone - whole[tile]).max() < 0.02


def test_returns_are_flags_and_a_place_among_the_pulses_returns():
    fields = {"return_number": np.array([1, 1, 2, 3, 0, 5]), "number_of_returns": np.array([1, 3, 3, 3, 0, 2])}
    cols = attribute_columns(fields, ("returns",), 6)
    assert attribute_names(("returns",)) == ["several_returns", "first_return", "last_return", "return_position"]
    # a single return is first and last; 0s (unset by some producers) read as a single return;
    # a return number past the count is the last
    np.testing.assert_array_equal(cols[:, 0], [0, 1, 1, 1, 0, 1])
    np.testing.assert_array_equal(cols[:, 1], [1, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(cols[:, 2], [1, 0, 0, 1, 1, 1])
    np.testing.assert_allclose(cols[:, 3], [1, 1 / 3, 2 / 3, 1, 1, 1])


def test_colour_and_ndvi_are_the_same_in_8_and_16_bit_channels():
    rgb = RNG.integers(0, 256, (1_000, 3))
    nir = RNG.integers(0, 256, 1_000)
    rgb[0], nir[0] = 0, 0  # black: even shares, NDVI 0
    eight = {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2], "nir": nir}
    sixteen = {k: v.astype(np.uint16) * 257 for k, v in eight.items()}
    cols = attribute_columns(eight, ("colour", "nir"), 1_000)
    np.testing.assert_allclose(attribute_columns(sixteen, ("colour", "nir"), 1_000), cols, atol=1e-6)
    np.testing.assert_allclose(cols[:, :3].sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(cols[0], [1 / 3, 1 / 3, 1 / 3, 0.0])
    ndvi = (nir - rgb[:, 0]) / np.maximum(nir + rgb[:, 0], 1)
    np.testing.assert_allclose(cols[1:, 3], ndvi[1:], atol=1e-6)


def test_what_a_cloud_carries_and_what_it_lacks():
    n = 4
    varied = np.arange(n)
    assert carried({"intensity": varied, "red": varied, "green": varied, "blue": varied}, n) == ("intensity", "colour")
    # a point format's RGB left at 0 says nothing; nor does a field of another length
    assert carried({"intensity": varied, "red": np.zeros(n), "green": varied, "blue": varied}, n) == ("intensity",)
    assert carried({"intensity": np.arange(n + 1)}, n) == ()
    assert parse_attributes("colour,intensity") == ("intensity", "colour") and parse_attributes("none") == ()
    with pytest.raises(ValueError, match="unknown attribute 'color'"):
        parse_attributes("color")
    with pytest.raises(ValueError, match="returns.*no return_number, number_of_returns.*carries intensity"):
        attribute_columns({"intensity": np.zeros(n)}, ("intensity", "returns"), n)
    assert set(ATTRIBUTES) == {"intensity", "returns", "colour", "nir"}


def test_a_model_with_attributes_learns_from_them_and_refuses_a_cloud_without_them(with_attributes):
    points, labels, fields = street_with_attributes(6_000, 2)
    predicted = with_attributes.predict(points, fields=fields)
    assert (predicted == labels).mean() > 0.9
    # the five columns of the point, and their means over each of the default three cubes
    assert with_attributes.n_point_features_ == 124 + 5 * (1 + len(ATTRIBUTE_SCALES))
    # the same survey in other units: the same labels
    rescaled = {**fields, "intensity": fields["intensity"].astype(np.float64) / 65535.0}
    np.testing.assert_array_equal(with_attributes.predict(points, fields=rescaled), predicted)
    with pytest.raises(ValueError, match="intensity, returns and the cloud has no intensity, return_number, number_of_returns"):
        with_attributes.predict(points)
    with pytest.raises(ValueError, match="has no return_number, number_of_returns"):
        with_attributes.predict(points, fields={"intensity": fields["intensity"]})


def test_attributes_are_in_the_snapshot_the_description_and_the_encoding(with_attributes):
    again = model_from_bytes(model_to_bytes(with_attributes), estimator=False)
    assert again.attributes == ("intensity", "returns")
    points, _, fields = street_with_attributes(3_000, 3)
    np.testing.assert_array_equal(again.predict(points, fields=fields), with_attributes.predict(points, fields=fields))
    assert again.describe()["attributes"] == ["intensity", "returns"]
    assert with_attributes.encoding().params["attributes"] == ["intensity", "returns"]
    with pytest.raises(SnapshotError, match="fleet.*x y z alone.*intensity, returns"):
        estimator_for(with_attributes.encoding().params)  # a bus message carries no attributes


def test_a_model_saved_before_attributes_loads_and_labels_the_same():
    points, labels = street_scene(5_000, seed=4)
    model = StackedLSH(bits=4, folds=3, features="compact", C=0.001).fit(points, labels)
    doc = unpack(model_to_bytes(model))
    del doc["params"]["attributes"]  # what a snapshot from before attributes holds
    old = model_from_bytes(pack(doc), estimator=False)
    assert old.attributes == () and old.describe()["attributes"] == []
    test_points, _ = street_scene(4_000, seed=5)
    np.testing.assert_array_equal(old.predict(test_points), model.predict(test_points))
    # its encoding (what a fleet's state and parts are tagged with) is the one it had: no new key
    assert "attributes" not in old.encoding().params and old.encoding().id == model.encoding().id


def test_each_mean_is_over_the_points_of_the_cube_around_the_point():
    points = RNG.uniform(0, 6, size=(3_000, 3))
    columns = RNG.uniform(0, 1, size=(3_000, 2)).astype(np.float32)
    grids = GridCache.centred(points, 8.0)
    got = neighbourhood_means(columns, grids, (0.75, 1.5))
    np.testing.assert_array_equal(got[:, :2], columns)
    for k, half_width in enumerate((0.75, 1.5)):
        # the cube is the 3 x 3 x 3 block of lattice voxels of edge 2 s / 3 around the point's own
        voxel = np.floor(grids.units / (2.0 * half_width / 3.0 * UNITS_PER_METRE))
        for i in RNG.choice(len(points), 40, replace=False):
            inside = (np.abs(voxel - voxel[i]) <= 1).all(axis=1)
            np.testing.assert_allclose(got[i, 2 + 2 * k : 4 + 2 * k], columns[inside].mean(axis=0), rtol=1e-5)
    assert attribute_names(("intensity",), (0.75, 1.5)) == ["intensity_rank", "intensity_rank_mean_0.75m", "intensity_rank_mean_1.5m"]
    with pytest.raises(ValueError, match="3 rows of attribute columns for a cloud of 3000 points"):
        neighbourhood_means(columns[:3], grids, (0.75,))


def test_the_means_follow_the_scale_and_a_model_from_before_them_labels_the_same():
    points, labels, fields = street_with_attributes(5_000, 4)
    scaled = StackedLSH(bits=4, folds=3, features="compact", attributes=("intensity",), scale=2.0)
    assert scaled.scaled_attribute_scales() == tuple(2.0 * s for s in ATTRIBUTE_SCALES)
    with pytest.raises(ValueError, match="attribute_scales holds -1"):
        StackedLSH(attributes=("intensity",), attribute_scales=(-1,)).validate_params()
    model = StackedLSH(bits=4, folds=3, features="compact", C=0.001, attributes=("intensity",), attribute_scales=()).fit(points, labels, fields=fields)
    assert model.n_point_features_ == 124 + 1
    doc = unpack(model_to_bytes(model))
    doc["params"].pop("attribute_scales")  # what a snapshot from before the means holds
    old = model_from_bytes(pack(doc), estimator=False)
    assert old.attribute_scales == ()
    test_points, _, test_fields = street_with_attributes(4_000, 5)
    np.testing.assert_array_equal(old.predict(test_points, fields=test_fields), model.predict(test_points, fields=test_fields))
    assert "attribute_scales" not in old.encoding().params and old.encoding().id == model.encoding().id


def test_tiles_of_a_cloud_get_the_whole_clouds_labels(with_attributes):
    points, _, fields = street_with_attributes(8_000, 6)
    whole = with_attributes.predict(points, fields=fields)
    np.testing.assert_array_equal(tiled_labels(with_attributes, points, fields=fields, tile_points=2_500), whole)
    with pytest.raises(ValueError, match="has no intensity"):
        tiled_labels(with_attributes, points, tile_points=2_500)


def test_several_clouds_and_online_learning_take_fields():
    clouds = [street_with_attributes(4_000, s) for s in (7, 8)]
    model = StackedLSH(bits=4, folds=3, features="compact", C=0.001, attributes=("intensity",))
    model.fit_clouds([(p, y, None, f) for p, y, f in clouds])
    points, labels, fields = street_with_attributes(4_000, 9)
    assert (model.predict(points, fields=fields) == labels).mean() > 0.85
    with pytest.raises(ValueError, match="cloud 1: .*has no intensity"):
        StackedLSH(bits=4, folds=3, features="compact", attributes=("intensity",)).fit_clouds([(p, y, None, f) for p, y, f in clouds[:1]] + [clouds[1][:2]])
    online = StackedLSH(bits=4, folds=3, features="compact", attributes=("intensity",))
    online.partial_fit(points, labels, classes=range(5), fields=fields)
    assert online.n_point_features_ == 124 + 1 + len(ATTRIBUTE_SCALES)
