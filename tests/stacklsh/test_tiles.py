"""Tile plans: every point in one core, every (point, tile) pair of a halo found once; a cloud labelled in tiles as whole."""

import numpy as np
import pytest

from stacklsh.tiles import TilePlan, cell_counts, merge_counts, plan_tiles, tiled_labels


def _cloud(seed=0, n=5000):
    rng = np.random.default_rng(seed)
    # a dense street and sparse country around it, some of it at negative coordinates
    street = np.c_[rng.uniform(-40, 60, n), rng.normal(0, 3, n), rng.uniform(0, 5, n)]
    country = np.c_[rng.uniform(-300, 300, n // 10), rng.uniform(-300, 300, n // 10), rng.uniform(0, 5, n // 10)]
    return np.vstack([street, country])


def _in_expanded(plan: TilePlan, xy):
    """Brute force: the (point, tile) pairs whose expanded square holds the point."""
    pairs = set()
    for t in range(len(plan)):
        x0, y0, x1, y1 = plan.bounds(t)
        h = plan.halo
        inside = (xy[:, 0] >= x0 - h) & (xy[:, 0] < x1 + h) & (xy[:, 1] >= y0 - h) & (xy[:, 1] < y1 + h)
        pairs |= {(int(i), t) for i in np.flatnonzero(inside)}
    return pairs


def test_plan_covers_every_point_once_and_keeps_to_the_budget():
    pts = _cloud()
    cells, counts = cell_counts(pts, 8.0)
    plan = plan_tiles(cells, counts, cell=8.0, halo=5.0, max_points=400, root_cells=16)
    core = plan.core_tile(pts)
    assert (core >= 0).all()
    assert np.array_equal(np.bincount(core, minlength=len(plan)), plan.counts)
    assert plan.counts.sum() == len(pts)
    # over the budget only where a tile is one cell and cannot be split
    assert ((plan.counts <= 400) | (plan.tiles[:, 2] == 1)).all()
    assert len(np.unique(plan.tiles[:, 2])) > 2  # dense street, sparse country: tiles of several sizes


@pytest.mark.parametrize("halo", [0.0, 3.0, 8.0, 13.5, 30.0])
def test_members_are_the_pairs_of_the_expanded_squares_each_once(halo):
    pts = _cloud(seed=1, n=3000)
    cells, counts = cell_counts(pts, 8.0)
    plan = plan_tiles(cells, counts, cell=8.0, halo=halo, max_points=300, root_cells=16)
    rows, tiles = plan.members(pts)
    got = list(zip(rows.tolist(), tiles.tolist(), strict=True))
    assert len(got) == len(set(got))  # once each
    assert set(got) == _in_expanded(plan, pts)
    # the core is one of them
    assert set(zip(range(len(pts)), plan.core_tile(pts).tolist(), strict=True)) <= set(got)


def test_plan_is_the_same_wherever_the_cloud_lies_on_the_root_lattice():
    pts = _cloud(seed=2)
    a = plan_tiles(*cell_counts(pts, 8.0), cell=8.0, halo=5.0, max_points=300, root_cells=16)
    shift = np.array([8.0 * 16 * 125, -8.0 * 16 * 40, 7.0])
    b = plan_tiles(*cell_counts(pts + shift, 8.0), cell=8.0, halo=5.0, max_points=300, root_cells=16)
    assert np.array_equal(a.counts, b.counts)
    assert np.array_equal(a.tiles[:, :2] + (16 * 125, -16 * 40), b.tiles[:, :2])


def test_counts_merge_like_one_count():
    pts = _cloud(seed=3)
    whole = cell_counts(pts, 8.0)
    merged = merge_counts(cell_counts(pts[:1000], 8.0), cell_counts(pts[1000:], 8.0))
    assert np.array_equal(whole[0], merged[0]) and np.array_equal(whole[1], merged[1])


def test_a_cloud_beyond_the_lattice_of_its_tiles_is_refused():
    # its cells' keys would wrap, two cells far apart sharing one: points in no tile, or in the wrong one
    far = np.array([[0.0, 0.0], [8.0 * 2**30, 0.0]])
    with pytest.raises(ValueError, match="cloud too large: a coordinate lies over 8.59e\\+09 m from the origin"):
        cell_counts(far, 8.0)
    assert len(cell_counts(far * 0.999, 8.0)[0]) == 2


def test_bad_plans_are_refused():
    with pytest.raises(ValueError, match="power of two"):
        plan_tiles(np.zeros((1, 2), np.int64), np.ones(1), cell=8.0, halo=1.0, max_points=10, root_cells=12)
    with pytest.raises(ValueError, match="max_points"):
        plan_tiles(np.zeros((1, 2), np.int64), np.ones(1), cell=8.0, halo=1.0, max_points=0)
    with pytest.raises(ValueError, match="halo"):
        TilePlan(cell=8.0, halo=-1.0, tiles=np.zeros((0, 3), np.int64), counts=np.zeros(0, np.int64))
    with pytest.raises(ValueError, match="overlap"):
        TilePlan(cell=8.0, halo=1.0, tiles=np.array([[0, 0, 2], [1, 1, 1]]), counts=np.ones(2, np.int64))
    with pytest.raises(ValueError, match="overlap"):
        TilePlan(cell=8.0, halo=1.0, tiles=np.array([[4, 4, 4], [4, 4, 4]]), counts=np.ones(2, np.int64))
    with pytest.raises(ValueError, match="powers of two"):
        TilePlan(cell=8.0, halo=1.0, tiles=np.array([[0, 0, 3]]), counts=np.ones(1, np.int64))


def test_small_tiles_with_the_models_halo_label_as_the_whole_cloud(tiled_model, utm_scene):
    whole = tiled_model.predict(utm_scene)
    assert np.array_equal(tiled_labels(tiled_model, utm_scene, tile_points=2_000), whole)
    # the halo is what makes it so: a thin one changes labels near the tile borders
    assert not np.array_equal(tiled_labels(tiled_model, utm_scene, tile_points=2_000, halo=tiled_model.reach / 4), whole)


def test_tiled_labels_report_every_point_labelled(tiled_model, utm_scene):
    seen = []

    class Bar:
        def __init__(self, stage, total):
            seen.append([stage, total, 0])

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def update(self, n):
            seen[-1][2] += n

    tiled_labels(tiled_model, utm_scene, tile_points=2_000, progress=Bar)
    assert seen == [["label", len(utm_scene), len(utm_scene)]]
