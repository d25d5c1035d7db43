"""Spatial context for stacking (the paper's section 4.2), from voxel grids.

For every radius r, the cloud is binned into voxels of edge 2r/3; each voxel keeps the count
of each local label of its points, and a point reads the counts of the 3 x 3 x 3 voxels
around it (a cube of half-width r): the label distribution of its neighbourhood, in constant
time per point at any radius and with no neighbour list in memory. The same is read over the
x-y columns around the point (all heights: a facade's column is full of facade, the road's
is not), at the half-widths of :data:`COLUMN_RADII`.

The grids are the lattice's (:mod:`stacklsh.grid`): a radius' voxels, 2r/3, must be a whole
number of lattice quanta (r a multiple of 0.5 mm), and a point's shares are the same in every
frame moved by a multiple of :func:`context_lattice_unit` and in every part of the cloud that
holds its blocks (:func:`context_reach` around it).

What was tried on Oakland and left out, because it fits the training cloud better and the
test cloud worse (the final classifier learns from one scene): the mean local *scores* of a
neighbourhood (they carry the training subset's class mix; up to half the test accuracy
lost), shares apart for the layer below and the layer above (-0.04), log counts (neutral).
"""

from __future__ import annotations

import numpy as np

from stacklsh.arrays import argmax_rows, gather_rows
from stacklsh.grid import GridCache, finer_sums, lattice_unit
from stacklsh.jit import njit, prange

#: Half-widths (m) of the column neighbourhoods read beside the cubes.
COLUMN_RADII = (0.5, 1.0, 2.0, 4.0)


@njit(cache=True, parallel=True, nogil=True)
def _label_counts(labels, order, starts, n_classes):
    # every voxel's count of each label among its points
    n_vox = starts.shape[0] - 1
    counts = np.zeros((n_vox, n_classes), dtype=np.float64)
    for v in prange(n_vox):
        for j in range(starts[v], starts[v + 1]):
            counts[v, labels[order[j]]] += 1.0
    return counts


@njit(cache=True, parallel=True, nogil=True)
def _block_shares(counts, neighbours):
    # the label shares over each voxel's block: every point of a voxel has the same block, so
    # the division runs once a voxel, not once a point
    n_vox, n_classes = counts.shape
    shares = np.zeros((n_vox, n_classes), dtype=np.float32)
    for v in prange(n_vox):
        total = 0.0
        block = np.zeros(n_classes)
        for t in range(neighbours.shape[1]):
            u = neighbours[v, t]
            if u >= 0:
                for c in range(n_classes):
                    block[c] += counts[u, c]
                    total += counts[u, c]
        for c in range(n_classes):
            shares[v, c] = block[c] / max(total, 1.0)
    return shares


def _label_shares_by_grid(grids, blocks, labels, n_classes):
    """The label shares of every grid of ``blocks`` over each voxel's block, one grid at a
    time. A grid whose finer level came before it counts its voxels' labels from that
    level's voxels (whole numbers: the same counts), not from the points."""
    counted = {}
    for grid in blocks:
        below = counted.get(id(grid.finer)) if grid.finer is not None else None
        counts = finer_sums(grid, below) if below is not None else _label_counts(labels, grid.order, grid.starts, n_classes)
        counted[id(grid)] = counts
        yield grid, _block_shares(counts, grids.neighbours(grid))


@njit(cache=True, parallel=True, nogil=True)
def _linear_rows(rows, weights, intercept):
    # rows @ weights.T + intercept, summed in float64 row by row: a row's scores do not depend
    # on where it sits in the array (a BLAS product may round a row at a block's edge apart),
    # so a point scores the same in a tile as in the whole cloud
    n, c, k = rows.shape[0], rows.shape[1], weights.shape[0]
    out = np.empty((n, k), dtype=np.float32)
    for i in prange(n):
        for j in range(k):
            s = intercept[j]
            for t in range(c):
                s += rows[i, t] * weights[j, t]
            out[i, j] = s
    return out


def context_cells(radii, columns=COLUMN_RADII) -> list[float]:
    """The voxel edges (m) of the context of cube half-widths ``radii`` and column half-widths
    ``columns``: the cubes', then the columns' (2r/3)."""
    return [2.0 * r / 3.0 for r in radii] + [2.0 * r / 3.0 for r in columns]


def context_lattice_unit(radii, columns=COLUMN_RADII) -> float:
    """The lattice unit (m) of the context's grids (:func:`~stacklsh.grid.lattice_unit`)."""
    return lattice_unit(context_cells(radii, columns))


def context_reach(radii, columns=COLUMN_RADII) -> float:
    """The largest x-y distance (m) from a point to a point of its context blocks: a block of
    3 x 3 voxels (or columns) of edge c ends within 2c of the point along x and along y,
    2 c sqrt 2 away at most, for the largest c of :func:`context_cells`."""
    return 2.0 * float(np.sqrt(2.0)) * max(context_cells(radii, columns), default=0.0)


def _neighbourhood_grids(points, radii, columns, grids):
    # the cubes of every radius, then the x-y columns: the column blocks of the context rows
    if grids is not None:
        if points is not None and len(grids) != len(points):
            raise ValueError(f"the grid cache holds {len(grids)} points, the cloud {len(points)}")
    else:
        grids = GridCache.centred(points, context_lattice_unit(radii, columns))
    # doubling radii share one grouping of the cloud (grid_ladder), and the eigen features'
    # grids when the caller passes its cache
    cubes = grids.grids([2.0 * r / 3.0 for r in radii])
    return grids, cubes + (grids.grids([2.0 * r / 3.0 for r in columns], flat=True) if columns else [])


def context_scores(points: np.ndarray, scores: np.ndarray, radii, weights: np.ndarray, intercept: np.ndarray, *, columns=COLUMN_RADII, grids: GridCache | None = None) -> np.ndarray:
    """A linear classifier's scores of the context rows, ``context_features(...) @ weights.T
    + intercept`` (up to float rounding), without the rows: every point of a voxel has the
    same shares, so each voxel's shares meet their weights once and each point adds up the
    terms of its voxels. Float32 (n, len(weights)).

    Examples
    --------
    >>> pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0]])
    >>> s = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    >>> W = np.random.default_rng(0).standard_normal((3, 2 * (2 + len(COLUMN_RADII))))
    >>> bool(np.allclose(context_scores(pts, s, [0.5], W, np.ones(3)), context_features(pts, s, [0.5]) @ W.T + 1, atol=1e-5))
    True
    """
    grids, blocks = _neighbourhood_grids(points, radii, columns, grids)
    scores = np.asarray(scores)
    c = scores.shape[1]
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape[1:] != (c * (1 + len(blocks)),):
        raise ValueError(f"the weights take {weights.shape[1:]} columns, the context rows have {c * (1 + len(blocks))}")
    labels = argmax_rows(scores)
    out = _linear_rows(np.ascontiguousarray(scores), np.ascontiguousarray(weights[:, :c]), np.asarray(intercept, np.float64))
    no_intercept = np.zeros(len(weights))
    for k, (grid, shares) in enumerate(_label_shares_by_grid(grids, blocks, labels, c), start=1):
        terms = _linear_rows(shares, np.ascontiguousarray(weights[:, k * c : (k + 1) * c]), no_intercept)
        gather_rows(out, terms, grid.point_voxel, True)
    return out


def context_features(points: np.ndarray, scores: np.ndarray, radii, *, columns=COLUMN_RADII, grids: GridCache | None = None, rows=None) -> np.ndarray:
    """Context rows: own scores, then the label shares of the cube of each radius, then those
    of the x-y column of each half-width of ``columns``.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    scores : ndarray of shape (n, n_classes)
        Local scores of every point; a point's local label is their argmax.
    radii : sequence of float
    columns : sequence of float
        Half-widths (m) of the x-y columns (:data:`COLUMN_RADII` unless given; may be empty).
    grids : GridCache, optional
        Grids of the cloud on the lattice, shared with the feature stage (``points`` may
        then be None).
    rows : int ndarray, optional
        The points whose context rows are returned, in this order (every point's scores
        still make the neighbourhoods); None: every point.

    Examples
    --------
    >>> pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0]])
    >>> s = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    >>> context_features(pts, s, [0.5])[:, 2:4].tolist()
    [[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]]
    """
    grids, blocks = _neighbourhood_grids(points, radii, columns, grids)
    scores = np.asarray(scores)
    n, c = scores.shape
    labels = argmax_rows(scores)
    # one float32 array, filled block by block, of the rows asked for alone: no wide float64
    # copy to stack and cast, nor rows to select after
    out = np.empty((n if rows is None else len(rows), c * (1 + len(blocks))), dtype=np.float32)
    out[:, :c] = scores if rows is None else scores[rows]
    for k, (grid, shares) in enumerate(_label_shares_by_grid(grids, blocks, labels, c), start=1):
        gather_rows(out[:, k * c : (k + 1) * c], shares, grid.point_voxel if rows is None else grid.point_voxel[rows])
    return out
