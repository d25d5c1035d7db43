"""The point spacing of clouds (stacklsh.spacing) and the scale it gives (featureset)."""

import numpy as np
import pytest

from stacklsh.featureset import MAX_SCALE, MIN_SCALE, REFERENCE_SPACING, scale_for_spacing
from stacklsh.spacing import SpacingSample, column_share, column_side
from stacklsh.synthetic import street_scene


def measured(*clouds, size=20_000):
    sample = SpacingSample(size)
    for points in clouds:
        sample.add(points)
    return sample.spacing()


def square_grid(step, n=120, tilt=False):
    """A square grid of ``step`` on a plane: flat, or a wall turned about z (any orientation)."""
    u, v = np.meshgrid(np.arange(n) * step, np.arange(n) * step)
    u, v = u.ravel(), v.ravel()
    if tilt:  # a facade at 30 degrees to x
        return np.c_[u * np.cos(0.5), u * np.sin(0.5), v] + [1000.0, -50.0, 3.0]
    return np.c_[u, v, np.zeros_like(u)]


@pytest.mark.parametrize("step", [0.02, 0.1, 0.25, 1.0])
@pytest.mark.parametrize("tilt", [False, True])
def test_a_square_grid_of_step_s_measures_s(step, tilt):
    assert measured(square_grid(step, tilt=tilt)) == pytest.approx(step, rel=0.02)


def test_random_points_on_a_surface_measure_the_side_of_the_square_each_has():
    rng = np.random.default_rng(3)
    for per_m2 in (20, 400):
        n = 40_000
        side = np.sqrt(n / per_m2)
        plane = np.c_[rng.uniform(0, side, (n, 2)), rng.normal(0, 0.002, n)]
        assert measured(plane) == pytest.approx(1 / np.sqrt(per_m2), rel=0.05)


def test_a_cloud_scaled_k_times_measures_k_times_the_spacing():
    points = street_scene(30_000, seed=5)[0].astype(np.float64)
    base = measured(points)
    for k in (0.5, 3.0, 8.0):
        assert measured(points * k) == pytest.approx(k * base, rel=1e-9)


def test_several_clouds_are_one_even_sample_of_their_points():
    dense, sparse = square_grid(0.1, n=200), square_grid(0.4, n=50)  # 40,000 and 2,500 points
    # the dense cloud holds 94% of the points: the median is its spacing, whichever comes first
    assert measured(dense, sparse) == pytest.approx(0.1, rel=0.02)
    assert measured(sparse, dense) == pytest.approx(0.1, rel=0.02)
    # the same figure whatever the sample's size, once it holds a few thousand points
    assert measured(dense, sparse, size=3000) == pytest.approx(0.1, rel=0.02)


def test_a_large_cloud_measured_on_a_share_of_its_columns_measures_as_the_whole():
    rng = np.random.default_rng(4)
    n = 200_000  # 50 points a m2 over 4000 m2, in any order (a chunk of it looks sparser)
    cloud = np.c_[rng.uniform(0, 100, n), rng.uniform(0, 40, n), rng.normal(0, 0.01, n)] + [651_000.0, 6_862_000.0, 40.0]
    side = column_side(n, cloud.min(axis=0), cloud.max(axis=0))
    assert side == pytest.approx(20.0, rel=1e-3)  # 20,000 points a column
    kept = np.concatenate([chunk[column_share(chunk, side, 0.3)] for chunk in np.array_split(cloud, 7)])
    assert 0.05 < len(kept) / n < 0.6
    sample = SpacingSample()
    sample.add(kept, represents=n)
    assert sample.points == n and sample.spacing() == pytest.approx(measured(cloud), rel=0.05)
    assert measured(cloud[: n // 7]) > 2.2 * measured(cloud)  # what one chunk of seven would say
    # a cloud measured on columns weighs the points it stands for beside another cloud
    sample.add(square_grid(1.0, n=100))  # 10,000 points of spacing 1 m: a twentieth of the weight
    assert sample.spacing() == pytest.approx(measured(cloud), rel=0.08)


def test_no_spacing_without_two_points_or_with_most_points_duplicated():
    sample = SpacingSample()
    sample.add(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="no cloud of two points or more"):
        sample.spacing()
    sample.add(np.zeros((100, 3)))
    with pytest.raises(ValueError, match="lie on another point"):
        sample.spacing()


def test_the_scale_is_the_power_of_two_nearest_the_ratio_to_the_reference():
    for power in range(5):
        for off in (0.75, 1.0, 1.35):  # within sqrt 2 of the power, either side
            assert scale_for_spacing(REFERENCE_SPACING * 2.0**power * off) == 2.0**power
    # denser than the reference: the named lengths, never shorter ones
    assert scale_for_spacing(REFERENCE_SPACING / 3) == scale_for_spacing(REFERENCE_SPACING / 100) == MIN_SCALE == 1.0
    assert scale_for_spacing(REFERENCE_SPACING * 1000) == MAX_SCALE
    for bad in (0.0, -1.0, float("nan"), float("inf"), "1", True):
        with pytest.raises(ValueError, match="point spacing must be a finite number"):
            scale_for_spacing(bad)
