"""Random-hyperplane locality sensitive hashing (the paper's section 4.1.1).

``bits`` Gaussian hyperplanes through the origin of the (standardised, hence centred) feature
space; bit j of a point's code is 1 when its dot product with hyperplane j is positive. Codes
are plain integers in ``[0, 2**bits)``. A Hamming ball of radius h around a code is every code
that differs from it in at most h bits: a training point is sent to all of them.
"""

from __future__ import annotations

from itertools import combinations
from math import comb

import numpy as np
from numba import njit, prange

from stacklsh.arrays import dot_four, dot_one

MAX_BITS = 16


def make_hyperplanes(n_features: int, bits: int, seed: int = 0) -> np.ndarray:
    """``bits`` seeded random hyperplanes (normals), float32 of shape (bits, n_features).

    Examples
    --------
    >>> make_hyperplanes(256, 8, seed=1).shape
    (8, 256)
    """
    if not 1 <= bits <= MAX_BITS:
        raise ValueError(f"bits must be in [1, {MAX_BITS}], got {bits}")
    rng = np.random.default_rng(seed)
    return rng.standard_normal((bits, n_features)).astype(np.float32)


@njit(cache=True, nogil=True, fastmath=True)
def row_code(x, hyperplanes):
    """The code of one standardised row: bit j set where its dot product with hyperplane j is
    positive. Every path that hashes (fitting, online rows, fused inference) goes through this
    one function, so a row gets the same code whichever path computed it."""
    code = 0
    b, bits = 0, hyperplanes.shape[0]
    while b + 4 <= bits:
        s0, s1, s2, s3 = dot_four(x, hyperplanes, b)
        code |= (int(s0 > 0) << b) | (int(s1 > 0) << (b + 1)) | (int(s2 > 0) << (b + 2)) | (int(s3 > 0) << (b + 3))
        b += 4
    while b < bits:
        code |= int(dot_one(x, hyperplanes, b) > 0) << b
        b += 1
    return code


@njit(cache=True, parallel=True, nogil=True)
def _codes_kernel(X, hyperplanes):
    out = np.empty(X.shape[0], dtype=np.int64)
    for i in prange(X.shape[0]):
        out[i] = row_code(X[i], hyperplanes)
    return out


def hash_codes(X: np.ndarray, hyperplanes: np.ndarray) -> np.ndarray:
    """The integer code of every row of ``X``.

    Examples
    --------
    >>> planes = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    >>> hash_codes(np.array([[1.0, -1.0], [-1.0, 1.0], [2.0, 3.0]]), planes).tolist()
    [1, 2, 3]
    """
    X = np.ascontiguousarray(X, dtype=np.float32)
    return _codes_kernel(X, np.ascontiguousarray(hyperplanes, dtype=np.float32))


def ball_masks(bits: int, radius: int) -> np.ndarray:
    """XOR masks of the Hamming ball: every ``bits``-bit mask with at most ``radius`` ones.

    ``code ^ ball_masks(bits, radius)`` lists the ball around ``code``, the code itself first.

    Examples
    --------
    >>> ball_masks(3, 1).tolist()
    [0, 1, 2, 4]
    """
    if radius < 0 or radius > bits:
        raise ValueError(f"hamming radius must be in [0, bits={bits}], got {radius}")
    masks = [0]
    for r in range(1, radius + 1):
        for ones in combinations(range(bits), r):
            masks.append(sum(1 << j for j in ones))
    return np.array(masks, dtype=np.int64)


def ball_size(bits: int, radius: int) -> int:
    """Number of codes within Hamming distance ``radius``: sum of C(bits, i) for i <= radius.

    Examples
    --------
    >>> ball_size(8, 1), ball_size(4, 2)
    (9, 11)
    """
    return sum(comb(bits, r) for r in range(radius + 1))


def information_gain(codes: np.ndarray, labels: np.ndarray, n_classes: int) -> float:
    """Information gain (bits) of splitting labelled points by code: H(labels) - H(labels | code).

    The paper's future work: choose b and h by the information gain of the split they make.

    Examples
    --------
    >>> information_gain(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1]), 2)
    1.0
    """
    labels = np.asarray(labels, dtype=np.int64)

    def entropy(counts):
        p = counts[counts > 0] / counts.sum()
        return float(-(p * np.log2(p)).sum())

    total = entropy(np.bincount(labels, minlength=n_classes).astype(float))
    uniq, inverse = np.unique(codes, return_inverse=True)
    table = np.zeros((len(uniq), n_classes))
    np.add.at(table, (inverse, labels), 1)
    sizes = table.sum(axis=1)
    conditional = sum(sizes[i] / sizes.sum() * entropy(table[i]) for i in range(len(uniq)))
    return float(total - conditional)
