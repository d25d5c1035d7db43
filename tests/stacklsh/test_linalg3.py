"""The closed-form 3 x 3 eigen solver against LAPACK, and its choices where vectors are not unique."""

import numpy as np
import pytest
from numba import njit

from stacklsh.linalg3 import sym3_normal_and_axis


@njit(cache=True)
def _solve_all(mats):
    out = np.empty((mats.shape[0], 9))
    for i in range(mats.shape[0]):
        a = mats[i]
        out[i] = sym3_normal_and_axis(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2])
    return out


def _covariances(n, seed):
    rng = np.random.default_rng(seed)
    # shapes from needles to discs to balls, at scales from millimetres to metres
    axes = rng.standard_normal((n, 3, 3)) * (10.0 ** rng.uniform(-3, 0, (n, 1, 3)))
    return axes @ axes.transpose(0, 2, 1)


def test_eigenvalues_and_vectors_match_lapack_on_random_covariances():
    mats = _covariances(2000, 0)
    got = _solve_all(mats)
    w, v = np.linalg.eigh(mats)
    spread = (w[:, 2] - w[:, 0])[:, None]
    np.testing.assert_allclose(got[:, :3], w, rtol=0, atol=1e-7 * spread.max())
    assert np.all(np.abs(got[:, :3] - w) <= 1e-6 * spread + 1e-300)
    normal, axis = got[:, 3:6], got[:, 6:9]
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(axis, axis=1), 1.0, atol=1e-9)
    # the same lines as LAPACK's (the sign of an eigenvector is free)
    well_separated = (w[:, 1] - w[:, 0] > 1e-3 * spread[:, 0]) & (w[:, 2] - w[:, 1] > 1e-3 * spread[:, 0])
    assert well_separated.mean() > 0.8
    cos_normal = np.abs((normal * v[:, :, 0]).sum(axis=1))[well_separated]
    cos_axis = np.abs((axis * v[:, :, 2]).sum(axis=1))[well_separated]
    assert cos_normal.min() > 1 - 1e-6 and cos_axis.min() > 1 - 1e-6


@pytest.mark.parametrize(
    ("diagonal", "normal", "axis"),
    [
        ((1.0, 1.0, 1.0), (0, 0, 1), (1, 0, 0)),  # isotropic: nothing is unique
        ((0.0, 0.0, 4.0), (1, 0, 0), (0, 0, 1)),  # a vertical line: the normal is free in x-y
        ((0.0, 4.0, 0.0), (0, 0, 1), (0, 1, 0)),  # a horizontal line: the normal nearest +z
        ((2.0, 2.0, 0.0), (0, 0, 1), (1, 0, 0)),  # a level disc: the axis is free in x-y
        ((0.0, 0.0, 0.0), (0, 0, 1), (1, 0, 0)),  # a single point
    ],
)
def test_repeated_eigenvalues_pick_the_documented_vectors(diagonal, normal, axis):
    got = _solve_all(np.diag(diagonal)[None].astype(float))[0]
    # a repeated pair is split by up to ~1e-8 of the spread (the cubic's arc cosine)
    np.testing.assert_allclose(np.sort(got[:3]), np.sort(diagonal), atol=1e-7)
    np.testing.assert_allclose(np.abs(got[3:6]), normal, atol=1e-9)
    np.testing.assert_allclose(np.abs(got[6:9]), axis, atol=1e-9)
