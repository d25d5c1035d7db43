"""Spin images and grid features on shapes whose answer is known."""

import numpy as np
import pytest

from stacklsh.features import compute_features, spin_images
from stacklsh.featureset import FeatureConfig, SpinImageConfig, feature_names
from stacklsh.grid import block_counts, block_sums, build_grid, quantise
from stacklsh.synthetic import street_scene

RNG = np.random.default_rng(0)
BINS = 16


def image_at(points, index, config=SpinImageConfig()):
    images, counts = spin_images(points, config)
    return images[index].reshape(config.bins, config.bins), counts[index]


def test_plane_puts_all_mass_at_zero_height_growing_with_alpha():
    plane = np.c_[RNG.uniform(-2, 2, (20_000, 2)), np.zeros(20_000)]
    centre = np.argmin(np.linalg.norm(plane, axis=1))
    image, count = image_at(plane, centre)
    assert count > 100
    assert image.sum() == pytest.approx(1.0, abs=1e-5)
    # beta = 0 falls in the middle beta bin; nothing elsewhere
    assert image[:, BINS // 2].sum() == pytest.approx(1.0, abs=1e-5)
    per_alpha = image[:, BINS // 2]
    # a disc holds more points at larger alpha (ring area grows with alpha)
    assert per_alpha[-4:].sum() > 3 * per_alpha[:4].sum()


def test_line_spreads_mass_evenly_over_alpha():
    line = np.c_[np.linspace(-2, 2, 4001), np.zeros(4001), np.zeros(4001)]
    image, count = image_at(line, 2000)
    per_alpha = image.sum(axis=1)
    assert count > 100
    # a line holds the same number of points at every distance along it
    assert per_alpha.max() < 2.0 * per_alpha.min()
    # every neighbour lies on the normal plane's trace: zero height
    assert image[:, BINS // 2].sum() == pytest.approx(1.0, abs=1e-5)


def test_sphere_cap_curves_below_the_tangent_plane():
    radius = 0.6
    v = RNG.standard_normal((60_000, 3))
    sphere = radius * v / np.linalg.norm(v, axis=1, keepdims=True)
    top = np.argmax(sphere[:, 2])
    image, _ = image_at(sphere, top)
    beta_centres = (np.arange(BINS) + 0.5) / BINS * 1.0 - 0.5
    far = image[BINS // 2:]  # alpha beyond half the support
    mean_beta_far = (far.sum(axis=0) * beta_centres).sum() / far.sum()
    # the normal points up (away from the centre); the cap falls away: beta ~ -alpha^2 / 2R
    assert mean_beta_far < -0.05
    near = image[: BINS // 4]
    assert (near.sum(axis=0) * beta_centres).sum() / near.sum() > mean_beta_far


def test_sparse_points_get_zero_images_and_are_counted():
    points = np.vstack([np.c_[RNG.uniform(0, 1, (2000, 2)), np.zeros(2000)], [[50.0, 50.0, 50.0]]])
    F, report = compute_features(points, FeatureConfig.paper())
    assert report.sparse_points >= 1
    assert not F[-1].any()
    assert np.isfinite(F).all()


def test_extended_features_are_finite_and_named():
    plane = np.c_[RNG.uniform(0, 5, (5000, 2)), RNG.normal(0, 0.01, 5000)]
    config = FeatureConfig.extended()
    F, _ = compute_features(plane, config)
    assert F.shape == (5000, len(feature_names(config)))
    assert np.isfinite(F).all()
    names = feature_names(config)
    # away from its border, a plane is planar, not linear
    inner = (np.abs(plane[:, :2] - 2.5) < 1.5).all(axis=1)
    assert F[inner, names.index("planarity@0.5")].mean() > 0.8
    assert F[inner, names.index("linearity@0.5")].mean() < 0.2


def test_features_do_not_depend_on_where_the_cloud_sits():
    cloud = np.c_[RNG.uniform(0, 3, (3000, 2)), RNG.normal(0, 0.02, 3000)]
    a, _ = compute_features(cloud, FeatureConfig.extended())
    b, _ = compute_features(cloud + [4.5e5, 4.4e6, 300.0], FeatureConfig.extended())
    # georeferenced coordinates are centred before the float64 moments
    assert np.allclose(a, b, atol=1e-3)


def test_block_sums_match_a_brute_force_cube():
    points = RNG.uniform(0, 4, (500, 3))
    grid = build_grid(points, 1.0)
    ours = block_sums(grid, np.ones((500, 1)))[grid.point_voxel, 0]
    vox = np.floor(quantise(points) / 3000).astype(int)  # the grid's voxels, of the quantised coordinates (1 m: 3000 quanta)
    brute = (np.abs(vox[:, None, :] - vox[None, :, :]).max(axis=2) <= 1).sum(axis=1)
    assert np.array_equal(ours, brute)
    assert np.array_equal(block_counts(grid)[grid.point_voxel], brute)  # the counts from the voxels' runs


def test_vertical_axis_variant_sees_walls_apart_from_ground():
    ground = np.c_[RNG.uniform(-2, 2, (8000, 2)), np.zeros(8000)]
    wall = ground[:, [0, 2, 1]]  # the same points standing up
    normal_axis = SpinImageConfig()
    vertical = SpinImageConfig(vertical_axis=True)
    g = np.argmin(np.linalg.norm(ground, axis=1))
    # about the PCA normal a wall and the ground give the same image ...
    assert np.allclose(image_at(ground, g, normal_axis)[0], image_at(wall, g, normal_axis)[0], atol=1e-6)
    # ... about +z they do not (and on the ground both axes agree)
    assert np.allclose(image_at(ground, g, vertical)[0], image_at(ground, g, normal_axis)[0], atol=1e-6)
    assert not np.allclose(image_at(wall, g, vertical)[0], image_at(wall, g, normal_axis)[0], atol=1e-2)


@pytest.mark.parametrize("radius", [0.5, 1.0])
def test_spin_neighbour_counts_match_a_kd_tree(radius):
    from scipy.spatial import cKDTree

    # a street-like mix: a dense road, a wall, and a sparse scatter
    road = np.c_[RNG.uniform(0, 6, (6000, 2)), RNG.normal(0, 0.01, 6000)]
    wall = np.c_[RNG.uniform(0, 6, 3000), np.full(3000, 6.0), RNG.uniform(0, 3, 3000)]
    scatter = RNG.uniform(-1, 7, (500, 3))
    points = np.vstack([road, wall, scatter])
    _, counts = spin_images(points, SpinImageConfig(radius=radius))
    # the kernel measures whole lattice quanta (1/3000 m), exactly: so does a tree over them
    units = quantise(points)
    expected = np.array([len(n) for n in cKDTree(units).query_ball_point(units, radius * 3000)])
    assert np.array_equal(counts, expected)


@pytest.mark.parametrize("flat", [False, True])
def test_a_grid_ladder_groups_points_as_one_grid_per_edge(flat):
    from stacklsh.grid import grid_ladder, voxel_neighbours

    points = RNG.uniform(-7, 9, (3000, 3))
    ladder = grid_ladder(points, 0.25, [0, 1, 3], flat=flat)
    for k, grid in ladder.items():
        edge = 0.25 * 2**k
        alone = build_grid(points, (edge, edge, 1e9) if flat else edge)
        # the same voxels (numbered apart): two points share one in both or in neither
        pairs = np.unique(np.c_[grid.point_voxel, alone.point_voxel], axis=0)
        assert len(pairs) == grid.n_voxels == alone.n_voxels
        # and the same blocks around them
        ones = np.ones((len(points), 1))
        assert np.array_equal(block_sums(grid, ones, voxel_neighbours(grid))[grid.point_voxel],
                              block_sums(alone, ones)[alone.point_voxel])


@pytest.mark.parametrize("pieces", [1, 2, 3])
def test_grouping_and_counting_in_pieces_give_what_one_pass_gives(pieces):
    # long inputs are grouped and counted piece by piece in parallel: the same distinct keys
    # in order of first appearance, groups, stable order and voxel ranges as numpy's
    from stacklsh.grid import _counting_order, _group_keys, _voxel_coords

    rng = np.random.default_rng(pieces)
    # keys at random, and in runs (a voxel's points one after another, as in a locality-ordered
    # cloud), where the tables are sized by the runs, not by the entries
    in_runs = np.repeat(rng.integers(0, 5_000, 12_000), rng.integers(1, 9, 12_000))
    for keys in [rng.integers(0, max(n // 3, 1), n) for n in (0, 1, 7, 40_000)] + [in_runs]:
        n = len(keys)
        distinct, group_of = _group_keys(keys, min(pieces, max(n, 1)))
        values, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        by_first = np.argsort(first)
        rank = np.empty_like(by_first)
        rank[by_first] = np.arange(len(by_first))
        assert np.array_equal(distinct, values[by_first])
        assert np.array_equal(group_of, rank[inverse.ravel()])
        slots = rng.permutation(len(distinct))
        order, starts, point_slot = _counting_order(group_of, slots, pieces)
        assert np.array_equal(order, np.argsort(slots[group_of], kind="stable"))
        assert np.array_equal(point_slot, slots[group_of])
        assert np.array_equal(starts, np.r_[0, np.cumsum(np.bincount(slots[group_of], minlength=len(distinct)))])
        units = rng.integers(-10**6, 10**6, (n, 3)).astype(float)
        for edge in ([7.0, 9.0, 11.0], [7.0, 9.0, 1e9]):
            coords, lo, hi = _voxel_coords(units, np.array(edge), pieces)
            want = np.floor(units / edge).astype(np.int64)
            want[:, 2] *= edge[2] < 1e6  # columns: z voxel 0
            assert np.array_equal(coords, want)
            assert np.array_equal(lo, want.min(axis=0) if n else np.zeros(3)) and np.array_equal(hi, want.max(axis=0) if n else np.zeros(3))


def test_columns_from_the_cubes_of_their_edge_are_the_columns_of_the_points():
    # the cache groups a column ladder from the cube grid of its base edge when it has it
    from stacklsh.grid import GridCache, grids_of_units

    cache = GridCache.centred(street_scene(40_000, seed=3)[0], 8.0)
    cache.prepare([1 / 6, 1 / 3, 2 / 3])
    edges = [1 / 3, 2 / 3, 4 / 3]
    for from_cubes, alone in zip(cache.grids(edges, flat=True), grids_of_units(cache.units, edges, flat=True), strict=True):
        for field in ("origin", "cell", "keys", "starts", "order", "point_voxel", "base"):
            assert np.array_equal(getattr(from_cubes, field), getattr(alone, field)), field


def test_a_ladder_level_sums_its_finer_voxels_as_its_points_bit_for_bit():
    # each level of a ladder (cubes, and the columns grouped from the cubes) is linked to the
    # level below: its counts, lowest and highest points and eigen moments come from that
    # level's voxels, and must be what its points give, to the last bit
    from stacklsh.features import _moments_from_finer, _voxel_moments
    from stacklsh.grid import GridCache, VoxelGrid, cell_units, finer_min_max, finer_sums, voxel_min_max, voxel_sums

    cache = GridCache.centred(street_scene(30_000, seed=5)[0], 8.0)
    cubes = cache.grids([1 / 6, 1 / 3, 2 / 3, 4 / 3])
    columns = cache.grids([1 / 3, 2 / 3], flat=True)
    assert cubes[0].finer is None and columns[0].finer is cubes[1]
    labels = RNG.integers(0, 5, len(cache))
    counts = np.eye(5)[labels]
    z = cache.units[:, 2]
    heights = RNG.standard_normal(len(cache))  # not whole numbers: minima and maxima are exact anyway
    for grid in cubes[1:] + columns:
        finer = grid.finer
        # a ladder level's points, placed when first read: by voxel, in input order within one
        assert np.array_equal(grid.order, np.argsort(grid.point_voxel, kind="stable"))
        assert np.array_equal(grid.starts, np.r_[0, np.cumsum(np.bincount(grid.point_voxel, minlength=grid.n_voxels))])
        assert np.array_equal(finer_sums(grid, voxel_sums(finer, counts)), voxel_sums(grid, counts))
        for values in (z, heights):
            got, want = finer_min_max(grid, *voxel_min_max(finer, values)), voxel_min_max(grid, values)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    for grid in cubes[1:]:
        edge, finer_edge = float(cell_units(grid.cell[0])), float(cell_units(grid.finer.cell[0]))
        ref, mom = _voxel_moments(cache.units, grid.finer.order, grid.finer.starts, finer_edge, True)
        got = _moments_from_finer(ref, mom, *grid.children(), edge)
        want = _voxel_moments(cache.units, grid.order, grid.starts, edge, True)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    with pytest.raises(ValueError, match="no finer level"):
        cubes[0].children()
    with pytest.raises(ValueError, match="parent slot"):
        VoxelGrid(cubes[1].origin, cubes[1].cell, cubes[1].keys, None, None, cubes[1].point_voxel, cubes[1].base, finer=cubes[0])


@pytest.mark.parametrize("n", [0, 1, 40_000])
def test_a_cache_taken_in_an_order_holds_the_points_in_that_order(n):
    from stacklsh.grid import GridCache

    cache = GridCache.centred(street_scene(40_000, seed=3)[0][:n], 8.0)
    order = RNG.permutation(n)
    taken = cache.take(order)
    assert np.array_equal(taken.units, cache.units[order]) and taken.units.flags.c_contiguous
    assert np.array_equal(taken.centre, cache.centre)


@pytest.mark.parametrize("cell", [0.1, 0.5, (0.5, 0.5, 1e9)])
def test_a_grid_sorts_points_by_voxel_key_as_a_stable_argsort(cell):
    # the grid groups by hashing and places by counting: the same order, keys and slots as
    # sorting the packed keys (points of a voxel in input order) of the lattice's voxels
    points = np.r_[street_scene(3000, seed=2)[0], RNG.uniform(-3, 3, (500, 3))]
    grid = build_grid(points, cell)
    edges = np.broadcast_to(np.asarray(cell, float), (3,))
    coords = np.floor(quantise(points) / (edges * 3000)).astype(np.int64)
    coords[:, edges >= 1e6] = 0  # columns: one voxel in z
    coords -= coords.min(axis=0)
    packed = (coords[:, 0] << 42) | (coords[:, 1] << 21) | coords[:, 2]
    order = np.argsort(packed, kind="stable")
    keys, slot = np.unique(packed, return_inverse=True)
    assert np.array_equal(grid.order, order)
    assert np.array_equal(grid.point_voxel, slot)
    assert np.array_equal(np.diff(grid.starts), np.bincount(slot))
    assert np.array_equal(np.argsort(grid.keys), np.arange(len(keys)))


@pytest.mark.parametrize("flat", [False, True])
@pytest.mark.parametrize("ladder", [False, True])
def test_voxel_neighbours_are_the_occupied_voxels_of_each_block(flat, ladder):
    # the merge over sorted keys against a dictionary of every voxel's coordinates
    from stacklsh.grid import grid_ladder, voxel_neighbours

    points = np.r_[street_scene(4000, seed=6)[0], RNG.uniform(-4, 4, (300, 3))]
    edge = (0.4, 0.4, 1e9) if flat else 0.4
    grid = grid_ladder(points, 0.2, [1], flat=flat)[1] if ladder else build_grid(points, edge)
    coords = [((k >> 42) & 0x1FFFFF, (k >> 21) & 0x1FFFFF, k & 0x1FFFFF) for k in grid.keys.tolist()]
    slot_of = {c: slot for slot, c in enumerate(coords)}
    offsets = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in ((0,) if flat else (-1, 0, 1))]
    want = np.array([[slot_of.get((x + dx, y + dy, z + dz), -1) for dx, dy, dz in offsets] for x, y, z in coords])
    assert np.array_equal(voxel_neighbours(grid), want)


def test_context_scores_are_the_context_rows_scored():
    from stacklsh.context import context_features, context_scores

    points, _ = street_scene(5000, seed=8)
    scores = RNG.standard_normal((5000, 5)).astype(np.float32)
    radii = (0.5, 1.0, 2.0, 4.0)
    rows = context_features(points, scores, radii)
    W, b = RNG.standard_normal((5, rows.shape[1])).astype(np.float32), RNG.standard_normal(5)
    np.testing.assert_allclose(context_scores(points, scores, radii, W, b), rows @ W.T + b, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="weights take"):
        context_scores(points, scores, radii[:2], W, b)


def test_context_rows_of_some_points_are_those_rows_of_every_points():
    from stacklsh.context import context_features

    points, _ = street_scene(5000, seed=9)
    scores = RNG.standard_normal((5000, 5)).astype(np.float32)
    some = np.sort(RNG.choice(5000, 700, replace=False))[::-1]  # any order, the rows' order kept
    every = context_features(points, scores, (0.5, 2.0))
    np.testing.assert_array_equal(context_features(points, scores, (0.5, 2.0), rows=some), every[some])


def test_a_shared_grid_cache_gives_the_features_and_context_of_fresh_grids():
    from stacklsh.context import context_features
    from stacklsh.grid import GridCache

    points = RNG.uniform(-5, 5, (4000, 3))
    scores = RNG.standard_normal((4000, 5)).astype(np.float32)
    config = FeatureConfig.extended()
    grids = GridCache.centred(points)
    # one ladder for the eigen scales and the context radii, as predict prepares it
    grids.prepare([2 * s / 3 for s in config.eigen_scales] + [2 * r / 3 for r in (0.5, 1.0, 2.0, 4.0)])
    shared, _ = compute_features(points, config, grids=grids)
    fresh, _ = compute_features(points, config)
    np.testing.assert_array_equal(shared, fresh)
    with_cache = context_features(points, scores, (0.5, 1.0, 2.0, 4.0), grids=grids)
    without = context_features(points, scores, (0.5, 1.0, 2.0, 4.0))
    # the same voxels, up to a point that sits exactly on a voxel face (rounding)
    assert (np.abs(with_cache - without).max(axis=1) < 1e-6).mean() > 0.999
    with pytest.raises(ValueError, match="grid cache holds"):
        compute_features(points[:10], config, grids=grids)


def random_linear_table(rng, d, slots, classes=5):
    """A linear table of ``slots`` slots of random learners, every one of which has seen rows."""
    from stacklsh.local import LinearTable

    table = LinearTable(classes, 2)
    table.allocate(slots, d)
    table.coef_[:] = rng.standard_normal(table.coef_.shape).astype(np.float32)
    table.intercept_[:] = rng.standard_normal(table.intercept_.shape).astype(np.float32)
    table.n_seen_[:] = 1
    return table


def test_spin_scores_read_the_trailing_features_beside_the_image():
    # the extended inference scores [image | trailing features] as the image is built: the
    # same scores, bit for bit, as scoring the rows of compute_features
    from stacklsh.features import spin_scores, trailing_features
    from stacklsh.grid import GridCache

    rng = np.random.default_rng(8)
    points = street_scene(5000, seed=6)[0]
    config = FeatureConfig.extended()
    grids = GridCache.centred(points)
    F, _ = compute_features(points, config, grids=grids)
    tail = trailing_features(points, config, grids=grids)
    np.testing.assert_array_equal(tail, F[:, config.spins[0].bins**2:])
    d = F.shape[1]
    table = random_linear_table(rng, d, slots=4)
    mean, inv = F.mean(axis=0), (1.0 / (F.std(axis=0) + 1e-3)).astype(np.float32)
    planes, slot_of_code, extra = rng.standard_normal((6, d)).astype(np.float32), rng.integers(0, 4, 64), rng.standard_normal((5, d))
    want_scores, want_extra = table.fused_scores(F, mean, inv, planes, slot_of_code, extra)
    scorer = table.row_scorer(mean, inv, planes, slot_of_code, extra)
    scores, extra_term, _ = spin_scores(grids.points, config.spins[0], scorer, tail)
    assert np.array_equal(scores, want_scores) and np.array_equal(extra_term, want_extra)
    with pytest.raises(ValueError, match="one row per point"):
        spin_scores(grids.points, config.spins[0], scorer, tail[:10])
    with pytest.raises(ValueError, match="the image and its tail have 378"):
        spin_scores(grids.points, config.spins[0], scorer, tail[:, 2:])


@pytest.mark.parametrize("columns", [(), (0.5, 2.0)], ids=["compact", "compact-with-columns"])
def test_block_scores_equal_the_written_rows_scored(columns):
    # the compact inference puts each row together from its voxels' blocks as it scores it:
    # the same scores, bit for bit, as writing the rows of compute_features and scoring them
    from dataclasses import replace

    from stacklsh.features import block_scores, scores_from_blocks
    from stacklsh.grid import GridCache

    rng = np.random.default_rng(9)
    points = np.r_[street_scene(5000, seed=4)[0], rng.uniform(40, 50, (30, 3))]  # a sparse corner
    config = replace(FeatureConfig.compact(), column_cells=columns)
    assert scores_from_blocks(config) and not scores_from_blocks(FeatureConfig.extended())
    grids = GridCache.centred(points)
    F, _ = compute_features(points, config, grids=grids)
    d = F.shape[1]
    table = random_linear_table(rng, d, slots=4)
    mean, inv = F.mean(axis=0), (1.0 / (F.std(axis=0) + 1e-3)).astype(np.float32)
    planes, slot_of_code, extra = rng.standard_normal((6, d)).astype(np.float32), rng.integers(0, 4, 64), rng.standard_normal((3, d))
    want_scores, want_extra = table.fused_scores(F, mean, inv, planes, slot_of_code, extra)
    scores, extra_term = block_scores(config, grids, table.row_scorer(mean, inv, planes, slot_of_code, extra))
    assert np.array_equal(scores, want_scores) and np.array_equal(extra_term, want_extra)
    with pytest.raises(ValueError, match="spin images of points"):
        block_scores(FeatureConfig.extended(), grids, table.row_scorer(mean, inv, planes, slot_of_code))
    wrong = replace(config, eigen_scales=config.eigen_scales[1:])
    with pytest.raises(ValueError, match="take 124|take 128"):
        block_scores(wrong, grids, table.row_scorer(mean, inv, planes, slot_of_code))


def test_an_empty_cloud_is_refused_clearly():
    with pytest.raises(ValueError, match="empty"):
        compute_features(np.zeros((0, 3)), FeatureConfig.extended())


def test_spin_scores_equal_the_images_scored_row_by_row():
    # the paper's inference scores each image in the kernel that builds it: the same scores,
    # bit for bit, as writing the images and scoring the rows (sparse points included)
    from stacklsh.features import spin_scores
    from stacklsh.local import LinearTable

    rng = np.random.default_rng(7)
    points = np.r_[street_scene(6000, seed=3)[0], rng.uniform(50, 60, (40, 3))]  # a sparse corner
    cfg, d, c = SpinImageConfig(), 256, 5
    table = LinearTable(c, 2)
    table.allocate(5, d)
    table.coef_[:] = rng.standard_normal(table.coef_.shape).astype(np.float32)
    table.intercept_[:] = rng.standard_normal(table.intercept_.shape).astype(np.float32)
    table.n_seen_[:] = rng.integers(0, 3, len(table.n_seen_))  # some learners defer to the global one
    mean, inv = rng.random(d).astype(np.float32) * 0.01, rng.random(d).astype(np.float32) + 0.5
    planes, slot_of_code, extra = rng.standard_normal((2, d)).astype(np.float32), np.array([0, 1, 3, 4]), rng.standard_normal((3, d))
    images, counts = spin_images(points, cfg)
    want_scores, want_extra = table.fused_scores(images, mean, inv, planes, slot_of_code, extra)
    scores, extra_term, got_counts = spin_scores(points, cfg, table.row_scorer(mean, inv, planes, slot_of_code, extra))
    assert (counts < cfg.min_neighbours).sum() >= 40
    assert np.array_equal(got_counts, counts)
    assert np.array_equal(scores, want_scores) and np.array_equal(extra_term, want_extra)
    with pytest.raises(ValueError, match="no source_cell"):
        spin_scores(points, SpinImageConfig(source_cell=0.2), table.row_scorer(mean, inv, planes, slot_of_code))
    with pytest.raises(ValueError, match="take 256 features"):
        spin_scores(points, SpinImageConfig(bins=8), table.row_scorer(mean, inv, planes, slot_of_code))


def test_the_compact_set_is_the_extended_set_without_its_first_image():
    points = street_scene(4000, seed=9)[0]
    extended, _ = compute_features(points, FeatureConfig.extended())
    compact, _ = compute_features(points, FeatureConfig.named("compact"))
    np.testing.assert_array_equal(compact, extended[:, 256:])


def test_paper_z_spins_the_papers_image_about_z():
    # a wall and the road are both planes: about the normal their images match, about +z not
    points = street_scene(4000, seed=9)[0]
    about_normal, _ = compute_features(points, FeatureConfig.named("paper"))
    about_z, _ = compute_features(points, FeatureConfig.named("paper-z"))
    assert about_z.shape == about_normal.shape == (len(points), 256)
    assert not np.allclose(about_z, about_normal)
