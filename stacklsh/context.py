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
from numba import njit, prange

from stacklsh.grid import GridCache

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


@njit(cache=True, parallel=True, nogil=True)
def _block_label_shares(labels, order, starts, neighbours, n_classes):
    # label counts per voxel, then the shares over each voxel's block: every point of a voxel
    # has the same block, so the division runs once a voxel, not once a point
    n_vox = starts.shape[0] - 1
    counts = np.zeros((n_vox, n_classes), dtype=np.float64)
    for v in prange(n_vox):
        for j in range(starts[v], starts[v + 1]):
            counts[v, labels[order[j]]] += 1.0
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


@njit(cache=True, parallel=True, nogil=True)
def _gather_rows(out, first_column, per_voxel, point_voxel):
    for i in prange(point_voxel.shape[0]):
        v = point_voxel[i]
        for c in range(per_voxel.shape[1]):
            out[i, first_column + c] = per_voxel[v, c]


def context_features(points: np.ndarray, scores: np.ndarray, radii, *, grids: GridCache | None = None) -> np.ndarray:
    """Context rows: own scores, then the label shares of the cube of each radius, then those
    of the x-y columns.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    scores : ndarray of shape (n, n_classes)
        Local scores of every point; a point's local label is their argmax.
    radii : sequence of float
    grids : GridCache, optional
        Grids of the centred cloud, shared with the feature stage.

    Examples
    --------
    >>> pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0]])
    >>> s = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    >>> context_features(pts, s, [0.5])[:, 2:4].tolist()
    [[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]]
    """
    if grids is not None:
        if len(grids.points) != len(points):
            raise ValueError(f"the grid cache holds {len(grids.points)} points, the cloud {len(points)}")
    else:
        points = np.asarray(points, dtype=np.float64)
        grids = GridCache(points - points.mean(axis=0) if len(points) else points)
    scores = np.asarray(scores)
    n, c = scores.shape
    labels = scores.argmax(axis=1)
    # one float32 array, filled block by block: no wide float64 copy to stack and cast
    out = np.empty((n, c * (1 + len(radii) + len(COLUMN_RADII))), dtype=np.float32)
    out[:, :c] = scores
    # doubling radii share one sort of the cloud (grid_ladder), and the eigen features' grids
    # when the caller passes its cache
    cubes = grids.grids([2.0 * r / 3.0 for r in radii])
    columns = grids.grids([2.0 * r / 3.0 for r in COLUMN_RADII], flat=True)
    for k, grid in enumerate(cubes + columns, start=1):
        shares = _block_label_shares(labels, grid.order, grid.starts, grids.neighbours(grid), c)
        _gather_rows(out, k * c, shares, grid.point_voxel)
    return out
