"""Spatial context for stacking (the paper's section 4.2), from voxel grids.

For every radius r, the cloud is binned into voxels of edge 2r/3; each voxel keeps the count
of each local label of its points, and a point reads the counts of the 3 x 3 x 3 voxels
around it (a cube of half-width r): the label distribution of its neighbourhood, in constant
time per point at any radius and with no neighbour list in memory. The same is read over the
x-y columns around the point (all heights: a facade's column is full of facade, the road's
is not), at the half-widths of :data:`COLUMN_RADII`.

What was tried on Oakland and left out, because it fits the training cloud better and the
test cloud worse (the final classifier learns from one scene): the mean local *scores* of a
neighbourhood (they carry the training subset's class mix; up to half the test accuracy
lost), shares apart for the layer below and the layer above (-0.04), log counts (neutral).
"""

from __future__ import annotations

import numpy as np

from stacklsh.grid import block_sums, build_grid

#: Half-widths (m) of the column neighbourhoods read beside the cubes.
COLUMN_RADII = (0.5, 1.0, 2.0, 4.0)


def context_names(radii, classes) -> list[str]:
    """Column names of :func:`context_features`."""
    names = [f"own_score_{c}" for c in classes]
    for r in radii:
        names += [f"share_{c}@{r:g}" for c in classes]
    for r in COLUMN_RADII:
        names += [f"column_share_{c}@{r:g}" for c in classes]
    return names


def _shares(sums, out):
    np.divide(sums, np.maximum(sums.sum(axis=1, keepdims=True), 1.0), out=out, casting="same_kind")


def context_features(points: np.ndarray, scores: np.ndarray, radii) -> np.ndarray:
    """Context rows: own scores, then the label shares of the cube of each radius, then those
    of the x-y columns.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    scores : ndarray of shape (n, n_classes)
        Local scores of every point; a point's local label is their argmax.
    radii : sequence of float

    Examples
    --------
    >>> pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0]])
    >>> s = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    >>> context_features(pts, s, [0.5])[:, 2:4].tolist()
    [[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]]
    """
    points = np.asarray(points, dtype=np.float64)
    points = points - points.mean(axis=0) if len(points) else points
    scores = np.asarray(scores)
    n, c = scores.shape
    onehot = np.zeros((n, c))
    onehot[np.arange(n), scores.argmax(axis=1)] = 1.0
    # one float32 array, filled block by block: no wide float64 copy to stack and cast
    out = np.empty((n, c * (1 + len(radii) + len(COLUMN_RADII))), dtype=np.float32)
    out[:, :c] = scores
    cubes = [2.0 * r / 3.0 for r in radii]
    columns = [(2.0 * r / 3.0, 2.0 * r / 3.0, 1e9) for r in COLUMN_RADII]
    for k, cell in enumerate(cubes + columns, start=1):
        grid = build_grid(points, cell)
        _shares(block_sums(grid, onehot)[grid.point_voxel], out[:, k * c:(k + 1) * c])
    return out
