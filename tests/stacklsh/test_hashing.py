"""Random-hyperplane codes and Hamming balls."""

from math import comb

import numpy as np
import pytest

from stacklsh.hashing import (
    ball_masks,
    ball_size,
    choose_code_shape,
    code_order,
    code_shape_candidates,
    hash_codes,
    information_gain,
    make_hyperplanes,
)


def test_near_duplicate_features_share_a_code():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((2000, 256)).astype(np.float32)
    planes = make_hyperplanes(256, 8, seed=3)
    near = X + 1e-3 * rng.standard_normal(X.shape).astype(np.float32)
    assert (hash_codes(X, planes) == hash_codes(near, planes)).mean() > 0.99
    far = rng.standard_normal(X.shape).astype(np.float32)
    assert (hash_codes(X, planes) == hash_codes(far, planes)).mean() < 0.05


def test_codes_are_in_range_and_seeded():
    X = np.random.default_rng(1).standard_normal((500, 16))
    a = hash_codes(X, make_hyperplanes(16, 5, seed=7))
    assert a.min() >= 0 and a.max() < 32
    assert np.array_equal(a, hash_codes(X, make_hyperplanes(16, 5, seed=7)))
    assert not np.array_equal(a, hash_codes(X, make_hyperplanes(16, 5, seed=8)))


@pytest.mark.parametrize("bits,radius", [(4, 0), (4, 1), (8, 1), (9, 2), (10, 1)])
def test_hamming_ball_sizes(bits, radius):
    masks = ball_masks(bits, radius)
    assert len(masks) == ball_size(bits, radius) == sum(comb(bits, r) for r in range(radius + 1))
    assert len(set(masks.tolist())) == len(masks)
    assert masks[0] == 0
    assert max(bin(int(m)).count("1") for m in masks) == radius
    assert masks.max() < (1 << bits)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="bits must be in"):
        make_hyperplanes(10, 0)
    with pytest.raises(ValueError, match="hamming radius must be in"):
        ball_masks(4, 5)


def test_information_gain_is_zero_for_a_useless_split():
    labels = np.array([0, 1] * 50)
    assert information_gain(np.zeros(100, int), labels, 2) == pytest.approx(0.0)
    assert information_gain(labels, labels, 2) == pytest.approx(1.0)


@pytest.mark.parametrize("high", [2, 256, 1 << 16, 1 << 20])
def test_code_order_is_numpys_stable_argsort_whatever_the_codes_width(high):
    codes = np.random.default_rng(high).integers(0, high, 50_000)
    assert np.array_equal(code_order(codes), np.argsort(codes, kind="stable"))
    assert np.array_equal(code_order(codes[::-1] - 1), np.argsort(codes[::-1] - 1, kind="stable"))  # -1 among them: not uint16
    assert len(code_order(np.zeros(0, np.int64))) == 0


def test_choose_code_shape_takes_the_simplest_shape_within_one_standard_error():
    rng = np.random.default_rng(4)
    X = rng.standard_normal((3000, 6)).astype(np.float32)
    planes = make_hyperplanes(6, 3, seed=5)
    y = hash_codes(X, planes[:2]) % 3  # the first two hyperplanes of the seed say the class
    folds = rng.integers(0, 3, len(y))
    shape, table = choose_code_shape(X, y, folds, "auto", 0, seed=5, n_classes=3, n_folds=3)
    assert [(g["bits"], g["hamming_radius"]) for g in table] == code_shape_candidates("auto", 0)
    assert sum(g["chosen"] for g in table) == sum(g["best"] for g in table) == 1
    assert shape == (2, 0) and next(g for g in table if g["chosen"])["bits"] == 2
    assert table[0]["gain_bits"] > 0.9  # the two bits that say the class carry most of its entropy
    with pytest.raises(ValueError, match="there are none"):
        choose_code_shape(X[:0], y[:0], folds[:0], "auto", 0, seed=5, n_classes=3, n_folds=3)
