"""Voxel hash grids: constant-time neighbourhood look-ups in x-y-z.

The paper's future work replaces kD-trees by a grid. Points are binned into voxels; an
open-addressing hash table maps a voxel's integer coordinates to its slot, so finding the
voxels around a point costs a fixed number of probes whatever the cloud size. Two kinds of
query sit on top:

- gathers (spin images) walk the points of the 27 voxels around a query point, with cell
  edge equal to the search radius;
- aggregates (eigen features, context) never touch single neighbours: every voxel keeps
  sums (or minima and maxima) of per-point values, and a point adds up the 27 voxels around
  it. Large radii then cost the same as small ones, and no neighbour list is ever stored.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

_OFFSET = 1 << 20  # voxel indices are stored biased by this, 21 bits an axis


class VoxelGrid(NamedTuple):
    """A cloud binned into voxels, with a hash table from voxel key to voxel slot.

    Attributes
    ----------
    origin : ndarray of shape (3,)
        Lower corner of voxel (0, 0, 0).
    cell : ndarray of shape (3,)
        Voxel edge along x, y and z (a huge z edge makes x-y columns).
    keys : ndarray of shape (n_voxels,)
        Packed voxel coordinates, sorted.
    starts : ndarray of shape (n_voxels + 1,)
        ``order[starts[v]:starts[v + 1]]`` are the points of voxel ``v``.
    order : ndarray of shape (n_points,)
        Point indices sorted by voxel.
    point_voxel : ndarray of shape (n_points,)
        Voxel slot of every point.
    table_keys, table_slots : ndarray of shape (table_size,)
        Open-addressing hash table (``table_size`` is a power of two).
    """

    origin: np.ndarray
    cell: np.ndarray
    keys: np.ndarray
    starts: np.ndarray
    order: np.ndarray
    point_voxel: np.ndarray
    table_keys: np.ndarray
    table_slots: np.ndarray

    @property
    def n_voxels(self) -> int:
        return int(self.keys.shape[0])


@njit(cache=True, inline="always")
def _pack(ix, iy, iz):
    return ((ix + _OFFSET) << 42) | ((iy + _OFFSET) << 21) | (iz + _OFFSET)


@njit(cache=True, inline="always")
def _hash(key, mask):
    # splitmix64 finaliser: spreads neighbouring voxels over the table
    h = np.uint64(key)
    h ^= h >> np.uint64(31)
    h *= np.uint64(0x7FB5D329728EA185)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x81DADEF4BC2DD44D)
    h ^= h >> np.uint64(33)
    return np.int64(h & np.uint64(mask))


@njit(cache=True, nogil=True)
def _build_table(keys, table_size):
    mask = table_size - 1
    table_keys = np.full(table_size, -1, dtype=np.int64)
    table_slots = np.full(table_size, -1, dtype=np.int64)
    for slot in range(keys.shape[0]):
        h = _hash(keys[slot], mask)
        while table_keys[h] != -1:
            h = (h + 1) & mask
        table_keys[h] = keys[slot]
        table_slots[h] = slot
    return table_keys, table_slots


@njit(cache=True, inline="always")
def _find(table_keys, table_slots, key):
    mask = table_keys.shape[0] - 1
    h = _hash(key, mask)
    while True:
        k = table_keys[h]
        if k == key:
            return table_slots[h]
        if k == -1:
            return -1
        h = (h + 1) & mask


@njit(cache=True, parallel=True, nogil=True)
def _voxel_coords(points, origin, cell):
    n = points.shape[0]
    out = np.empty((n, 3), dtype=np.int64)
    for i in prange(n):
        for a in range(3):
            out[i, a] = np.int64(np.floor((points[i, a] - origin[a]) / cell[a]))
    return out


def build_grid(points: np.ndarray, cell, origin: np.ndarray | None = None) -> VoxelGrid:
    """Bin ``points`` into voxels of edge ``cell`` (a number, or one edge per axis).

    Examples
    --------
    >>> pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.1, 0.1], [1.5, 0.0, 0.0]])
    >>> grid = build_grid(pts, 1.0)
    >>> grid.n_voxels, grid.point_voxel.tolist()
    (2, [0, 0, 1])
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    cell = np.broadcast_to(np.asarray(cell, dtype=np.float64), (3,)).copy()
    if not np.all(cell > 0):
        raise ValueError(f"voxel edge must be positive, got {cell}")
    if origin is None:
        origin = points.min(axis=0) if len(points) else np.zeros(3)
    origin = np.asarray(origin, dtype=np.float64)
    coords = _voxel_coords(points, origin, cell)
    if len(points) and (coords.min() < -_OFFSET or coords.max() >= _OFFSET):
        raise ValueError("cloud too large for its voxel edge (over 2**20 voxels along an axis)")
    packed = ((coords[:, 0] + _OFFSET) << 42) | ((coords[:, 1] + _OFFSET) << 21) | (coords[:, 2] + _OFFSET)
    order = np.argsort(packed, kind="stable")
    sorted_keys = packed[order]
    first = np.ones(len(sorted_keys), dtype=bool)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    keys = sorted_keys[first]
    starts = np.append(np.flatnonzero(first), len(sorted_keys)).astype(np.int64)
    point_voxel = np.empty(len(points), dtype=np.int64)
    point_voxel[order] = np.cumsum(first) - 1
    table_size = 1 << max(4, int(2 * max(len(keys), 1) - 1).bit_length())
    table_keys, table_slots = _build_table(keys, table_size)
    return VoxelGrid(origin, cell, keys, starts, order.astype(np.int64), point_voxel, table_keys, table_slots)


@njit(cache=True, parallel=True, nogil=True)
def _voxel_neighbours(keys, table_keys, table_slots, flat):
    """Slots of the 27 voxels around each voxel (-1 where empty); 9 around for flat (column) grids."""
    n = keys.shape[0]
    out = np.full((n, 27), -1, dtype=np.int64)
    mask21 = (1 << 21) - 1
    for v in prange(n):
        k = keys[v]
        ix = ((k >> 42) & mask21) - _OFFSET
        iy = ((k >> 21) & mask21) - _OFFSET
        iz = (k & mask21) - _OFFSET
        j = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    if flat and dz != 0:
                        continue
                    out[v, j] = _find(table_keys, table_slots, _pack(ix + dx, iy + dy, iz + dz))
                    j += 1
    return out


def voxel_neighbours(grid: VoxelGrid) -> np.ndarray:
    """For every voxel, the slots of the voxels of its 3x3x3 block (-1 where empty).

    Column j is the offset (dx, dy, dz) with j = 9 (dx + 1) + 3 (dy + 1) + (dz + 1), so
    ``[:, 0::3]`` is the layer below, ``[:, 1::3]`` the voxel's own layer, ``[:, 2::3]`` the
    layer above. Flat (column) grids have 9 columns, one a column offset.
    """
    flat = bool(grid.cell[2] >= 1e6)
    return _voxel_neighbours(grid.keys, grid.table_keys, grid.table_slots, flat)


@njit(cache=True, parallel=True, nogil=True)
def _block_sums(voxel_values, neighbours):
    n, k = voxel_values.shape[0], voxel_values.shape[1]
    out = np.zeros((n, k), dtype=voxel_values.dtype)
    for v in prange(n):
        for j in range(neighbours.shape[1]):
            u = neighbours[v, j]
            if u >= 0:
                for c in range(k):
                    out[v, c] += voxel_values[u, c]
    return out


@njit(cache=True, parallel=True, nogil=True)
def _block_min_max(voxel_min, voxel_max, neighbours):
    n = voxel_min.shape[0]
    lo = np.empty(n, dtype=voxel_min.dtype)
    hi = np.empty(n, dtype=voxel_max.dtype)
    for v in prange(n):
        a = np.inf
        b = -np.inf
        for j in range(neighbours.shape[1]):
            u = neighbours[v, j]
            if u >= 0:
                a = min(a, voxel_min[u])
                b = max(b, voxel_max[u])
        lo[v] = a
        hi[v] = b
    return lo, hi


def voxel_sums(grid: VoxelGrid, values: np.ndarray) -> np.ndarray:
    """Per-voxel sums of per-point ``values`` (n_points, k), float64 (n_voxels, k)."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    return _sorted_sums_kernel(values.reshape(len(values), -1), grid.order, grid.starts)


def voxel_min_max(grid: VoxelGrid, values: np.ndarray):
    """Per-voxel minimum and maximum of a per-point scalar."""
    return _sorted_min_max_kernel(np.ascontiguousarray(values, dtype=np.float64), grid.order, grid.starts)


def block_sums(grid: VoxelGrid, values: np.ndarray, neighbours: np.ndarray | None = None) -> np.ndarray:
    """For every voxel, the sum of per-point ``values`` over its 3x3x3 voxel block.

    Index the result with ``grid.point_voxel`` for per-point sums: every point of a voxel
    shares its block.

    Examples
    --------
    >>> pts = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [5.5, 0.5, 0.5]])
    >>> grid = build_grid(pts, 1.0)
    >>> block_sums(grid, np.ones((3, 1)))[grid.point_voxel, 0].tolist()
    [2.0, 2.0, 1.0]
    """
    if neighbours is None:
        neighbours = voxel_neighbours(grid)
    return _block_sums(voxel_sums(grid, values), np.ascontiguousarray(neighbours))


def block_min_max(grid: VoxelGrid, values: np.ndarray, neighbours: np.ndarray | None = None):
    """For every voxel, the minimum and maximum of a per-point scalar over its 3x3x3 block."""
    if neighbours is None:
        neighbours = voxel_neighbours(grid)
    vmin, vmax = voxel_min_max(grid, values)
    return _block_min_max(vmin, vmax, neighbours)


@njit(cache=True, parallel=True, nogil=True)
def _sorted_sums_kernel(values, order, starts):
    # the points are already sorted by voxel: a parallel segmented sum beats np.add.at
    n_vox = starts.shape[0] - 1
    k = values.shape[1]
    out = np.zeros((n_vox, k), dtype=np.float64)
    for v in prange(n_vox):
        for j in range(starts[v], starts[v + 1]):
            i = order[j]
            for c in range(k):
                out[v, c] += values[i, c]
    return out


@njit(cache=True, parallel=True, nogil=True)
def _sorted_min_max_kernel(values, order, starts):
    n_vox = starts.shape[0] - 1
    lo = np.full(n_vox, np.inf)
    hi = np.full(n_vox, -np.inf)
    for v in prange(n_vox):
        for j in range(starts[v], starts[v + 1]):
            x = values[order[j]]
            lo[v] = min(lo[v], x)
            hi[v] = max(hi[v], x)
    return lo, hi


def voxel_downsample(points: np.ndarray, cell: float, *, with_voxels: bool = False):
    """Centroids of the occupied voxels of edge ``cell`` (float64), and optionally the
    centroid index of every input point."""
    grid = build_grid(points, cell)
    sums = voxel_sums(grid, np.hstack([points.astype(np.float64), np.ones((len(points), 1))]))
    centroids = sums[:, :3] / sums[:, 3:4]
    return (centroids, grid.point_voxel) if with_voxels else centroids


@njit(cache=True, inline="always")
def _spread_bits(v):
    # the low 21 bits of v, moved to every third bit (Morton interleaving)
    v &= 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


@njit(cache=True, parallel=True, nogil=True)
def _morton_codes(coords):
    out = np.empty(coords.shape[0], dtype=np.int64)
    for i in prange(coords.shape[0]):
        out[i] = (_spread_bits(coords[i, 0]) << 2) | (_spread_bits(coords[i, 1]) << 1) | _spread_bits(coords[i, 2])
    return out


def grid_ladder(points: np.ndarray, base: float, levels, *, flat: bool = False) -> dict[int, VoxelGrid]:
    """Grids of edge ``base * 2**k`` for every k in ``levels``, over one cloud, from one sort.

    Points sorted along a Morton (Z-order) curve of the finest voxels stay sorted, and grouped
    voxel by voxel, for every coarser edge that doubles it: a voxel of edge 2c is eight voxels
    of edge c, consecutive on the curve. One sort serves the whole ladder, where a grid each
    would sort the cloud again. ``flat`` grids are x-y columns (every z in one voxel).
    Voxel keys are then in curve order, not sorted; everything but
    :func:`stacklsh.features.spin_images` (which builds its own) only looks keys up.

    Examples
    --------
    >>> pts = np.array([[0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [1.5, 0.0, 0.0]])
    >>> ladder = grid_ladder(pts, 0.5, [0, 1])
    >>> ladder[0].point_voxel.tolist(), ladder[1].point_voxel.tolist()
    ([0, 1, 2], [0, 0, 1])
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must have shape (n, 3) with n > 0, got {points.shape}")
    if not base > 0:
        raise ValueError(f"voxel edge must be positive, got {base}")
    origin = points.min(axis=0)
    cell = np.array([base, base, 1e9 if flat else base])
    coords = _voxel_coords(points, origin, cell)  # flat: z is 0 everywhere
    if coords.max() >= 1 << 21:
        raise ValueError("cloud too large for its voxel edge (over 2**21 voxels along an axis)")
    morton = _morton_codes(coords)
    order = np.argsort(morton)
    sorted_codes = morton[order]
    grids = {}
    for k in sorted(set(levels)):
        codes = sorted_codes >> (3 * k)
        first = np.ones(len(codes), dtype=bool)
        first[1:] = codes[1:] != codes[:-1]
        starts = np.append(np.flatnonzero(first), len(codes)).astype(np.int64)
        point_voxel = np.empty(len(points), dtype=np.int64)
        point_voxel[order] = np.cumsum(first) - 1
        voxel_coords = coords[order[starts[:-1]]] >> k
        keys = ((voxel_coords[:, 0] + _OFFSET) << 42) | ((voxel_coords[:, 1] + _OFFSET) << 21) | (voxel_coords[:, 2] + _OFFSET)
        table_size = 1 << max(4, int(2 * max(len(keys), 1) - 1).bit_length())
        table_keys, table_slots = _build_table(keys, table_size)
        edge = cell * np.array([2.0**k, 2.0**k, 1.0 if flat else 2.0**k])
        grids[k] = VoxelGrid(origin, edge, keys, starts, order.astype(np.int64), point_voxel, table_keys, table_slots)
    return grids


def ladder_levels(cells) -> tuple[float, list[int]] | None:
    """``(base, levels)`` when every edge of ``cells`` is the smallest times a power of two,
    else None."""
    cells = [float(c) for c in cells]
    if not cells:
        return None
    base = min(cells)
    levels = []
    for c in cells:
        k = round(np.log2(c / base))
        if abs(c - base * 2.0**k) > 1e-9 * c:
            return None
        levels.append(k)
    return base, levels


def grids_for(points: np.ndarray, cells, *, flat: bool = False) -> list[VoxelGrid]:
    """A grid for each voxel edge of ``cells``: one sort for a doubling ladder
    (:func:`grid_ladder`), else one :func:`build_grid` each. ``flat``: x-y columns."""
    ladder = ladder_levels(cells)
    if ladder is None or len(points) == 0:
        return [build_grid(points, (c, c, 1e9) if flat else c) for c in cells]
    base, levels = ladder
    grids = grid_ladder(points, base, levels, flat=flat)
    return [grids[k] for k in levels]


class GridCache:
    """The voxel grids of one centred cloud, by edge, for the stages of one inference to share.

    The eigen features and the context ask for grids of the same edges (a 0.5 m scale and a
    0.5 m radius both read voxels of 1/3 m). :meth:`prepare` builds every edge of a doubling
    ladder from one sort; :meth:`grids` returns them (building what is missing) and
    :meth:`neighbours` each grid's block table, computed once. It holds arrays of its one
    cloud and nothing else: made per call, passed explicitly, dropped after.
    """

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self._grids: dict[tuple[float, bool], VoxelGrid] = {}
        self._neighbours: dict[tuple[float, bool], np.ndarray] = {}

    @staticmethod
    def _key(cell, flat):
        return (round(float(cell), 12), bool(flat))

    def prepare(self, cells, *, flat: bool = False) -> None:
        """Build the grids of ``cells`` that are missing, one sort for a doubling ladder."""
        missing = sorted({c for c in map(float, cells) if self._key(c, flat) not in self._grids})
        if missing:
            for cell, grid in zip(missing, grids_for(self.points, missing, flat=flat), strict=True):
                self._grids[self._key(cell, flat)] = grid

    def grids(self, cells, *, flat: bool = False) -> list[VoxelGrid]:
        """The grid of every edge of ``cells`` (x-y columns when ``flat``)."""
        self.prepare(cells, flat=flat)
        return [self._grids[self._key(c, flat)] for c in cells]

    def neighbours(self, grid: VoxelGrid) -> np.ndarray:
        """:func:`voxel_neighbours` of one of this cache's grids, computed once."""
        key = self._key(grid.cell[0], grid.cell[2] >= 1e6)
        if self._grids.get(key) is not grid:
            return voxel_neighbours(grid)
        if key not in self._neighbours:
            self._neighbours[key] = voxel_neighbours(grid)
        return self._neighbours[key]
