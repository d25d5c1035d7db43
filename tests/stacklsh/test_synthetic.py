"""The synthetic street-scene generator."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stacklsh.classes import OAKLAND_CLASSES
from stacklsh.synthetic import street_scene, street_scenes

GROUND, WIRE, POLE, FACADE, VEG = (OAKLAND_CLASSES.index(c) for c in ("ground", "wire", "pole", "facade", "vegetation"))


@pytest.fixture(scope="module")
def scene():
    return street_scene()


def test_size_and_dtypes(scene):
    points, labels = scene
    assert points.shape == (60_000, 3) and points.dtype == np.float32
    assert labels.shape == (60_000,) and labels.dtype == np.uint8
    assert np.isfinite(points).all()


@pytest.mark.parametrize("n", [5, 7, 999, 12_345])
def test_exact_size_every_class(n):
    points, labels = street_scene(n, seed=n)
    assert len(points) == len(labels) == n
    assert set(labels.tolist()) == set(range(len(OAKLAND_CLASSES)))


def test_class_proportions(scene):
    _, labels = scene
    frac = np.bincount(labels, minlength=len(OAKLAND_CLASSES)) / len(labels)
    assert 0.60 <= frac[GROUND] <= 0.70
    assert 0.01 <= frac[WIRE] <= 0.02
    assert 0.015 <= frac[POLE] <= 0.03
    assert frac[FACADE] > frac[VEG] > frac[POLE] > frac[WIRE]


def test_deterministic_per_seed(scene):
    again = street_scene()
    np.testing.assert_array_equal(scene[0], again[0])
    np.testing.assert_array_equal(scene[1], again[1])
    other = street_scene(seed=1)
    assert not np.array_equal(scene[0], other[0])


def test_geometry_is_plausible(scene):
    points, labels = scene
    x, y, z = points.T
    assert x.min() > -4 and x.max() < 44  # a 40 m street (crowns may overhang the ends)
    ground_z = np.median(z[labels == GROUND])
    # Wires hang high above the road and poles stand up to them; the ground is flat-ish.
    assert np.percentile(z[labels == WIRE], 5) > ground_z + 4.5
    assert np.ptp(z[labels == POLE]) > 5.5
    assert np.std(z[labels == GROUND]) < 0.8
    # Facades are the outermost structure on both sides of the street.
    fy = np.abs(y[labels == FACADE])
    assert (y[labels == FACADE] < 0).any() and (y[labels == FACADE] > 0).any()
    assert np.median(fy) > np.percentile(np.abs(y[labels == GROUND]), 90)


def test_density_falls_with_range(scene):
    points, labels = scene
    ay = np.abs(points[labels == GROUND, 1])
    near = np.mean(ay < 2.0) / 2.0
    far = np.mean((ay > 6.0) & (ay < 8.0)) / 2.0
    assert near > 1.5 * far


def test_length_and_bad_arguments():
    points, _ = street_scene(3_000, seed=2, length=100.0)
    assert points[:, 0].max() > 90
    with pytest.raises(ValueError, match="n_points"):
        street_scene(4)
    with pytest.raises(ValueError, match="length"):
        street_scene(100, length=1.0)


def test_street_scenes_differ_and_repeat():
    first = list(street_scenes(3, n_points=2_000, seed=7))
    assert len(first) == 3 and all(p.shape == (2_000, 3) for p, _ in first)
    assert not np.array_equal(first[0][0], first[1][0])
    again = list(street_scenes(3, n_points=2_000, seed=7))
    for (p, l), (q, m) in zip(first, again):
        np.testing.assert_array_equal(p, q)
        np.testing.assert_array_equal(l, m)
    endless = list(itertools.islice(street_scenes(None, n_points=500, seed=7), 4))
    assert len(endless) == 4
