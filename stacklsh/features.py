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
    ``SpinImageConfig(vertical_axis=True)`` spins about +z instead (and needs no normal): the
    feature set "paper-z", our variant beside the paper's (docs/BENCHMARKS.md has its rows).
    The extended and compact sets spin about the normal: about +z their fine image helps
    batch fits but hurts online ones.

Eigen and height features (the extended configuration)
    At each scale s, the cloud is binned into voxels of edge 2s/3 and each point reads the
    first and second moments of the 3 x 3 x 3 voxels around it (a cube of half-width s), so
    the cost does not grow with s. From the covariance (of whole quanta about the voxel's
    corner, summed exactly): linearity, planarity, scattering,
    omnivariance, eigen-entropy, change of curvature, verticality of the normal and of the
    principal axis, the point's height above the block mean, the z extent above and below the
    point (in units of the scale: bounded, a height above the local ground within the block),
    and the log of the block's spread against its scale. No feature counts points: how many a
    neighbourhood holds depends on the range to the scanner and its speed, not on what the
    surface is, and a model that reads counts learns the training street's distances. Nor
    does a named set read heights that grow without bound: columns (``column_cells``: x-y
    cells over all z, the height above the lowest and below the highest point nearby) tell
    a building's height, which a linear learner carries from the training street into every
    other street (revision 4 left both out; docs/BENCHMARKS.md has what each was worth). The 0.5 m spin
    image is thinned to at most 64 neighbours. A second, coarser one (1 m support,
    8 x 8, at most 32 neighbours) is computed once per voxel of a 40 cm voxel-downsampled
    copy, from that copy, and shared by the voxel's points. (Revision 2 of the set brought
    these limits and the per-voxel image, revision 3 the lattice below, revision 4 the 4 m
    scale and no counts; see
    :data:`~stacklsh.featureset.FEATURE_REVISIONS`.)

The compact set
    The extended set without its 0.5 m spin image: the 1 m image and the eigen features, 124
    a point against 380. As accurate on Oakland's test cloud, more so on the rest of the
    city (the fine image learns the training street): BEST's set and FLEET's. About a third
    of the extended set's work to learn a point, and two thirds to label one.

The lattice (revision 2 of "paper", "paper-z" and "compact", revision 3 of "extended")
    Every feature is computed from the cloud's coordinates in lattice quanta of 1/3000 m
    (:mod:`stacklsh.grid`), moved to a lattice point near its mean: every grid (spin images'
    neighbour grids, the 40 cm downsampling, eigen and column grids, the context's) is
    aligned to multiples of its edge, a point on a voxel face always falls on the same side,
    spin image offsets, distances and bins are computed from whole quanta, downsampled
    centroids and eigen moments are exact sums. Moving the cloud by a multiple of the lattice
    unit (8 m for the named sets) or cutting it into parts, each with every point within
    :func:`~stacklsh.featureset.feature_reach` of it, leaves every feature as it was, bit for bit. Revisions before
    binned voxels from the cloud's lower corner and centred it on its mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stacklsh.arrays import gather_rows
from stacklsh.featureset import COLUMN_NAMES, EIGEN_NAMES, SPIN_CELLS_PER_RADIUS, FeatureConfig, SpinImageConfig, feature_cells, feature_names, locality_cell
from stacklsh.grid import (
    UNITS_PER_METRE,
    GridCache,
    block_min_max,
    cell_units,
    column_runs,
    downsample_units,
    finer_min_max,
    grid_of_units,
    lattice_unit,
    quantise,
    voxel_min_max,
    voxel_neighbours,
)
from stacklsh.jit import njit, prange
from stacklsh.linalg3 import sym3_normal_and_axis
from stacklsh.rowscore import scale_row, score_row


@dataclass(frozen=True)
class FeatureReport:
    """What feature computation met: points whose spin support held too few neighbours."""

    sparse_points: int


_SPIN_VOXELS_PER_TASK = 64  # query voxels of a parallel task (at most): its scratch arrays serve them all


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _spin_cells(inside, cnt, cx, cy, cz, px, py, pz, max_nb, ox, oy, oz, cell_of, radius, bins, vertical):
    """The image cells of a query's neighbours ``inside[:cnt]`` (indices into the candidates
    ``cx, cy, cz``) into ``cell_of``, after thinning to at most ``max_nb``; returns how many."""
    # dense supports are thinned evenly: every stride-th neighbour; offsets about p
    stride = (cnt + max_nb - 1) // max_nb
    m = 0
    for k in range(0, cnt, stride):
        j = inside[k]
        ox[m], oy[m], oz[m] = cx[j] - px, cy[j] - py, cz[j] - pz
        m += 1
    if vertical:  # the image spins about +z: no normal to estimate
        nx, ny, nz = 0.0, 0.0, 1.0
    else:
        # the moments in SIMD lanes (fastmath lets the sums reassociate)
        s0 = s1 = s2 = s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for k in range(m):
            ex, ey, ez = ox[k], oy[k], oz[k]
            s0 += ex
            s1 += ey
            s2 += ez
            s00 += ex * ex
            s01 += ex * ey
            s02 += ex * ez
            s11 += ey * ey
            s12 += ey * ez
            s22 += ez * ez
        w = 1.0 / m
        mx, my, mz = s0 * w, s1 * w, s2 * w
        _, _, _, nx, ny, nz, _, _, _ = sym3_normal_and_axis(
            s00 * w - mx * mx, s01 * w - mx * my, s02 * w - mx * mz,
            s11 * w - my * my, s12 * w - my * mz, s22 * w - mz * mz,
        )
        if nz < 0 or (nz == 0 and nx < 0):
            nx, ny, nz = -nx, -ny, -nz
    # the cells in SIMD lanes (no store in the loop depends on another)
    inv_a = bins / radius
    inv_b = bins / (2.0 * radius)
    for k in range(m):
        ex, ey, ez = ox[k], oy[k], oz[k]
        beta = nx * ex + ny * ey + nz * ez
        alpha = np.sqrt(max(ex * ex + ey * ey + ez * ez - beta * beta, 0.0))
        ia = min(np.int64(alpha * inv_a), bins - 1)
        ib = min(max(np.int64((beta + radius) * inv_b), 0), bins - 1)
        cell_of[k] = ia * bins + ib
    return m


@njit(cache=True, parallel=True, nogil=True, fastmath=True)
def _spin_kernel(images, queries, query_order, query_starts, query_runs, sorted_source, radius, bins, max_nb, min_nb, vertical, scorer, scores, extra, tail):
    # queries are visited voxel by voxel: the queries of a voxel share its runs of candidates,
    # contiguous and hot in cache. With rows in ``scores`` (scoring): each image is built in
    # scratch, followed by the query's ``tail`` features, and that row is standardised and
    # scored by ``scorer`` (LinearTable.row_scorer), never written
    mean, inv_scale, hyperplanes, learner_of_code, coef, intercept, extra_coef = scorer
    scoring = scores.shape[0] > 0
    n_cells, n_tail = bins * bins, tail.shape[1]
    counts = np.zeros(queries.shape[0], dtype=np.int64)
    r2 = radius * radius
    n_vox, n_runs = query_starts.shape[0] - 1, query_runs.shape[1]
    per_task = min(_SPIN_VOXELS_PER_TASK, max(1, n_vox // 64))  # a small, dense cloud still makes many tasks
    for task in prange((n_vox + per_task - 1) // per_task):
        first, last = task * per_task, min((task + 1) * per_task, n_vox)
        # scratch for the task's largest candidate set, allocated once (per voxel, the
        # allocations cost a tenth of the kernel)
        most = 0
        for v in range(first, last):
            n_cand = 0
            for c in range(n_runs):
                n_cand += query_runs[v, c, 1] - query_runs[v, c, 0]
            most = max(most, n_cand)
        cx, cy, cz = np.empty(most), np.empty(most), np.empty(most)
        d2 = np.empty(most)
        inside = np.empty(most, dtype=np.int64)
        ox, oy, oz = np.empty(max_nb), np.empty(max_nb), np.empty(max_nb)  # the thinned neighbours' offsets
        cell_of = np.empty(max_nb, dtype=np.int64)
        row = np.zeros(n_cells + n_tail if scoring else 0, dtype=np.float32)  # the image, then the tail
        x = np.empty(n_cells + n_tail if scoring else 0, dtype=np.float32)
        for v in range(first, last):
            n_cand = 0
            for c in range(n_runs):
                for j in range(query_runs[v, c, 0], query_runs[v, c, 1]):
                    cx[n_cand] = sorted_source[j, 0]
                    cy[n_cand] = sorted_source[j, 1]
                    cz[n_cand] = sorted_source[j, 2]
                    n_cand += 1
            for t in range(query_starts[v], query_starts[v + 1]):
                i = query_order[t]
                px, py, pz = queries[i, 0], queries[i, 1], queries[i, 2]
                # every neighbour within the support, in source order: squared distances in
                # SIMD lanes, then a branch-free compaction
                for k in range(n_cand):
                    d2[k] = (cx[k] - px) ** 2 + (cy[k] - py) ** 2 + (cz[k] - pz) ** 2
                cnt = 0
                for k in range(n_cand):
                    inside[cnt] = k
                    cnt += d2[k] <= r2
                counts[i] = cnt
                m = _spin_cells(inside, cnt, cx, cy, cz, px, py, pz, max_nb, ox, oy, oz, cell_of, radius, bins, vertical) if cnt >= min_nb else 0
                weight = np.float32(1.0 / max(m, 1))
                if scoring:  # a sparse point's image is all zero, and scored all the same
                    for k in range(m):
                        row[cell_of[k]] += weight
                    for j in range(n_tail):
                        row[n_cells + j] = tail[i, j]
                    scale_row(row, mean, inv_scale, x)
                    score_row(x, hyperplanes, learner_of_code, coef, intercept, extra_coef, scores, extra, i)
                    for k in range(m):
                        row[cell_of[k]] = 0.0
                else:
                    for k in range(m):
                        images[i, cell_of[k]] += weight
    return counts


def spin_images(points: np.ndarray | None, config: SpinImageConfig = SpinImageConfig(), out: np.ndarray | None = None, *, units: np.ndarray | None = None):
    """Spin images of every point of ``points`` (float64 (n, 3)), within the same cloud.

    Returns the images, float32 of shape (n, bins * bins), and the neighbour count of each point.
    ``out``, a zeroed float32 (n, bins * bins) array or a column slice of one, receives the
    images in place (so the features of a cloud are written once, into one array).
    ``units``, the cloud in lattice quanta (:class:`~stacklsh.grid.GridCache`), stands for
    ``points``. The images are made from the quantised coordinates: every offset ``q - p``,
    distance test and bin is computed from whole numbers of quanta, exactly, so an image is
    the same in every frame and in every part of the cloud that holds its support.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> plane = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)]
    >>> images, counts = spin_images(plane)
    >>> images.shape, bool(np.allclose(images.sum(axis=1)[counts >= 5], 1.0))
    ((2000, 256), True)
    """
    points = quantise(points) if units is None else np.ascontiguousarray(units, dtype=np.float64)
    if config.source_cell > 0 and config.per_voxel:  # every point takes its voxel's image
        images, counts, voxel_of_point = _voxel_images(points, config)
        if out is None:
            out = np.empty((len(points), images.shape[1]), np.float32)
        gather_rows(out, images, voxel_of_point)
        return out, counts[voxel_of_point]
    source = points if config.source_cell <= 0 else downsample_units(points, config.source_cell)[0]
    if out is None:
        out = np.empty((len(points), config.bins**2), np.float32)
        out.fill(0.0)  # in order, before the kernel's scattered writes (see compute_features)
    return out, _run_spin_kernel(points, source, config, out, _NO_SCORER)


def _voxel_images(units: np.ndarray, config: SpinImageConfig):
    """The images of a per-voxel spin image (``config.per_voxel``): one per voxel of edge
    ``config.source_cell``, of the cloud downsampled to those voxels; with each voxel's
    neighbour count and the voxel of every point."""
    source, voxels = downsample_units(units, config.source_cell)
    images = np.empty((len(source), config.bins**2), np.float32)
    images.fill(0.0)  # in order, before the kernel's scattered writes (see compute_features)
    return images, _run_spin_kernel(source, source, config, images, _NO_SCORER), voxels.point_voxel


def spin_scores(points: np.ndarray | None, config: SpinImageConfig, scorer: tuple, tail: np.ndarray | None = None, *, units: np.ndarray | None = None):
    """Every point's spin image standardised, hashed and scored by the linear learners in the
    kernel that builds it, the images never written: the whole local stage in one pass over
    the cloud, without its n x bins^2 array.

    ``scorer`` is :meth:`stacklsh.local.LinearTable.row_scorer`'s. ``tail``, float32 (n, t),
    holds the rest of each point's feature row, after the image (:func:`trailing_features`);
    without it the image is the whole row (the paper's features). Returns the scores (n,
    n_classes), the extra term (n, len(extra_coef)) and each point's neighbour count: what
    :func:`spin_images`, the tail beside it, then
    :meth:`~stacklsh.local.LinearTable.fused_scores` give. ``units``: as for :func:`spin_images`.
    """
    if config.source_cell > 0:
        raise ValueError("spin_scores takes images of the cloud itself (no source_cell)")
    points = quantise(points) if units is None else np.ascontiguousarray(units, dtype=np.float64)
    if tail is not None:
        tail = np.ascontiguousarray(tail, dtype=np.float32)
        if tail.ndim != 2 or len(tail) != len(points):
            raise ValueError(f"the tail must have one row per point ({len(points)}), got shape {tail.shape}")
    width = config.bins**2 + (0 if tail is None else tail.shape[1])
    coef, extra_coef = scorer[4], scorer[6]
    if coef.shape[2] != width:
        raise ValueError(f"the learners take {coef.shape[2]} features, the image and its tail have {width}")
    scores = np.empty((len(points), coef.shape[1]), np.float32)
    extra = np.zeros((len(points), extra_coef.shape[0]), np.float32)
    counts = _run_spin_kernel(points, points, config, np.zeros((0, 0), np.float32), scorer, scores, extra, tail)
    return scores, extra, counts


# imaging, not scoring: no rows to score (the kernel's arguments keep one type either way)
_NO_SCORER = (
    np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 0), np.float32), np.zeros(0, np.int64),
    np.zeros((0, 0, 0), np.float32), np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32),
)


def _run_spin_kernel(queries, source, config, images, scorer, scores=None, extra=None, tail=None):
    # queries and source in lattice quanta: the kernel measures in quanta (whole numbers, so
    # offsets, squared distances and the neighbours' moments are exact). Voxels of half the
    # radius: the candidates of a query fill 2.5 radii a side (15.6 r^3, against 27 r^3 with
    # voxels of one radius) for the 4.2 r^3 of its ball
    grid = grid_of_units(source, config.radius / SPIN_CELLS_PER_RADIUS)
    query_grid = grid if queries is source else grid_of_units(queries, grid.cell, base=grid.base)
    runs = column_runs(query_grid.keys, grid.keys, grid.starts, SPIN_CELLS_PER_RADIUS)
    return _spin_kernel(
        images, queries, query_grid.order, query_grid.starts, runs, np.ascontiguousarray(source[grid.order]),
        float(config.radius) * UNITS_PER_METRE, int(config.bins), int(config.max_neighbours), int(config.min_neighbours), bool(config.vertical_axis),
        scorer, np.zeros((0, 0), np.float32) if scores is None else scores, np.zeros((0, 0), np.float32) if extra is None else extra,
        np.zeros((len(queries), 0), np.float32) if tail is None else tail,
    )


@njit(cache=True, nogil=True, inline="always")
def _lattice_corner(xyz, i, cell):
    # the lower corner of the lattice voxel of edge ``cell`` (quanta) that holds row i of xyz
    return np.floor(xyz[i, 0] / cell) * cell, np.floor(xyz[i, 1] / cell) * cell, np.floor(xyz[i, 2] / cell) * cell


@njit(cache=True, nogil=True, inline="always")
def _put_moments(ref, mom, v, r, sums):
    # voxel v's reference r and its count and moments ``sums`` (n, s0 .. s22), a row each
    ref[v, 0], ref[v, 1], ref[v, 2] = r
    for c in range(10):
        mom[v, c] = sums[c]


@njit(cache=True, parallel=True, nogil=True)
def _voxel_moments(units, order, starts, cell, on_lattice):
    # every voxel's reference (its lower corner on the lattice, else its first point) and
    # the count, first and second moments of its points' offsets from it, in quanta: whole
    # numbers, summed exactly whatever the order, the same in every frame
    n_vox = starts.shape[0] - 1
    ref = np.empty((n_vox, 3))
    mom = np.empty((n_vox, 10))
    for v in prange(n_vox):
        first = order[starts[v]]
        if on_lattice:
            r0, r1, r2 = _lattice_corner(units, first, cell)
        else:
            r0, r1, r2 = units[first, 0], units[first, 1], units[first, 2]
        s0 = s1 = s2 = s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for j in range(starts[v], starts[v + 1]):
            i = order[j]
            x, y, z = units[i, 0] - r0, units[i, 1] - r1, units[i, 2] - r2
            s0 += x
            s1 += y
            s2 += z
            s00 += x * x
            s01 += x * y
            s02 += x * z
            s11 += y * y
            s12 += y * z
            s22 += z * z
        _put_moments(ref, mom, v, (r0, r1, r2), (float(starts[v + 1] - starts[v]), s0, s1, s2, s00, s01, s02, s11, s12, s22))
    return ref, mom


@njit(cache=True, nogil=True, inline="always")
def _shifted_moments(mom, u, dx, dy, dz):
    # voxel u's count and first and second moments (a row of _voxel_moments) about a
    # reference moved by -(dx, dy, dz): (dx, dy, dz) is u's reference minus the new one. In
    # whole quanta, exact
    m, ax, ay, az = mom[u, 0], mom[u, 1], mom[u, 2], mom[u, 3]
    return (
        m, ax + m * dx, ay + m * dy, az + m * dz,
        mom[u, 4] + 2.0 * dx * ax + m * dx * dx, mom[u, 5] + dx * ay + dy * ax + m * dx * dy, mom[u, 6] + dx * az + dz * ax + m * dx * dz,
        mom[u, 7] + 2.0 * dy * ay + m * dy * dy, mom[u, 8] + dy * az + dz * ay + m * dy * dz, mom[u, 9] + 2.0 * dz * az + m * dz * dz,
    )


@njit(cache=True, parallel=True, nogil=True)
def _moments_from_finer(finer_ref, finer_mom, order, starts, cell):
    # _voxel_moments of a ladder level's voxels (lattice voxels of edge ``cell`` quanta) from
    # those of the level below: each voxel's reference is its lower corner, where the corner
    # of any of its finer voxels rounds down to, and its sums are its finer voxels' moved
    # there, whole numbers summed exactly: the same as from its points, bit for bit
    n_vox = starts.shape[0] - 1
    ref = np.empty((n_vox, 3))
    mom = np.empty((n_vox, 10))
    for v in prange(n_vox):
        r0, r1, r2 = _lattice_corner(finer_ref, order[starts[v]], cell)
        n = s0 = s1 = s2 = s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for j in range(starts[v], starts[v + 1]):
            u = order[j]
            t = _shifted_moments(finer_mom, u, finer_ref[u, 0] - r0, finer_ref[u, 1] - r1, finer_ref[u, 2] - r2)
            n, s0, s1, s2 = n + t[0], s0 + t[1], s1 + t[2], s2 + t[3]
            s00, s01, s02, s11, s12, s22 = s00 + t[4], s01 + t[5], s02 + t[6], s11 + t[7], s12 + t[8], s22 + t[9]
        _put_moments(ref, mom, v, (r0, r1, r2), (n, s0, s1, s2, s00, s01, s02, s11, s12, s22))
    return ref, mom


@njit(cache=True, parallel=True, nogil=True)
def _eigen_voxels(ref, mom, neighbours, scale):
    # the features every point of a voxel shares, from its block's moments about the voxel's
    # reference: each neighbour's sums moved by the offset between references, in whole
    # quanta (exact: the block's moments are the same in every frame). No fastmath here: a
    # reassociation could mix the references' absolute values into the sums
    n_vox = mom.shape[0]
    per_voxel = np.empty((n_vox, 10))
    log_scale = np.log(scale)
    per_m2 = 1.0 / (UNITS_PER_METRE * UNITS_PER_METRE)
    for v in prange(n_vox):
        n = s0 = s1 = s2 = s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for t in range(neighbours.shape[1]):
            u = neighbours[v, t]
            if u < 0:
                continue
            m = _shifted_moments(mom, u, ref[u, 0] - ref[v, 0], ref[u, 1] - ref[v, 1], ref[u, 2] - ref[v, 2])
            n, s0, s1, s2 = n + m[0], s0 + m[1], s1 + m[2], s2 + m[3]
            s00, s01, s02, s11, s12, s22 = s00 + m[4], s01 + m[5], s02 + m[6], s11 + m[7], s12 + m[8], s22 + m[9]
        mx, my, mz = s0 / n, s1 / n, s2 / n
        l3, l2, l1, _, _, nz, _, _, az = sym3_normal_and_axis(
            (s00 / n - mx * mx) * per_m2, (s01 / n - mx * my) * per_m2, (s02 / n - mx * mz) * per_m2,
            (s11 / n - my * my) * per_m2, (s12 / n - my * mz) * per_m2, (s22 / n - mz * mz) * per_m2,
        )
        l3, l2, l1 = max(l3, 1e-12), max(l2, 1e-12), max(l1, 1e-12)
        total = l1 + l2 + l3
        e3, e2, e1 = l3 / total, l2 / total, l1 / total
        per_voxel[v, 0] = (l1 - l2) / l1
        per_voxel[v, 1] = (l2 - l3) / l1
        per_voxel[v, 2] = l3 / l1
        per_voxel[v, 3] = np.cbrt(e1 * e2 * e3)
        per_voxel[v, 4] = -(e1 * np.log(e1) + e2 * np.log(e2) + e3 * np.log(e3))
        per_voxel[v, 5] = e3
        per_voxel[v, 6] = 1.0 - abs(nz)
        per_voxel[v, 7] = abs(az)
        per_voxel[v, 8] = 0.5 * np.log(total) - log_scale
        per_voxel[v, 9] = mz  # quanta above the voxel's reference
    return per_voxel


@njit(cache=True, nogil=True, inline="always")
def _put_eigen(row, at, z, v, per_voxel, ref_z, zlo, zhi, inv):
    # one scale's 12 features of a point of height z, in voxel v, into row[at:at + 12]. Heights
    # in quanta (whole numbers but the block mean), inv 1 / (scale in quanta)
    for c in range(8):
        row[at + c] = per_voxel[v, c]
    row[at + 8] = ((z - ref_z[v]) - per_voxel[v, 9]) * inv
    row[at + 9] = (z - zlo[v]) * inv
    row[at + 10] = (zhi[v] - z) * inv
    row[at + 11] = per_voxel[v, 8]


@njit(cache=True, parallel=True, nogil=True)
def _eigen_points(out, z, point_voxel, per_voxel, ref_z, zlo, zhi, inv_scale):
    # every scale's 12 features of a point in one visit of its row: scale s reads voxel
    # point_voxel[s, i] of the stacked tables and writes columns 12 s to 12 s + 11
    for i in prange(z.shape[0]):
        row = out[i]
        for s in range(point_voxel.shape[0]):
            _put_eigen(row, 12 * s, z[i], point_voxel[s, i], per_voxel, ref_z, zlo, zhi, inv_scale[s])


def eigen_features(points: np.ndarray | None, scale, out: np.ndarray | None = None, grid=None, neighbours=None, *, units: np.ndarray | None = None) -> np.ndarray:
    """The :data:`~stacklsh.featureset.EIGEN_NAMES` features of every point, over a cube of half-width ``scale``.

    Every point of a voxel shares its 3 x 3 x 3 block, so the eigen decomposition runs once
    a voxel; only the point's own height is read per point. ``out``, float32 (n, 12) or a
    column slice of a wider array, receives them in place; ``grid``, the cloud's grid of edge
    ``2 scale / 3`` (and its ``neighbours``), saves building it; ``units``, the cloud in
    lattice quanta (the grids' own), stands for ``points``.

    The moments are sums of whole quanta about each voxel's lower corner, so exact: the
    features are the same in every frame, whatever the points' order.

    ``scale`` may be a sequence of scales (``grid`` and ``neighbours`` then sequences too):
    their blocks of 12 columns side by side, each point's row written in one visit.
    """
    units = quantise(points) if units is None else np.ascontiguousarray(units, dtype=np.float64)
    scales = [float(scale)] if np.ndim(scale) == 0 else [float(s) for s in scale]
    grids = [grid] if np.ndim(scale) == 0 else list(grid) if grid is not None else [None] * len(scales)
    blocks = [neighbours] if np.ndim(scale) == 0 else list(neighbours) if neighbours is not None else [None] * len(scales)
    tables = _eigen_tables(units, scales, grids, blocks)
    if out is None:
        out = np.empty((len(units), len(EIGEN_NAMES) * len(scales)), dtype=np.float32)
    _eigen_points(out, np.ascontiguousarray(units[:, 2]), *tables)
    return out


def _eigen_tables(units, scales, grids, blocks):
    """What :func:`_eigen_points` reads beside the heights: every point's voxel at each scale
    (one numbering over the scales), each voxel's shared features, reference height and its
    block's lowest and highest point, and each scale's inverse, in quanta."""
    z = np.ascontiguousarray(units[:, 2])
    tables, refs, lows, highs, point_voxel, offset = [], [], [], [], np.empty((len(scales), len(units)), np.int64), 0
    finer = None  # the last scale's grid, moments, and its voxels' own lowest and highest points
    for k, (s, g, nb) in enumerate(zip(scales, grids, blocks, strict=True)):
        cell = 2.0 * s / 3.0
        g = grid_of_units(units, cell) if g is None else g
        nb = voxel_neighbours(g) if nb is None else nb
        edge = cell_units(cell)
        if finer is not None and g.finer is finer[0] and edge is not None:
            # a ladder's level above the last scale's: its sums from that level's voxels
            ref, mom = _moments_from_finer(finer[1], finer[2], *g.children(), float(edge))
            own = finer_min_max(g, *finer[3])
        else:
            ref, mom = _voxel_moments(units, g.order, g.starts, float(edge or cell * UNITS_PER_METRE), edge is not None)
            own = voxel_min_max(g, z)
        finer = (g, ref, mom, own) if edge is not None else None
        tables.append(_eigen_voxels(ref, mom, np.ascontiguousarray(nb), s))
        refs.append(ref[:, 2].copy())
        zlo, zhi = block_min_max(g, z, nb, per_voxel=own)
        lows.append(zlo)
        highs.append(zhi)
        np.add(g.point_voxel, offset, out=point_voxel[k])
        offset += g.n_voxels
    inv_scale = np.array([1.0 / (s * UNITS_PER_METRE) for s in scales])
    return point_voxel, np.concatenate(tables), np.concatenate(refs), np.concatenate(lows), np.concatenate(highs), inv_scale


@njit(cache=True, nogil=True, inline="always")
def _put_column(row, at, z, v, zlo, zhi, per_metre):
    # the 2 column features of a point of height z, in column v, into row[at:at + 2]: heights
    # in whole quanta, so their differences are exact
    row[at] = (z - zlo[v]) / per_metre
    row[at + 1] = (zhi[v] - z) / per_metre


@njit(cache=True, parallel=True, nogil=True)
def _column_points(out, z, point_voxel, zlo, zhi, per_metre):
    for i in prange(z.shape[0]):
        _put_column(out[i], 0, z[i], point_voxel[i], zlo, zhi, per_metre)


def column_features(points: np.ndarray | None, cell: float, grid=None, out: np.ndarray | None = None, *, units: np.ndarray | None = None) -> np.ndarray:
    """The :data:`~stacklsh.featureset.COLUMN_NAMES` features: z extent of the 3 x 3 x-y columns
    around each point. ``grid``, the cloud's column grid of edge ``cell``, saves building it;
    ``out``, float32 (n, 2) or a column slice of a wider array, receives them in place;
    ``units``, the cloud in lattice quanta (the grid's own), stands for ``points``."""
    units = quantise(points) if units is None else np.ascontiguousarray(units, dtype=np.float64)
    if out is None:
        out = np.empty((len(units), len(COLUMN_NAMES)), dtype=np.float32)
    _column_points(out, np.ascontiguousarray(units[:, 2]), *_column_tables(units, cell, grid), float(UNITS_PER_METRE))
    return out


def _column_tables(units, cell, grid=None):
    """Every point's column of edge ``cell`` (``grid``, or one made) and each column's block's
    lowest and highest point, in quanta: what :func:`_column_points` reads beside the heights."""
    if grid is None:
        grid = grid_of_units(units, (cell, cell, 1e9))
    zlo, zhi = block_min_max(grid, np.ascontiguousarray(units[:, 2]), voxel_neighbours(grid))
    return grid.point_voxel, zlo, zhi


def locality_order(points: np.ndarray | None, config: FeatureConfig, *, units: np.ndarray | None = None) -> np.ndarray:
    """An order of the points, voxel by voxel of the first spin image's grid (on the lattice:
    the same order whatever frame the cloud is given in), in which the feature kernels read
    and write memory in sequence. Features computed in it are those of the input order up to
    which neighbours the thinning of dense supports keeps (within a voxel, points keep their
    input order). ``units``: the cloud in lattice quanta, for ``points``."""
    n = len(units) if units is not None else len(points)
    if not config.spins or n == 0:
        return np.arange(n)
    units = quantise(points) if units is None else units
    return grid_of_units(units, locality_cell(config)).order


def features_lattice_unit(config: FeatureConfig) -> float:
    """The lattice unit (m) of ``config``'s grids (:func:`~stacklsh.grid.lattice_unit`)."""
    return lattice_unit(feature_cells(config))


def _centred_cloud(points, grids, config):
    if grids is None:
        if points is None or len(points) == 0:
            raise ValueError("the cloud is empty: no features to compute")
        return GridCache.centred(points, features_lattice_unit(config))
    if points is not None and len(grids) != len(points):
        raise ValueError(f"the grid cache holds {len(grids)} points, the cloud {len(points)}")
    if len(grids) == 0:
        raise ValueError("the cloud is empty: no features to compute")
    return grids


def _write_blocks(config: FeatureConfig, grids: GridCache, F: np.ndarray, first_spin: int) -> int:
    """Writes the feature blocks of ``config`` from spin image ``first_spin`` on into the
    columns of ``F``, in order; returns the sparse points of spin image 0 (0 if skipped)."""
    units = grids.units
    widths = [s.bins**2 for s in config.spins[first_spin:]] + [len(EIGEN_NAMES)] * len(config.eigen_scales) + [len(COLUMN_NAMES)] * len(config.column_cells)
    if F.shape[1] != sum(widths):
        raise ValueError(f"the feature array has {F.shape[1]} columns, the blocks {sum(widths)}")
    edges = np.cumsum([0] + widths)
    block = iter(zip(edges[:-1], edges[1:]))
    sparse = 0
    for index, spin in enumerate(config.spins[first_spin:], start=first_spin):
        a, b = next(block)
        _, counts = spin_images(None, spin, out=F[:, a:b], units=units)
        if index == 0:
            sparse = int((counts < spin.min_neighbours).sum())
    if config.eigen_scales:  # all scales at once: each point's row is visited once
        spans = [next(block) for _ in config.eigen_scales]
        a, b = spans[0][0], spans[-1][1]
        eigen_grids = grids.grids([2.0 * s / 3.0 for s in config.eigen_scales])
        eigen_features(None, config.eigen_scales, out=F[:, a:b], grid=eigen_grids, neighbours=[grids.neighbours(g) for g in eigen_grids], units=units)
    if config.column_cells:
        for cell, grid in zip(config.column_cells, grids.grids(config.column_cells, flat=True), strict=True):
            a, b = next(block)
            column_features(None, cell, grid, out=F[:, a:b], units=units)
    return sparse


def compute_features(points: np.ndarray | None, config: FeatureConfig = FeatureConfig(), *, grids: GridCache | None = None) -> tuple[np.ndarray, FeatureReport]:
    """All features of ``config`` for every point of a cloud, float32 of shape (n, n_features).

    The cloud is moved to a lattice point near its mean and quantised
    (:meth:`~stacklsh.grid.GridCache.centred`), so its grids are the lattice's and the
    features are the same in every frame moved by a multiple of the lattice unit.
    ``grids``, a :class:`~stacklsh.grid.GridCache` of the cloud (a multiple of
    :func:`features_lattice_unit` from the world's origin), shares its grids with later
    stages (the context); ``points`` may then be None.
    """
    grids = _centred_cloud(points, grids, config)
    # one allocation, each block written into its columns; zeroed here, in order, where a spin
    # kernel adds its images up in place: it writes rows out of order, and faults fresh pages
    # in one by one, slowly (images shared by a voxel's points are copied whole, in order)
    F = np.empty((len(grids), len(feature_names(config))), dtype=np.float32)
    if any(not s.per_voxel for s in config.spins):
        F.fill(0.0)
    sparse = _write_blocks(config, grids, F, first_spin=0)
    return F, FeatureReport(sparse_points=sparse)


def scores_from_blocks(config: FeatureConfig) -> bool:
    """Whether :func:`block_scores` takes ``config``: every spin image per voxel (the compact set)."""
    return all(s.source_cell > 0 and s.per_voxel for s in config.spins)


@njit(cache=True, parallel=True, nogil=True)
def _block_rows_scores(spin_voxel, spin_table, z, eigen_voxel, eigen_table, ref_z, eigen_lo, eigen_hi, eigen_inv,
                       column_voxel, column_lo, column_hi, per_metre, mean, inv_scale, hyperplanes, learner_of_code, coef,
                       intercept, extra_coef):
    # every point's feature row put together from its voxels' blocks in a buffer that stays
    # in cache, the same values :func:`compute_features` writes (the images, and through the
    # row functions of _eigen_points and _column_points), then standardised, hashed and scored as _fused_scores does: the rows
    # never written, nor read back
    n, d = z.shape[0], mean.shape[0]
    width = spin_table.shape[1]
    c = coef.shape[1]
    scores = np.empty((n, c), dtype=np.float32)
    extra = np.zeros((n, extra_coef.shape[0]), dtype=np.float32)
    chunk = 1024
    for first in prange((n + chunk - 1) // chunk):
        row = np.empty(d, dtype=np.float32)
        x = np.empty(d, dtype=np.float32)
        for i in range(first * chunk, min((first + 1) * chunk, n)):
            at = 0
            for s in range(spin_voxel.shape[0]):
                v = spin_voxel[s, i]
                for j in range(width):
                    row[at + j] = spin_table[v, j]
                at += width
            for s in range(eigen_voxel.shape[0]):
                _put_eigen(row, at, z[i], eigen_voxel[s, i], eigen_table, ref_z, eigen_lo, eigen_hi, eigen_inv[s])
                at += 12
            for s in range(column_voxel.shape[0]):
                _put_column(row, at, z[i], column_voxel[s, i], column_lo, column_hi, per_metre)
                at += 2
            scale_row(row, mean, inv_scale, x)
            score_row(x, hyperplanes, learner_of_code, coef, intercept, extra_coef, scores, extra, i)
    return scores, extra


def block_scores(config: FeatureConfig, grids: GridCache, scorer: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Every point's feature row standardised, hashed and scored by the linear learners, the
    rows never written: each is put together from its voxels' blocks (the per-voxel images,
    the eigen and column features) as it is scored. The scores and the extra term of
    :meth:`~stacklsh.local.LinearTable.fused_scores` on :func:`compute_features`' rows, for
    a ``config`` of :func:`scores_from_blocks`, without the n x n_features array (124 floats
    a point for the compact set). ``scorer`` is :meth:`~stacklsh.local.LinearTable.row_scorer`'s."""
    if not scores_from_blocks(config):
        raise ValueError(f"the {config.name!r} features have spin images of points, not of voxels: score their rows (compute_features)")
    if len({s.bins for s in config.spins}) > 1:
        raise ValueError("block_scores takes spin images of one size")
    units, n = grids.units, len(grids)
    spin_voxel = np.empty((len(config.spins), n), np.int64)
    spin_tables, offset = [], 0
    for k, spin in enumerate(config.spins):
        images, _, voxel_of_point = _voxel_images(units, spin)
        spin_tables.append(images)
        np.add(voxel_of_point, offset, out=spin_voxel[k])
        offset += len(images)
    width = config.spins[0].bins ** 2 if config.spins else 0
    spin_table = np.concatenate(spin_tables) if spin_tables else np.zeros((1, 0), np.float32)
    eigen_grids = grids.grids([2.0 * s / 3.0 for s in config.eigen_scales])
    if config.eigen_scales:
        eigen = _eigen_tables(units, [float(s) for s in config.eigen_scales], eigen_grids, [grids.neighbours(g) for g in eigen_grids])
    else:
        eigen = (np.zeros((0, n), np.int64), np.zeros((1, 10)), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(0))
    # the columns in one numbering, as the eigen scales
    column_voxel, lows, highs, offset = np.empty((len(config.column_cells), n), np.int64), [np.zeros(0)], [np.zeros(0)], 0
    for k, (cell, grid) in enumerate(zip(config.column_cells, grids.grids(config.column_cells, flat=True), strict=True)):
        point_voxel, lo, hi = _column_tables(units, cell, grid)
        np.add(point_voxel, offset, out=column_voxel[k])
        lows.append(lo)
        highs.append(hi)
        offset += len(lo)
    if scorer[0].shape[0] != width * len(config.spins) + len(EIGEN_NAMES) * len(config.eigen_scales) + len(COLUMN_NAMES) * len(config.column_cells):
        raise ValueError(f"the learners take {scorer[0].shape[0]} features, not the {config.name!r} set's")
    return _block_rows_scores(spin_voxel, spin_table, np.ascontiguousarray(units[:, 2]), *eigen, column_voxel, np.concatenate(lows),
                              np.concatenate(highs), float(UNITS_PER_METRE), *scorer)


def trailing_features(points: np.ndarray, config: FeatureConfig, *, grids: GridCache | None = None) -> np.ndarray:
    """The features of ``config`` after its first spin image: the columns ``bins**2`` on of
    :func:`compute_features`, what :func:`spin_scores` reads beside the image it builds.

    Inference then never writes the widest block, nor reads it back to score it.
    """
    if not config.spins:
        raise ValueError("the feature set has no spin image to trail")
    grids = _centred_cloud(points, grids, config)
    F = np.empty((len(grids), len(feature_names(config)) - config.spins[0].bins**2), dtype=np.float32)
    if any(not s.per_voxel for s in config.spins[1:]):
        F.fill(0.0)  # as in compute_features
    _write_blocks(config, grids, F, first_spin=1)
    return F
