"""Labels on the fixed lattice: the same in every frame moved by a lattice unit, in every tile
cut with a halo of the model's reach, and whatever lies far away."""

import numpy as np
import pytest

from stacklsh.configs import BEST, FLEET, PAPER
from stacklsh.features import compute_features
from stacklsh.featureset import FeatureConfig, feature_reach
from stacklsh.grid import build_grid, cell_units, grid_ladder, lattice_unit, quantise
from stacklsh.model import StackedLSHClassifier
from stacklsh.snapshot import load_model, save_model
from stacklsh.synthetic import street_scene


def las_like(points):
    """float64 coordinates rounded to centimetres, as a LAS file of scale 0.01 holds them: many
    points sit exactly on voxel faces (every edge is a whole number of centimetres or thirds)."""
    return np.round(np.asarray(points, np.float64), 2)


TRAIN = street_scene(20_000, seed=1)
TEST = street_scene(30_000, seed=2, length=70.0)
TEST_LAS = las_like(TEST[0])


@pytest.fixture(scope="module")
def compact():
    return StackedLSHClassifier(bits=4, folds=2, features="compact", C=0.001, final_C=0.01, context_with_features=True).fit(las_like(TRAIN[0]), TRAIN[1])


@pytest.fixture(scope="module")
def paper():
    # C=0.001 and 2 folds: 10 s of fit where 3 folds take 15 s (the default C, more), as accurate
    return StackedLSHClassifier(bits=4, folds=2, C=0.001).fit(*TRAIN)


@pytest.fixture(scope="module", params=["compact", "paper"])
def model(request, compact, paper):
    return {"compact": compact, "paper": paper}[request.param]


def test_the_lattice_unit_and_reach_of_the_named_configurations():
    best, fleet, first = BEST.estimator(), FLEET.estimator(), PAPER.estimator()
    assert best.lattice_unit == fleet.lattice_unit == first.lattice_unit == 8.0
    # the 4 m eigen scale's 8/3 m blocks (16/3 sqrt 2) and the context's, the same
    assert best.reach == fleet.reach == pytest.approx(2 * 16 / 3 * np.sqrt(2))
    # the 0.5 m spin image and the context
    assert first.reach == pytest.approx(0.5 + 16 / 3 * np.sqrt(2))
    unstacked = StackedLSHClassifier(features="compact", stacked=False)
    assert unstacked.reach == pytest.approx(16 / 3 * np.sqrt(2)) and unstacked.lattice_unit == 8.0
    assert StackedLSHClassifier(features="paper", stacked=False).lattice_unit == 0.25
    # the reach follows the configuration: a 1 m coarse image per 40 cm voxel reaches 1 + 0.8 sqrt 2
    assert feature_reach(FeatureConfig(spins=FeatureConfig.compact().spins)) == pytest.approx(1 + 0.8 * np.sqrt(2))


def test_context_columns_are_a_parameter_and_may_be_left_out(tmp_path):
    points, labels = street_scene(6_000, seed=3)
    with pytest.raises(ValueError, match=r"context column half-width 0.3333 m: its voxels"):
        StackedLSHClassifier(context_columns=(0.3333,)).validate_params()
    with pytest.raises(ValueError, match="a context_columns entry must be a finite number > 0"):
        StackedLSHClassifier(context_columns=(-1.0,)).validate_params()
    # C=0.001: 1.7 s a fit, the default 5.8 s
    without = StackedLSHClassifier(bits=3, folds=2, C=0.001, context_columns=()).fit(points, labels)
    with_them = StackedLSHClassifier(bits=3, folds=2, C=0.001).fit(points, labels)
    n_classes = len(without.classes_)
    # own scores and a share block per cube; the columns add a block each
    assert without.final_coef_.shape[1] == n_classes * (1 + 4) and with_them.final_coef_.shape[1] == n_classes * (1 + 4 + 4)
    assert (without.predict(points) != with_them.predict(points)).any()
    save_model(without, tmp_path / "m.slh")
    loaded = load_model(tmp_path / "m.slh")
    assert loaded.context_columns == () and np.array_equal(loaded.predict(points), without.predict(points))
    # the reach and the lattice come from the cubes alone: 4 m cubes reach as far as 4 m columns
    assert without.reach == with_them.reach and without.lattice_unit == with_them.lattice_unit
    assert StackedLSHClassifier(context_radii=(0.5,), context_columns=()).reach < StackedLSHClassifier(context_radii=(0.5,)).reach


def test_context_radii_off_the_lattice_are_refused():
    with pytest.raises(ValueError, match=r"context radius 0.3333 m: its voxels of 2r/3 = 0.2222 m are not a whole number of lattice quanta"):
        StackedLSHClassifier(context_radii=(0.3333, 1.0)).validate_params()
    StackedLSHClassifier(context_radii=(0.3, 0.75, 5.0)).validate_params()  # 0.2, 0.5 and 10/3 m: on the lattice
    assert StackedLSHClassifier(context_radii=(0.5, 5.0)).lattice_unit == 40.0  # 10/3 m voxels: 10000 quanta


def test_cells_and_lattice_units():
    assert [cell_units(c) for c in (1 / 6, 0.25, 0.4, 2 / 3, 8 / 3, 4.0)] == [500, 750, 1200, 2000, 8000, 12000]
    assert cell_units(0.3333) is None and cell_units(1e9) is None
    assert lattice_unit([0.25, 2 / 3]) == 2.0 and lattice_unit([0.4, 4.0, 1e9]) == 4.0
    with pytest.raises(ValueError, match="not a whole number of lattice quanta"):
        lattice_unit([0.3333])


@pytest.mark.parametrize("shift", [(8.0, 0.0, 0.0), (1000.0, 2000.0, 0.0), (512_000.0, 4_400_000.0, 8.0), (-24.0, 16.0, -8.0)])
def test_voxels_on_faces_fall_on_the_same_side_in_every_frame(shift):
    # centimetre coordinates on the faces of 1/6 m, 0.25 m, 0.4 m and 2/3 m voxels, and around them
    rng = np.random.default_rng(3)
    points = np.round(rng.uniform(0, 4, (5000, 3)), 2)
    points[:1000] = np.round(rng.integers(0, 6, (1000, 3)) * (2 / 3), 2)  # on 2/3 m faces (to the cm: 0.67, 1.33 are not)
    points[1000:2000, :2] = rng.integers(0, 16, (1000, 2)) * 0.25
    moved = points + np.array(shift)
    for cell in (1 / 6, 0.25, 0.4, 2 / 3, 4.0, (1.0, 1.0, 1e9)):
        a, b = build_grid(points, cell), build_grid(moved, cell)
        assert np.array_equal(a.order, b.order) and np.array_equal(a.point_voxel, b.point_voxel)
        edge = np.broadcast_to(np.asarray(cell, float), (3,))
        want = np.floor(np.round(points * 3000) / np.round(edge * 3000)).astype(np.int64)  # whole quanta, exact
        got = np.stack([a.keys[a.point_voxel] >> 42 & 0x1FFFFF, a.keys[a.point_voxel] >> 21 & 0x1FFFFF, a.keys[a.point_voxel] & 0x1FFFFF], axis=1)
        want -= want.min(axis=0)
        if edge[2] >= 1e6:
            want[:, 2] = 0
        assert np.array_equal(got - (1 << 20), want)
    # a doubling ladder is the lattice's voxels at every level, whatever the frame
    for k, grid in grid_ladder(moved, 1 / 6, [0, 2, 4]).items():
        alone = build_grid(points, 2**k / 6)
        assert len(np.unique(np.c_[grid.point_voxel, alone.point_voxel], axis=0)) == grid.n_voxels == alone.n_voxels


def test_quantised_coordinates_are_exact_whole_quanta():
    points = np.array([[0.01, 0.001, -0.25], [512_000.37, 4_400_000.01, 1e3 / 3]])
    assert quantise(points).tolist() == [[30.0, 3.0, -750.0], [1_536_001_110.0, 13_200_000_030.0, 1_000_000.0]]


# float32 coordinates (the synthetic scenes') moved in float64 by a lattice multiple are exact:
# the same reals in every frame; centimetres are not (0.37 is no float), and their quanta are
@pytest.mark.parametrize("las", [False, True], ids=["float", "centimetres"])
def test_features_are_the_same_in_every_frame(las):
    points = TEST_LAS if las else TEST[0].astype(np.float64)
    for name in ("compact", "paper", "extended"):
        config = FeatureConfig.named(name)
        F, _ = compute_features(points, config)
        for shift in ((8.0, -16.0, 24.0), (512_000.0, 4_400_000.0, 0.0)):
            np.testing.assert_array_equal(compute_features(points + shift, config)[0], F)


@pytest.mark.parametrize("las", [False, True], ids=["float", "centimetres"])
def test_labels_are_the_same_in_every_frame(model, las):
    points = TEST_LAS if las else TEST[0].astype(np.float64)
    labels = model.predict(points)
    assert (labels == TEST[1]).mean() > 0.8
    for shift in ((8.0 * 3, -8.0 * 5, 8.0 * 2), (1000.0, 2000.0, 0.0), (512_000.0, 4_400_000.0, 0.0), (512_000.0, 4_400_000.0, 120.0)):
        np.testing.assert_array_equal(model.predict(points + shift), labels)


def test_labels_do_not_depend_on_points_far_away(model):
    points = TEST_LAS
    alone = model.predict(points)
    far = points + (1000.0, 0.0, 3.0)  # a second copy 1 km along the street (3 m up: not a lattice shift)
    both = model.predict(np.vstack([points, far]))
    np.testing.assert_array_equal(both[: len(points)], alone)
    np.testing.assert_array_equal(model.predict(np.vstack([far, points]))[len(points):], alone)


def _distance_to_square(points, x0, y0, side):
    dx = np.maximum(np.maximum(x0 - points[:, 0], points[:, 0] - (x0 + side)), 0.0)
    dy = np.maximum(np.maximum(y0 - points[:, 1], points[:, 1] - (y0 + side)), 0.0)
    return np.hypot(dx, dy)


def _tiled_labels(model, points, halo, side=10.0):
    """Every point's label from its x-y square of ``side`` classified with all points within
    ``halo`` of the square (in the cloud's order)."""
    out = np.full(len(points), 255, np.uint8)
    x0s = np.arange(np.floor(points[:, 0].min()), points[:, 0].max() + side, side)
    y0s = np.arange(np.floor(points[:, 1].min()), points[:, 1].max() + side, side)
    for x0 in x0s:
        for y0 in y0s:
            inside = (points[:, 0] >= x0) & (points[:, 0] < x0 + side) & (points[:, 1] >= y0) & (points[:, 1] < y0 + side)
            if not inside.any():
                continue
            keep = _distance_to_square(points, x0, y0, side) <= halo
            out[inside] = model.predict(points[keep])[inside[keep]]
    assert (out != 255).all()
    return out


def test_tiles_with_a_halo_of_the_reach_give_the_labels_of_the_whole_cloud(model):
    points = TEST_LAS + (512_000.0, 4_400_000.0, 0.0)  # georeferenced: every tile has its own centre
    whole = model.predict(points)
    np.testing.assert_array_equal(_tiled_labels(model, points, model.reach), whole)
    # the test can fail: a halo well short of the reach changes labels
    assert (_tiled_labels(model, points, 0.1 * model.reach) != whole).sum() > 10
