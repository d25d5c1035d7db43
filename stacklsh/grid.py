"""Voxel grids: constant-time neighbourhood look-ups in x-y-z, on one fixed lattice.

The paper's future work replaces kD-trees by a grid. Points are binned into voxels, grouped
by hashing their packed voxel coordinates; the voxels around a voxel come from a merge over
the sorted keys (one x-y column's voxels are consecutive), so finding them costs a fixed
amount of work whatever the cloud size. Two kinds of query sit on top:

- gathers (spin images) walk the points of the voxels around a query point;
- aggregates (eigen features, context) never touch single neighbours: every voxel keeps
  sums (or minima and maxima) of per-point values, and a point adds up the 27 voxels around
  it. Large radii then cost the same as small ones, and no neighbour list is ever stored.

The lattice
    Coordinates are read as whole numbers of lattice quanta of 1/3000 m
    (:data:`UNITS_PER_METRE`, :func:`quantise`: ``rint(x * 3000)``), held in float64 (exact
    integers). Every voxel edge the model uses is a whole number of quanta (1/6 m = 500,
    0.25 m = 750, 0.4 m = 1200, 2/3 m = 2000, 4 m = 12000, ...), and a voxel index is the
    floor of a quantised coordinate over the edge: exact, so a point on a voxel face (LAS
    coordinates are multiples of 0.01 or 0.001 m, 30 or 3 quanta) goes to the same side in
    every frame. Voxels are aligned to multiples of their edge in the points' frame, which
    is the world's frame moved by a lattice point: :meth:`GridCache.centred` moves a cloud
    to ``rint(mean / U) * U`` for a lattice unit ``U`` that every edge divides
    (:func:`lattice_unit`, the least common multiple of the edges: 8 m for the named feature
    sets and the default context). Moving a cloud by a multiple of ``U``, or taking part of
    it, then leaves every voxel where it was. An edge that is not a whole number of quanta
    falls back to the float floor of ``quantised / (edge * 3000)``: such a grid is not on the
    lattice, and a point within rounding of one of its faces may fall on either side.
"""

from __future__ import annotations

import math

import numpy as np

from stacklsh.arrays import gather_rows
from stacklsh.featureset import LATTICE_UNIT
from stacklsh.jit import get_num_threads, njit, prange

_OFFSET = 1 << 20  # voxel indices are stored biased by this, 21 bits an axis

#: Voxels a grid numbers along one axis at most: a cloud wider than this many voxels of a
#: grid's edge is refused (ValueError) when the grid is built.
MAX_AXIS_VOXELS = _OFFSET

#: Lattice quanta per metre: coordinates are read as whole numbers of 1/3000 m.
UNITS_PER_METRE = 3000

#: Voxel edges of this size or more (m) are x-y columns: every z in one voxel.
FLAT_EDGE = 1e6

def cell_units(cell: float) -> int | None:
    """The voxel edge ``cell`` (m) in lattice quanta, or None when it is not a whole number of
    them (or is a column's edge).

    >>> cell_units(2 / 3), cell_units(0.4), cell_units(0.3333), cell_units(1e9)
    (2000, 1200, None, None)
    """
    cell = float(cell)
    if not (math.isfinite(cell) and 0 < cell < FLAT_EDGE):
        return None
    units = cell * UNITS_PER_METRE
    whole = round(units)
    return int(whole) if whole >= 1 and abs(units - whole) <= 1e-9 * units else None


def lattice_unit(cells) -> float:
    """The least common multiple (m) of the voxel edges ``cells``: moving a cloud by a multiple
    of it moves every one of their grids by whole voxels. ValueError for an edge that is not a
    whole number of lattice quanta (columns' edges, :data:`FLAT_EDGE` and over, are skipped:
    a column grid uses its x-y edge).

    >>> lattice_unit([1 / 6, 0.25, 0.4, 8 / 3, 4.0])
    8.0
    """
    lcm = 1
    for cell in cells:
        if float(cell) >= FLAT_EDGE:
            continue
        units = cell_units(cell)
        if units is None:
            raise ValueError(f"voxel edge {float(cell)!r} m is not a whole number of lattice quanta (1/{UNITS_PER_METRE} m)")
        lcm = math.lcm(lcm, units)
    return lcm / UNITS_PER_METRE


@njit(cache=True, nogil=True)
def _mean(points):
    n = points.shape[0]
    s0 = s1 = s2 = 0.0
    for i in range(n):
        s0, s1, s2 = s0 + points[i, 0], s1 + points[i, 1], s2 + points[i, 2]
    w = 1.0 / max(n, 1)
    return np.array([s0 * w, s1 * w, s2 * w])


def lattice_centre(points: np.ndarray, unit: float = LATTICE_UNIT) -> np.ndarray:
    """The lattice point near a cloud's mean: ``rint(mean / unit) * unit`` (float64 (3,)).

    For float64 coordinates ``x``, ``x - centre`` is exact: a multiple of 8 m is a multiple
    of the spacing of every float64 near a georeferenced coordinate.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if not unit > 0:
        raise ValueError(f"the lattice unit must be positive, got {unit!r}")
    if len(points) == 0:
        return np.zeros(3)
    return np.rint(_mean(points) / unit) * unit


#: the largest coordinate, in quanta, that :func:`quantise` takes (whole numbers in float64)
MAX_QUANTA = float(2**52)


@njit(cache=True, parallel=True, nogil=True)
def _quantised(points, centre, per_metre):
    out = np.empty(points.shape, dtype=np.float64)
    for i in prange(points.shape[0]):
        for a in range(3):
            out[i, a] = np.rint((points[i, a] - centre[a]) * per_metre)
    return out


def quantise(points: np.ndarray, centre=None) -> np.ndarray:
    """Coordinates in lattice quanta, ``rint((points - centre) * 3000)``, float64 of exact
    integers (``centre``, metres, a lattice point; the frame's own origin by default).

    >>> quantise(np.array([[0.01, -0.25, 1 / 6]])).tolist()
    [[30.0, -750.0, 500.0]]
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    centre = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
    units = _quantised(points, centre, float(UNITS_PER_METRE))
    # past 2**52 quanta float64 holds no whole numbers, and a voxel index would wrap around
    # its int64: such a cloud is refused, not gridded into nonsense
    if len(units) and not np.abs(units).max() < MAX_QUANTA:
        raise ValueError(f"cloud too large: a coordinate lies over {MAX_QUANTA / UNITS_PER_METRE:.3g} m from the cloud's centre")
    return units


class VoxelGrid:
    """A cloud binned into voxels.

    Attributes
    ----------
    origin : ndarray of shape (3,)
        Lower corner of voxel (0, 0, 0), metres in the points' frame (``base * cell``).
    cell : ndarray of shape (3,)
        Voxel edge along x, y and z (a huge z edge makes x-y columns).
    keys : ndarray of shape (n_voxels,)
        Packed voxel coordinates: sorted from :func:`build_grid`, in order of first
        appearance from :func:`grid_ladder`.
    starts : ndarray of shape (n_voxels + 1,)
        ``order[starts[v]:starts[v + 1]]`` are the points of voxel ``v``.
    order : ndarray of shape (n_points,)
        Point indices grouped by voxel (in input order within a voxel).
    point_voxel : ndarray of shape (n_points,)
        Voxel slot of every point.
    base : ndarray of shape (3,)
        Lattice index of voxel (0, 0, 0): a point's voxel along an axis is
        ``floor(quantised / cell_in_quanta)``, its packed key holds that minus ``base``.
    finer : VoxelGrid or None
        A ladder level's grid one rung below whose voxels make up this one's (the finer
        level the ladder built, or the cubes a column ladder groups): what is summed over
        this grid's voxels can be summed over those instead of over the points
        (:meth:`children`).

    A ladder level's ``order`` and ``starts`` are counted when first read: where every sum
    over its voxels comes from the finer level's, no pass over the points places them.
    """

    __slots__ = ("origin", "cell", "keys", "point_voxel", "base", "finer", "_parent", "_order", "_starts", "_children")

    def __init__(self, origin, cell, keys, starts, order, point_voxel, base, *, finer: VoxelGrid | None = None, parent: np.ndarray | None = None):
        if (finer is None) != (parent is None):
            raise ValueError("a finer grid comes with the parent slot of each of its voxels")
        self.origin, self.cell, self.keys, self.point_voxel, self.base = origin, cell, keys, point_voxel, base
        self.finer, self._parent = finer, parent
        self._order, self._starts, self._children = order, starts, None

    def _by_slot(self, slot_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # the entries of slot_of grouped by their slot here, stably: (order, starts)
        order, starts, _ = _counting_order(slot_of, np.arange(self.n_voxels), _n_pieces(len(slot_of)))
        return order, starts

    def _count_points(self) -> None:
        self._order, self._starts = self._by_slot(self.point_voxel)

    @property
    def order(self) -> np.ndarray:
        if self._order is None:
            self._count_points()
        return self._order

    @property
    def starts(self) -> np.ndarray:
        if self._starts is None:
            self._count_points()
        return self._starts

    @property
    def n_voxels(self) -> int:
        return int(self.keys.shape[0])

    def children(self) -> tuple[np.ndarray, np.ndarray]:
        """The voxels of :attr:`finer` grouped by this grid's voxel: ``(order, starts)``, as
        ``order`` and ``starts`` group the points (the finer slots of voxel ``v`` are
        ``order[starts[v]:starts[v + 1]]``), counted once."""
        if self.finer is None:
            raise ValueError("this grid has no finer level")
        if self._children is None:
            self._children = self._by_slot(self._parent)
        return self._children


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
def _table_width(n_keys):
    # a hash table's width: a power of two at least twice the keys (short probe runs), 16 at least
    width = 16
    while width < 2 * n_keys:
        width <<= 1
    return width


@njit(cache=True, parallel=True, nogil=True)
def _packed_keys(coords):
    out = np.empty(coords.shape[0], dtype=np.int64)
    for i in prange(coords.shape[0]):
        out[i] = _pack(coords[i, 0], coords[i, 1], coords[i, 2])
    return out


@njit(cache=True, parallel=True, nogil=True)
def _packed_keys_from(coords, base):
    out = np.empty(coords.shape[0], dtype=np.int64)
    for i in prange(coords.shape[0]):
        out[i] = _pack(coords[i, 0] - base[0], coords[i, 1] - base[1], coords[i, 2] - base[2])
    return out


@njit(cache=True, parallel=True, nogil=True)
def _unpacked(keys):
    out = np.empty((keys.shape[0], 3), dtype=np.int64)
    mask21 = (1 << 21) - 1
    for i in prange(keys.shape[0]):
        k = keys[i]
        out[i, 0] = ((k >> 42) & mask21) - _OFFSET
        out[i, 1] = ((k >> 21) & mask21) - _OFFSET
        out[i, 2] = (k & mask21) - _OFFSET
    return out


#: Entries below which a grouping or a counting sort runs in one piece (splitting costs a merge).
_SPLIT_ENTRIES = 16384


def _n_pieces(n: int) -> int:
    # one piece a thread, and none smaller than _SPLIT_ENTRIES (numba caches no kernel that
    # asks for its thread count itself)
    return max(1, min(get_num_threads(), n // _SPLIT_ENTRIES))


@njit(cache=True, nogil=True, inline="always")
def _group_of_key(table, k, n_groups):
    # the group of key k in an open-addressing table (width a power of two; each slot's key
    # and group side by side, so a probe reads one cache line), new group n_groups where the
    # table does not hold k yet
    mask = table.shape[0] - 1
    h = _hash(k, mask)
    while table[h, 0] != -1 and table[h, 0] != k:
        h = (h + 1) & mask
    if table[h, 0] == -1:
        table[h, 0] = k
        table[h, 1] = n_groups
    return table[h, 1]


@njit(cache=True, nogil=True, inline="always")
def _runs(keys, a, b):
    # the entries of keys[a:b] that differ from the one before: at least its distinct keys,
    # often a fraction of the entries in a locality-ordered cloud, so a table sized by them
    # is smaller and stays more in cache
    runs = 0
    last = -1
    for i in range(a, b):
        if keys[i] != last:
            runs += 1
            last = keys[i]
    return runs


@njit(cache=True, nogil=True, inline="always")
def _group_range(keys, a, b, distinct, first, group_of):
    # groups keys[a:b] into a hash table: new keys go to distinct[first + j] in order of
    # first appearance, each entry's group (numbered from 0) to group_of[i]; no probe where an
    # entry repeats the one before, as the points of a voxel do in a locality-ordered cloud
    table = np.full((_table_width(_runs(keys, a, b)), 2), -1, dtype=np.int64)
    n_groups = 0
    last_key, last_group = -1, -1
    for i in range(a, b):
        k = keys[i]
        if k != last_key:
            last_key, last_group = k, _group_of_key(table, k, n_groups)
            if last_group == n_groups:
                distinct[first + n_groups] = k
                n_groups += 1
        group_of[i] = last_group
    return n_groups


@njit(cache=True, parallel=True, nogil=True)
def _group_keys(keys, pieces):
    """The distinct values of ``keys`` in order of first appearance, and each entry's index
    among them: one hash probe an entry. Long inputs are grouped piece by piece in parallel,
    then the pieces' distinct keys, in piece order, into one table: the order of first
    appearance over the whole."""
    n = keys.shape[0]
    group_of = np.empty(n, dtype=np.int64)
    distinct = np.empty(n, dtype=np.int64)
    if pieces == 1:
        n_groups = _group_range(keys, 0, n, distinct, 0, group_of)
        return distinct[:n_groups].copy(), group_of
    size = (n + pieces - 1) // pieces
    local_keys = np.empty(n, dtype=np.int64)
    local_counts = np.zeros(pieces, dtype=np.int64)
    local_group = np.empty(n, dtype=np.int64)
    for p in prange(pieces):
        a, b = p * size, min(n, (p + 1) * size)
        local_counts[p] = _group_range(keys, a, b, local_keys, a, local_group)
    # the pieces' groups into the whole's, numbered in order of first appearance; its table
    # sized by the pieces' groups, often a fraction of the entries
    table = np.full((_table_width(local_counts.sum()), 2), -1, dtype=np.int64)
    to_whole = np.empty(n, dtype=np.int64)
    n_groups = 0
    for p in range(pieces):
        a = p * size
        for j in range(local_counts[p]):
            k = local_keys[a + j]
            to_whole[a + j] = _group_of_key(table, k, n_groups)
            if to_whole[a + j] == n_groups:
                distinct[n_groups] = k
                n_groups += 1
    for p in prange(pieces):
        a, b = p * size, min(n, (p + 1) * size)
        for i in range(a, b):
            group_of[i] = to_whole[a + local_group[i]]
    return distinct[:n_groups].copy(), group_of


@njit(cache=True, parallel=True, nogil=True)
def _counting_order(group_of, slot_of_group, pieces):
    """Points sorted by the slot of their group, stably, by counting: the order, the slots'
    starts into it, and every point's slot. Long inputs count piece by piece in parallel,
    each piece's points of a slot placed after those of the pieces before it."""
    n, n_slots = group_of.shape[0], slot_of_group.shape[0]
    size = (n + pieces - 1) // pieces
    point_slot = np.empty(n, dtype=np.int64)
    fill = np.zeros((pieces, n_slots), dtype=np.int64)
    for p in prange(pieces):
        for i in range(p * size, min(n, (p + 1) * size)):
            s = slot_of_group[group_of[i]]
            point_slot[i] = s
            fill[p, s] += 1
    starts = np.empty(n_slots + 1, dtype=np.int64)
    total = 0
    for s in range(n_slots):
        starts[s] = total
        for p in range(pieces):
            count = fill[p, s]
            fill[p, s] = total
            total += count
    starts[n_slots] = total
    order = np.empty(n, dtype=np.int64)
    for p in prange(pieces):
        at = fill[p]
        for i in range(p * size, min(n, (p + 1) * size)):
            s = point_slot[i]
            order[at[s]] = i
            at[s] += 1
    return order, starts, point_slot


@njit(cache=True, parallel=True, nogil=True)
def _voxel_coords(units, cell, pieces):
    # the floor of an exact integer over an exact integer edge is exact in float64 (the
    # quotient is within 2**-52 of itself, an edge below 2**20 keeps a non-integer one more
    # than 2**-20 from the next integer); a column's z is voxel 0. With the per-axis minima
    # and maxima of the voxel coordinates (zeros for no points), piece by piece in the same pass
    n = units.shape[0]
    out = np.empty((n, 3), dtype=np.int64)
    flat = cell[2] >= 1e6
    size = (n + pieces - 1) // pieces
    lows = np.zeros((pieces, 3), dtype=np.int64)
    highs = np.zeros((pieces, 3), dtype=np.int64)
    for p in prange(pieces):
        a, b = p * size, min(n, (p + 1) * size)
        if a >= b:
            continue
        lo = np.full(3, np.iinfo(np.int64).max)
        hi = np.full(3, np.iinfo(np.int64).min)
        for i in range(a, b):
            for axis in range(3):
                c = 0 if flat and axis == 2 else np.int64(np.floor(units[i, axis] / cell[axis]))
                out[i, axis] = c
                lo[axis] = min(lo[axis], c)
                hi[axis] = max(hi[axis], c)
        lows[p] = lo
        highs[p] = hi
    lo, hi = lows[0].copy(), highs[0].copy()
    for p in range(1, pieces):
        if p * size < n:
            for axis in range(3):
                lo[axis] = min(lo[axis], lows[p, axis])
                hi[axis] = max(hi[axis], highs[p, axis])
    return out, lo, hi


def _edges(cell) -> tuple[np.ndarray, np.ndarray]:
    """``(cell (m), cell in quanta)`` per axis, float64 (3,): a column's z edge stays huge."""
    cell = np.broadcast_to(np.asarray(cell, dtype=np.float64), (3,)).copy()
    if not np.all(cell > 0):
        raise ValueError(f"voxel edge must be positive, got {cell}")
    units = np.array([c if c >= FLAT_EDGE else (cell_units(c) or c * UNITS_PER_METRE) for c in cell], dtype=np.float64)
    return cell, units


def _check_range(lo, hi, base):
    # lo, hi: the voxel coordinates' per-axis minima and maxima
    if (lo - base).min() < -_OFFSET or (hi - base).max() >= _OFFSET:
        raise ValueError("cloud too large for its voxel edge (over 2**20 voxels along an axis)")


def grid_of_units(units: np.ndarray, cell, base: np.ndarray | None = None) -> VoxelGrid:
    """:func:`build_grid` of coordinates already in lattice quanta (:func:`quantise`).
    ``base``, another grid's, numbers the voxels as that grid does (keys comparable)."""
    units = np.ascontiguousarray(units, dtype=np.float64)
    if units.ndim != 2 or units.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {units.shape}")
    cell, edge = _edges(cell)
    coords, lo, hi = _voxel_coords(units, edge, _n_pieces(len(units)))
    base = lo if base is None else np.asarray(base, dtype=np.int64)
    if len(coords):
        _check_range(lo, hi, base)
    packed = _packed_keys_from(coords, base)
    first_seen, group_of = _group_keys(packed, _n_pieces(len(packed)))
    # sorting the distinct keys, then placing the points by counting, is a stable argsort
    # of the points' keys at a fraction of its cost: a voxel holds several points
    by_key = np.argsort(first_seen, kind="stable")
    keys = first_seen[by_key]
    rank = np.empty(len(keys), dtype=np.int64)
    rank[by_key] = np.arange(len(keys))
    order, starts, point_voxel = _counting_order(group_of, rank, _n_pieces(len(group_of)))
    return VoxelGrid(base * np.where(cell >= FLAT_EDGE, 0.0, cell), cell, keys, starts, order, point_voxel, base)


def build_grid(points: np.ndarray, cell) -> VoxelGrid:
    """Bin ``points`` (m) into voxels of edge ``cell`` (a number, or one edge per axis; a z
    edge of :data:`FLAT_EDGE` or more makes x-y columns), aligned to multiples of the edge in
    the points' frame, by their quantised coordinates (see the module notes).

    Examples
    --------
    >>> pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.1, 0.1], [1.5, 0.0, 0.0]])
    >>> grid = build_grid(pts, 1.0)
    >>> grid.n_voxels, grid.point_voxel.tolist()
    (2, [0, 0, 1])

    A point on a face belongs to the voxel above it, whatever the frame (in float,
    0.3 / 0.1 is 2.9999999999999996):

    >>> pts = np.array([[0.29, 0, 0], [0.3, 0, 0]])
    >>> [build_grid(pts + [x, 0, 0], 0.1).point_voxel.tolist() for x in (0.0, 1000.0, 4.4e6)]
    [[0, 1], [0, 1], [0, 1]]
    """
    return grid_of_units(quantise(points), cell)


@njit(cache=True, nogil=True, inline="always")
def _column_bounds(keys, lo, hi, low_key, high_key):
    # one step of the merge: [lo, hi) moved forward to the sorted keys in low_key .. high_key
    # (the next query's range starts and ends no earlier than this one's)
    n_keys = keys.shape[0]
    while lo < n_keys and keys[lo] < low_key:
        lo += 1
    hi = max(hi, lo)
    while hi < n_keys and keys[hi] <= high_key:
        hi += 1
    return lo, hi


@njit(cache=True, parallel=True, nogil=True)
def column_runs(query_keys, keys, starts, reach):
    """For every query voxel, the runs of source points in the (2 reach + 1)^2 x-y columns
    around it, each over the 2 reach + 1 voxels in z: [begin, end) into the voxel-sorted points.

    Keys sort by x, then y, then z, so one column's voxels in a z range are consecutive slots
    and their points one contiguous run. A packed key is linear in the voxel coordinates, so
    the key range of a column is the query's key plus a constant: walking the sorted query
    keys, each column's bounds only move forward, a merge instead of a search per voxel.
    """
    n = query_keys.shape[0]
    side = 2 * reach + 1
    runs = np.empty((n, side * side, 2), dtype=np.int64)  # every entry is written
    chunk = 2048
    for first in prange((n + chunk - 1) // chunk):
        a, b = first * chunk, min((first + 1) * chunk, n)
        c = 0
        for dx in range(-reach, reach + 1):
            for dy in range(-reach, reach + 1):
                base = (dx << 42) + (dy << 21)
                lo = np.searchsorted(keys, query_keys[a] + base - reach)
                hi = lo
                for v in range(a, b):
                    lo, hi = _column_bounds(keys, lo, hi, query_keys[v] + base - reach, query_keys[v] + base + reach)
                    runs[v, c, 0] = starts[lo]
                    runs[v, c, 1] = starts[hi]
                c += 1
    return runs


@njit(cache=True, parallel=True, nogil=True)
def _voxel_neighbours(sorted_keys, slot_of_sorted, n_slots, flat):
    # column_runs' merge, each voxel's neighbours written as its 9 columns' bounds move
    # on: no runs array of the voxels' size written and read back (at 1/6 m, 52k voxels, the
    # two passes took 3.8 and 2.3 ms). Column c is offset (dx, dy) = divmod(c, 3) - 1, its
    # keys in z - 1 .. z + 1 consecutive among the sorted keys
    mask21 = (1 << 21) - 1
    n = sorted_keys.shape[0]
    width = 9 if flat else 27
    out = np.empty((n_slots, width), dtype=np.int32)  # half the bytes of int64 to write and read
    chunk = 2048
    for first in prange((n + chunk - 1) // chunk):
        a, b = first * chunk, min((first + 1) * chunk, n)
        for v in range(a, b):
            out[slot_of_sorted[v]] = -1
        c = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                base = (dx << 42) + (dy << 21)
                lo = np.searchsorted(sorted_keys, sorted_keys[a] + base - 1)
                hi = lo
                for v in range(a, b):
                    lo, hi = _column_bounds(sorted_keys, lo, hi, sorted_keys[v] + base - 1, sorted_keys[v] + base + 1)
                    row, z = slot_of_sorted[v], sorted_keys[v] & mask21
                    for j in range(lo, hi):
                        dz = (sorted_keys[j] & mask21) - z
                        out[row, c if flat else 3 * c + dz + 1] = slot_of_sorted[j]
                c += 1
    return out


def voxel_neighbours(grid: VoxelGrid) -> np.ndarray:
    """For every voxel, the slots of the voxels of its 3x3x3 block (-1 where empty), int32.

    Column j is the offset (dx, dy, dz) with j = 9 (dx + 1) + 3 (dy + 1) + (dz + 1), so
    ``[:, 0::3]`` is the layer below, ``[:, 1::3]`` the voxel's own layer, ``[:, 2::3]`` the
    layer above. Flat (column) grids have 9 columns, one a column offset.
    """
    flat = bool(grid.cell[2] >= 1e6)
    by_key = np.argsort(grid.keys, kind="stable")  # the identity for build_grid's sorted keys, which timsort sees at once
    sorted_keys = grid.keys[by_key]
    # the voxels of one x-y column are consecutive among sorted keys: the 9 columns' runs
    # over z - 1 .. z + 1, from the merge the spin images use (no hash probe per neighbour,
    # most of which would find an empty voxel)
    return _voxel_neighbours(sorted_keys, by_key, grid.n_voxels, flat)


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


def finer_sums(grid: VoxelGrid, finer_values: np.ndarray) -> np.ndarray:
    """Per-voxel sums of values per voxel of ``grid.finer`` (n_finer_voxels, k), float64
    (n_voxels, k): :func:`voxel_sums` of the points' values where those are each finer voxel's
    sums, and the same bit for bit where they are whole numbers (counts, moments in quanta),
    at the cost of a pass over the finer voxels instead of the points."""
    values = np.ascontiguousarray(finer_values, dtype=np.float64)
    return _sorted_sums_kernel(values.reshape(len(values), -1), *grid.children())


def finer_min_max(grid: VoxelGrid, finer_min: np.ndarray, finer_max: np.ndarray):
    """Per-voxel minimum and maximum from those of each voxel of ``grid.finer``: what
    :func:`voxel_min_max` gives, from the finer voxels instead of the points."""
    order, starts = grid.children()
    lo, _ = _sorted_min_max_kernel(np.ascontiguousarray(finer_min, dtype=np.float64), order, starts)
    _, hi = _sorted_min_max_kernel(np.ascontiguousarray(finer_max, dtype=np.float64), order, starts)
    return lo, hi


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


def block_counts(grid: VoxelGrid, neighbours: np.ndarray | None = None) -> np.ndarray:
    """For every voxel, the number of points in its 3x3x3 block (float64): ``block_sums`` of
    ones, from each voxel's run of the sorted points."""
    if neighbours is None:
        neighbours = voxel_neighbours(grid)
    return _block_sums(np.diff(grid.starts).astype(np.float64)[:, None], np.ascontiguousarray(neighbours))[:, 0]


def block_min_max(grid: VoxelGrid, values: np.ndarray, neighbours: np.ndarray | None = None, *, per_voxel=None):
    """For every voxel, the minimum and maximum of a per-point scalar over its 3x3x3 block.
    ``per_voxel``, each voxel's own (minimum, maximum) where known already (from
    :func:`finer_min_max`), spares the pass over the points."""
    if neighbours is None:
        neighbours = voxel_neighbours(grid)
    vmin, vmax = voxel_min_max(grid, values) if per_voxel is None else per_voxel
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


@njit(cache=True, parallel=True, nogil=True)
def _voxel_centroids(units, order, starts, cell, on_lattice):
    # each voxel's centroid in quanta, rounded to a whole quantum: the sums are of offsets
    # from the voxel's lower corner (from its first point off the lattice), whole numbers and
    # exact, so a centroid is the same in every frame and whatever the points' order
    n_vox = starts.shape[0] - 1
    out = np.empty((n_vox, 3))
    for v in prange(n_vox):
        first = order[starts[v]]
        n = starts[v + 1] - starts[v]
        for a in range(3):
            ref = np.floor(units[first, a] / cell[a]) * cell[a] if on_lattice else units[first, a]
            s = 0.0
            for j in range(starts[v], starts[v + 1]):
                s += units[order[j], a] - ref
            out[v, a] = ref + np.rint(s / n)
    return out


def downsample_units(units: np.ndarray, cell: float) -> tuple[np.ndarray, VoxelGrid]:
    """The centroids (quanta, rounded to whole quanta) of the occupied voxels of edge ``cell``
    of a cloud in lattice quanta, and its grid (``grid.point_voxel``: every point's centroid)."""
    grid = grid_of_units(units, cell)
    _, edge = _edges(cell)
    return _voxel_centroids(units, grid.order, grid.starts, edge, cell_units(cell) is not None), grid


def voxel_downsample(points: np.ndarray, cell: float, *, with_voxels: bool = False):
    """Centroids (m, to a lattice quantum) of the occupied voxels of edge ``cell``, and
    optionally the centroid index of every input point."""
    centroids, grid = downsample_units(quantise(points), cell)
    centroids = centroids / UNITS_PER_METRE
    return (centroids, grid.point_voxel) if with_voxels else centroids


def ladder_of_units(units: np.ndarray, base: float, levels, *, flat: bool = False) -> dict[int, VoxelGrid]:
    """:func:`grid_ladder` of coordinates already in lattice quanta. ``base`` must be a whole
    number of quanta: the coarser voxels are then the lattice's voxels of their edge."""
    units = np.ascontiguousarray(units, dtype=np.float64)
    if units.ndim != 2 or units.shape[1] != 3 or len(units) == 0:
        raise ValueError(f"points must have shape (n, 3) with n > 0, got {units.shape}")
    if not base > 0:
        raise ValueError(f"voxel edge must be positive, got {base}")
    if cell_units(base) is None:
        raise ValueError(f"a ladder's voxel edge must be a whole number of lattice quanta, got {base!r} m")
    top = max(levels)
    cell, edge = _edges((base, base, 1e9 if flat else base))
    coords, lo, hi = _voxel_coords(units, edge, _n_pieces(len(units)))  # flat: z is 0 everywhere
    # voxel (0, 0, 0) at a multiple of the coarsest edge: halving the indices (>> 1, a floor
    # also below zero) then gives each level's own lattice voxels
    origin = (lo >> top) << top
    _check_range(lo, hi, origin)
    # the finest voxels, and the voxel of each point
    keys, group_of = _group_keys(_packed_keys_from(coords, origin), _n_pieces(len(coords)))
    return _ladder_above(keys, group_of, origin, cell, levels, flat)


def column_ladder_of_grid(grid: VoxelGrid, levels) -> dict[int, VoxelGrid]:
    """:func:`ladder_of_units` of x-y columns (``flat``) whose base edge is ``grid``'s, a grid
    of cubes: its columns group the grid's voxels by x-y, so only its voxels are grouped, not
    the points (the same grids, slots in the same order: a column's first point is the first
    point of the first of its voxels)."""
    if grid.cell[2] >= FLAT_EDGE:
        raise ValueError("the grid is of columns already")
    top = max(levels)
    coords = _unpacked(grid.keys)
    coords += grid.base
    coords[:, 2] = 0
    lo, hi = (coords.min(axis=0), coords.max(axis=0)) if len(coords) else (np.zeros(3, np.int64),) * 2
    origin = (lo >> top) << top
    _check_range(lo, hi, origin)
    keys, parent = _group_keys(_packed_keys_from(coords, origin), _n_pieces(len(coords)))
    cell = np.array([grid.cell[0], grid.cell[1], 1e9])
    return _ladder_above(keys, parent[grid.point_voxel], origin, cell, levels, True, grid, parent)


def _ladder_above(keys, group_of, origin, cell, levels, flat, finer=None, finer_parent=None):
    # the grids of the levels wanted, from the finest voxels' keys (packed from ``origin``, a
    # multiple of the coarsest edge) and every point's voxel among them; each wanted level
    # linked to the wanted level below it (or to ``finer``, whose voxel v lies in voxel
    # finer_parent[v] of the finest level), its points placed in order only when read
    wanted = set(levels)
    top = max(wanted)
    grids = {}
    # the last grid linked, and the slot here of each of its voxels (None: its own slots)
    below, slot_here = finer, finer_parent
    for k in range(top + 1):
        if k:  # the voxels of edge base * 2**k group those of the level below
            keys, parent = _group_keys(_packed_keys(_unpacked(keys) >> 1), _n_pieces(len(keys)))
            group_of = parent[group_of]
            if below is not None:
                slot_here = parent if slot_here is None else parent[slot_here]
        if k in wanted:
            scale = np.array([2.0**k, 2.0**k, 1.0 if flat else 2.0**k])
            level_base = origin >> k
            grids[k] = VoxelGrid(level_base * np.where(flat, [1, 1, 0], 1) * cell * scale, cell * scale, keys, None, None, group_of, level_base,
                                 finer=below, parent=slot_here)
            below, slot_here = grids[k], None
    return grids


def grid_ladder(points: np.ndarray, base: float, levels, *, flat: bool = False) -> dict[int, VoxelGrid]:
    """Grids of edge ``base * 2**k`` for every k in ``levels``, over one cloud, without a sort.

    A voxel of edge 2c is eight voxels of edge c: the points are grouped into the finest
    voxels by hashing their keys, each coarser level groups the voxels of the level below,
    and counting places the points voxel by voxel. Voxel slots are in order of first
    appearance (keys unsorted); everything but :func:`stacklsh.features.spin_images` (which
    builds its own grid) only looks keys up. ``flat`` grids are x-y columns (every z in one
    voxel). Every level is the grid :func:`build_grid` makes of its edge (``base`` must be a
    whole number of lattice quanta).

    Examples
    --------
    >>> pts = np.array([[0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [1.5, 0.0, 0.0]])
    >>> ladder = grid_ladder(pts, 0.5, [0, 1])
    >>> ladder[0].point_voxel.tolist(), ladder[1].point_voxel.tolist()
    ([0, 1, 2], [0, 0, 1])
    """
    return ladder_of_units(quantise(points), base, levels, flat=flat)


def ladder_levels(cells) -> tuple[float, list[int]] | None:
    """``(base, levels)`` when every edge of ``cells`` is the smallest times a power of two,
    and the smallest a whole number of lattice quanta, else None."""
    cells = [float(c) for c in cells]
    if not cells:
        return None
    base = min(cells)
    if cell_units(base) is None:
        return None
    levels = []
    for c in cells:
        k = round(np.log2(c / base))
        if abs(c - base * 2.0**k) > 1e-9 * c:
            return None
        levels.append(k)
    return base, levels


def grids_of_units(units: np.ndarray, cells, *, flat: bool = False) -> list[VoxelGrid]:
    """A grid for each voxel edge of ``cells`` over a cloud in lattice quanta: one grouping for
    a doubling ladder (:func:`ladder_of_units`), else one :func:`grid_of_units` each."""
    ladder = ladder_levels(cells)
    if ladder is None or len(units) == 0:
        return [grid_of_units(units, (c, c, 1e9) if flat else c) for c in cells]
    base, levels = ladder
    grids = ladder_of_units(units, base, levels, flat=flat)
    return [grids[k] for k in levels]


def grids_for(points: np.ndarray, cells, *, flat: bool = False) -> list[VoxelGrid]:
    """A grid for each voxel edge of ``cells`` (points in m): see :func:`grids_of_units`."""
    return grids_of_units(quantise(points), cells, flat=flat)


class GridCache:
    """The voxel grids of one cloud in lattice quanta, by edge, for the stages of one
    inference to share.

    ``units`` are the cloud's coordinates in lattice quanta (float64 of whole numbers) in a
    frame whose origin, ``centre`` (m), is a lattice point: :meth:`centred` makes them. The
    eigen features and the context ask for grids of the same edges (a 0.5 m scale and a
    0.5 m radius both read voxels of 1/3 m). :meth:`prepare` builds every edge of a doubling
    ladder from one grouping; :meth:`grids` returns them (building what is missing) and
    :meth:`neighbours` each grid's block table, computed once. It holds arrays of its one
    cloud and nothing else: made per call, passed explicitly, dropped after.
    """

    def __init__(self, units: np.ndarray, centre=None):
        self.units = np.ascontiguousarray(units, dtype=np.float64)
        self.centre = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
        self._grids: dict[tuple[float, bool], VoxelGrid] = {}
        self._neighbours: dict[tuple[float, bool], np.ndarray] = {}

    @classmethod
    def centred(cls, points: np.ndarray, unit: float = LATTICE_UNIT) -> GridCache:
        """The cache of a cloud (m) moved to the lattice point near its mean
        (:func:`lattice_centre` of ``unit``, a multiple of every edge the caller asks for) and
        quantised: the one frame every stage shares."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        centre = lattice_centre(points, unit)
        return cls(quantise(points, centre), centre)

    def __len__(self) -> int:
        return len(self.units)

    @property
    def points(self) -> np.ndarray:
        """The quantised coordinates in metres, in the cache's frame."""
        return self.units / UNITS_PER_METRE

    def take(self, order: np.ndarray) -> GridCache:
        """A cache (no grids yet) of the points in ``order``, in the same frame."""
        units = np.empty((len(order), 3), dtype=np.float64)
        gather_rows(units, self.units, order)  # in parallel: fancy indexing took 2 ms of a 100k inference
        return GridCache(units, self.centre)

    @staticmethod
    def _key(cell, flat):
        return (round(float(cell), 12), bool(flat))

    def prepare(self, cells, *, flat: bool = False) -> None:
        """Build the grids of ``cells`` that are missing, one grouping for a doubling ladder."""
        missing = sorted({c for c in map(float, cells) if self._key(c, flat) not in self._grids})
        if not missing:
            return
        ladder = ladder_levels(missing) if flat and len(self.units) else None
        cubes = self._grids.get(self._key(ladder[0], False)) if ladder else None
        if cubes is not None:  # columns over the cubes of their base edge: voxels grouped, not points
            by_level = column_ladder_of_grid(cubes, ladder[1])
            made = [by_level[k] for k in ladder[1]]
        else:
            made = grids_of_units(self.units, missing, flat=flat)
        for cell, grid in zip(missing, made, strict=True):
            self._grids[self._key(cell, flat)] = grid

    def grids(self, cells, *, flat: bool = False) -> list[VoxelGrid]:
        """The grid of every edge of ``cells`` (x-y columns when ``flat``)."""
        self.prepare(cells, flat=flat)
        return [self._grids[self._key(c, flat)] for c in cells]

    def neighbours(self, grid: VoxelGrid) -> np.ndarray:
        """:func:`voxel_neighbours` of one of this cache's grids, computed once."""
        key = self._key(grid.cell[0], grid.cell[2] >= FLAT_EDGE)
        if self._grids.get(key) is not grid:
            return voxel_neighbours(grid)
        if key not in self._neighbours:
            self._neighbours[key] = voxel_neighbours(grid)
        return self._neighbours[key]
