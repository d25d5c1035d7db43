"""Per-point features: spin images (the paper's), and grid eigen and height features (ours).

Spin images (Johnson & Hebert 1999; the paper's section 2.1)
    For a point p with unit normal n (PCA of its neighbourhood within the support radius r,
    oriented so that n_z >= 0, and n_x >= 0 on vertical surfaces where n_z is 0), every
    neighbour q within r gives beta = n . (q - p), the signed height along the normal, and
    alpha = sqrt(|q - p|^2 - beta^2), the distance from the normal axis. The image is the 2-D
    histogram of (alpha, beta) with alpha in [0, r) and beta in [-r, r), ``bins`` x ``bins``
    cells (alpha along rows), divided by the number of neighbours: its cells sum to 1. The
    paper's setting is r = 0.5 m, 16 x 16: cells of 3.125 cm in alpha and 6.25 cm in beta.
    Dense neighbourhoods are thinned to at most ``max_neighbours`` by taking every k-th
    neighbour; a point with fewer than ``min_neighbours`` neighbours gets an all-zero image
    and is counted in ``FeatureReport.sparse_points``.

    An image about the normal cannot tell a wall from the road: both are planes. The variant
    ``SpinImageConfig(vertical_axis=True)`` spins about +z instead; on Oakland it lifts the
    global linear SVM from 0.838 to 0.875 and the stacked LSH-4 SVM from 0.910 to 0.925
    (the paper: 0.897 and 0.928). It is not used by the named feature sets.

Eigen and height features (the extended configuration)
    At each scale s, the cloud is binned into voxels of edge 2s/3 and each point reads the
    first and second moments of the 3 x 3 x 3 voxels around it (a cube of half-width s), so
    the cost does not grow with s. From the covariance: linearity, planarity, scattering,
    omnivariance, eigen-entropy, change of curvature, verticality of the normal and of the
    principal axis, the point's height above the block mean, the z extent above and below the
    point, and the log count. Columns (x-y cells over all z) give the height above the lowest
    and below the highest point nearby, a stand-in for height above ground. A second, coarser
    spin image (1 m support, 8 x 8, at most 64 neighbours) is computed once per voxel of a
    10 cm voxel-downsampled copy, from that copy, and shared by the voxel's points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from stacklsh.grid import _find, _pack, block_min_max, block_sums, build_grid, voxel_downsample, voxel_neighbours


@dataclass(frozen=True)
class SpinImageConfig:
    """One spin image: support radius (m), bins a side, and neighbour limits."""

    radius: float = 0.5
    bins: int = 16
    max_neighbours: int = 256
    min_neighbours: int = 5
    source_cell: float = 0.0  # > 0: read neighbours from a cloud downsampled to this voxel edge
    per_voxel: bool = False  # with source_cell: one image per downsampled voxel, shared by its points
    vertical_axis: bool = False  # spin about +z instead of the PCA normal (a variant, not the paper's)


@dataclass(frozen=True)
class FeatureConfig:
    """What features a model computes. ``paper()`` and ``extended()`` are the two named sets."""

    name: str = "paper"
    spins: tuple[SpinImageConfig, ...] = (SpinImageConfig(),)
    eigen_scales: tuple[float, ...] = ()
    column_cells: tuple[float, ...] = ()

    @classmethod
    def paper(cls) -> "FeatureConfig":
        return cls()

    @classmethod
    def extended(cls) -> "FeatureConfig":
        return cls(
            name="extended",
            # the coarse image is one per 10 cm voxel, from 64 neighbours at most: half the cost
            # of one per point from 256, for -0.001 overall accuracy on Oakland
            spins=(SpinImageConfig(), SpinImageConfig(radius=1.0, bins=8, max_neighbours=64, source_cell=0.1, per_voxel=True)),
            eigen_scales=(0.25, 0.5, 1.0, 2.0),
            column_cells=(1.0, 4.0),
        )

    @classmethod
    def named(cls, name: str) -> "FeatureConfig":
        if name == "paper":
            return cls.paper()
        if name == "extended":
            return cls.extended()
        raise ValueError(f"unknown feature set {name!r}: expected 'paper' or 'extended'")


EIGEN_NAMES = (
    "linearity", "planarity", "scattering", "omnivariance", "eigenentropy", "curvature",
    "normal_verticality", "axis_verticality", "z_above_mean", "z_above_min", "z_below_max",
    "log_count", "log_spread",
)
COLUMN_NAMES = ("z_above_column_min", "z_below_column_max", "column_log_count")


def feature_names(config: FeatureConfig) -> list[str]:
    """Column names of :func:`compute_features` for ``config``."""
    names = []
    for s in config.spins:
        names += [f"spin{s.radius:g}_a{a}_b{b}" for a in range(s.bins) for b in range(s.bins)]
    for scale in config.eigen_scales:
        names += [f"{n}@{scale:g}" for n in EIGEN_NAMES]
    for cell in config.column_cells:
        names += [f"{n}@{cell:g}" for n in COLUMN_NAMES]
    return names


@dataclass(frozen=True)
class FeatureReport:
    """What feature computation met: points whose spin support held too few neighbours."""

    sparse_points: int


@njit(cache=True, inline="always")
def _cell_of(p, origin, cell):
    return (
        np.int64(np.floor((p[0] - origin[0]) / cell[0])),
        np.int64(np.floor((p[1] - origin[1]) / cell[1])),
        np.int64(np.floor((p[2] - origin[2]) / cell[2])),
    )


@njit(cache=True, parallel=True, nogil=True)
def _spin_kernel(images, queries, query_order, sorted_source, starts, table_keys, table_slots, origin, cell, radius, bins, max_nb, min_nb, vertical):
    # queries are visited voxel by voxel and the source points are stored voxel by voxel, so
    # neighbouring queries read the same, contiguous, cached candidates
    n = queries.shape[0]
    counts = np.zeros(n, dtype=np.int64)
    r2 = radius * radius
    inv_a = bins / radius
    inv_b = bins / (2.0 * radius)
    for t_i in prange(n):
        i = query_order[t_i]
        px, py, pz = queries[i, 0], queries[i, 1], queries[i, 2]
        cx, cy, cz = _cell_of(queries[i], origin, cell)
        slots = np.empty(27, dtype=np.int64)
        s = 0
        cnt = 0
        # pass 1: find the occupied voxels and count the neighbours, to thin dense supports evenly
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    slot = _find(table_keys, table_slots, _pack(cx + dx, cy + dy, cz + dz))
                    if slot < 0:
                        continue
                    slots[s] = slot
                    s += 1
                    for j in range(starts[slot], starts[slot + 1]):
                        ex = sorted_source[j, 0] - px
                        ey = sorted_source[j, 1] - py
                        ez = sorted_source[j, 2] - pz
                        if ex * ex + ey * ey + ez * ez <= r2:
                            cnt += 1
        counts[i] = cnt
        if cnt < min_nb:
            continue
        stride = (cnt + max_nb - 1) // max_nb
        # pass 2: gather the thinned offsets (about p, for precision) and their moments
        offsets = np.empty((min(cnt, max_nb) + 1, 3))
        m = 0
        k = 0
        s1 = np.zeros(3)
        s2 = np.zeros((3, 3))
        for t in range(s):
            slot = slots[t]
            for j in range(starts[slot], starts[slot + 1]):
                ex = sorted_source[j, 0] - px
                ey = sorted_source[j, 1] - py
                ez = sorted_source[j, 2] - pz
                if ex * ex + ey * ey + ez * ez <= r2:
                    if k % stride == 0:
                        offsets[m, 0] = ex
                        offsets[m, 1] = ey
                        offsets[m, 2] = ez
                        m += 1
                    k += 1
        for t in range(m):
            for a in range(3):
                s1[a] += offsets[t, a]
                for b in range(a, 3):
                    s2[a, b] += offsets[t, a] * offsets[t, b]
        mean = s1 / m
        cov = np.empty((3, 3))
        for a in range(3):
            for b in range(a, 3):
                cov[a, b] = s2[a, b] / m - mean[a] * mean[b]
                cov[b, a] = cov[a, b]
        w, v = np.linalg.eigh(cov)
        nx, ny, nz = v[0, 0], v[1, 0], v[2, 0]
        if nz < 0 or (nz == 0 and nx < 0):
            nx, ny, nz = -nx, -ny, -nz
        if vertical:
            nx, ny, nz = 0.0, 0.0, 1.0
        weight = 1.0 / m
        for t in range(m):
            ex, ey, ez = offsets[t, 0], offsets[t, 1], offsets[t, 2]
            beta = nx * ex + ny * ey + nz * ez
            alpha = np.sqrt(max(ex * ex + ey * ey + ez * ez - beta * beta, 0.0))
            ia = min(int(alpha * inv_a), bins - 1)
            ib = min(max(int((beta + radius) * inv_b), 0), bins - 1)
            images[i, ia * bins + ib] += weight
    return counts


def spin_images(points: np.ndarray, config: SpinImageConfig = SpinImageConfig(), out: np.ndarray | None = None):
    """Spin images of every point of ``points`` (float64 (n, 3)), within the same cloud.

    Returns the images, float32 of shape (n, bins * bins), and the neighbour count of each point.
    ``out``, a zeroed float32 (n, bins * bins) array or a column slice of one, receives the
    images in place (so the features of a cloud are written once, into one array).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> plane = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)]
    >>> images, counts = spin_images(plane)
    >>> images.shape, bool(np.allclose(images.sum(axis=1)[counts >= 5], 1.0))
    ((2000, 256), True)
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    per_voxel = False
    if config.source_cell <= 0:
        source = points
    else:
        source, voxel_of_point = voxel_downsample(points, config.source_cell, with_voxels=True)
        per_voxel = config.per_voxel
    queries = source if per_voxel else points
    grid = build_grid(source, config.radius)
    query_order = grid.order if queries is source else build_grid(queries, config.radius, grid.origin).order
    images = np.zeros((len(queries), config.bins**2), np.float32) if per_voxel or out is None else out
    counts = _spin_kernel(
        images, queries, query_order, np.ascontiguousarray(source[grid.order]), grid.starts, grid.table_keys, grid.table_slots, grid.origin, grid.cell,
        float(config.radius), int(config.bins), int(config.max_neighbours), int(config.min_neighbours),
        bool(config.vertical_axis),
    )
    if per_voxel:  # every point takes its voxel's image
        images = np.take(images, voxel_of_point, axis=0, out=out)
        counts = counts[voxel_of_point]
    return images, counts


def _moment_columns(points: np.ndarray) -> np.ndarray:
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return np.column_stack([np.ones(len(points)), x, y, z, x * x, x * y, x * z, y * y, y * z, z * z])


def eigen_features(points: np.ndarray, scale: float, moments: np.ndarray | None = None) -> np.ndarray:
    """The :data:`EIGEN_NAMES` features of every point, over a cube of half-width ``scale``.

    Every point of a voxel shares its 3 x 3 x 3 block, so the eigen decomposition runs once
    a voxel; only the point's own height is read per point.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    grid = build_grid(points, 2.0 * scale / 3.0)
    neighbours = voxel_neighbours(grid)
    sums = block_sums(grid, _moment_columns(points) if moments is None else moments, neighbours)
    n = sums[:, 0]
    mean = sums[:, 1:4] / n[:, None]
    cov = np.empty((len(sums), 3, 3))
    for a, b, c in ((0, 0, 4), (0, 1, 5), (0, 2, 6), (1, 1, 7), (1, 2, 8), (2, 2, 9)):
        cov[:, a, b] = cov[:, b, a] = sums[:, c] / n - mean[:, a] * mean[:, b]
    w, v = np.linalg.eigh(cov)
    w = np.clip(w, 1e-12, None)
    l3, l2, l1 = w[:, 0], w[:, 1], w[:, 2]
    total = l1 + l2 + l3
    e = w / total[:, None]
    per_voxel = np.column_stack([
        (l1 - l2) / l1,
        (l2 - l3) / l1,
        l3 / l1,
        np.cbrt(e[:, 0] * e[:, 1] * e[:, 2]),
        -(e * np.log(e)).sum(axis=1),
        e[:, 0],
        1.0 - np.abs(v[:, 2, 0]),
        np.abs(v[:, 2, 2]),
        np.log(n),
        0.5 * np.log(total) - np.log(scale),
    ])
    zlo, zhi = block_min_max(grid, points[:, 2], neighbours)
    pv = grid.point_voxel
    z = points[:, 2]
    out = np.empty((len(points), len(EIGEN_NAMES)), dtype=np.float32)
    out[:, :8] = per_voxel[pv, :8]
    out[:, 8] = (z - mean[pv, 2]) / scale
    out[:, 9] = (z - zlo[pv]) / scale
    out[:, 10] = (zhi[pv] - z) / scale
    out[:, 11:] = per_voxel[pv, 8:]
    return out


def column_features(points: np.ndarray, cell: float) -> np.ndarray:
    """The :data:`COLUMN_NAMES` features: z extent of the 3 x 3 x-y columns around each point."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    grid = build_grid(points, (cell, cell, 1e9))
    neighbours = voxel_neighbours(grid)
    zlo, zhi = block_min_max(grid, points[:, 2], neighbours)
    n = block_sums(grid, np.ones((len(points), 1)), neighbours)[:, 0]
    pv = grid.point_voxel
    z = points[:, 2]
    return np.column_stack([z - zlo[pv], zhi[pv] - z, np.log(n[pv])]).astype(np.float32)


def compute_features(points: np.ndarray, config: FeatureConfig = FeatureConfig()) -> tuple[np.ndarray, FeatureReport]:
    """All features of ``config`` for every point of a cloud, float32 of shape (n, n_features).

    Coordinates are centred on the cloud's mean first, so float64 moments stay exact on
    georeferenced clouds.
    """
    pts = np.asarray(points, dtype=np.float64)
    pts = pts - pts.mean(axis=0)
    widths = [s.bins**2 for s in config.spins] + [len(EIGEN_NAMES)] * len(config.eigen_scales) + [len(COLUMN_NAMES)] * len(config.column_cells)
    # one allocation, each block written into its columns: big fresh arrays cost page faults
    F = np.zeros((len(pts), sum(widths)), dtype=np.float32)
    edges = np.cumsum([0] + widths)
    block = iter(zip(edges[:-1], edges[1:]))
    sparse = 0
    for spin in config.spins:
        a, b = next(block)
        _, counts = spin_images(pts, spin, out=F[:, a:b])
        if spin is config.spins[0]:
            sparse = int((counts < spin.min_neighbours).sum())
    if config.eigen_scales:
        moments = _moment_columns(pts)
        for scale in config.eigen_scales:
            a, b = next(block)
            F[:, a:b] = eigen_features(pts, scale, moments)
    for cell in config.column_cells:
        a, b = next(block)
        F[:, a:b] = column_features(pts, cell)
    return F, FeatureReport(sparse_points=sparse)
