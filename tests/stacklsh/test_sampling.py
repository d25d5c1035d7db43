"""The rows a batch fit keeps (stacklsh.sampling): per-class thinning of the labelled points
over a cap, and the even sample the encoding comes from, the same however the clouds come."""

import numpy as np
import pytest

from stacklsh.sampling import SAMPLE_SALT, THIN_SALT, EncodingSample, LabelledRows, point_keys, water_level

SEED = 3


def clouds(sizes=(700, 1200, 300), seed=0):
    """Labelled clouds of skewed classes: index, features, labels, folds of each."""
    rng = np.random.default_rng(seed)
    out = []
    for n in sizes:
        y = rng.choice(4, size=n, p=[0.6, 0.3, 0.08, 0.02]).astype(np.int64)
        out.append((np.arange(n), rng.normal(size=(n, 5)).astype(np.float32), y, rng.integers(0, 3, n)))
    return out


def test_point_keys_are_distinct_seeded_and_salted():
    index = np.arange(5000)
    keys = [point_keys(c, index, 7, SEED) for c in range(3)]
    assert len(np.unique(np.concatenate(keys))) == 15_000  # a bijection of (cloud, index)
    assert np.array_equal(keys[1], point_keys(1, index, 7, SEED))
    assert (keys[1] != point_keys(1, index, 8, SEED)).all()
    assert (keys[1] != point_keys(1, index, 7, SEED + 1)).all()


@pytest.mark.parametrize("seed", range(5))
def test_water_level_is_the_highest_level_under_the_cap(seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 3000, size=rng.integers(1, 8))
    cap = int(rng.integers(1, max(counts.sum(), 2)))
    q = water_level(counts, cap)
    best = max([1] + [level for level in range(1, counts.max() + 1) if np.minimum(counts, level).sum() <= cap])
    assert q == best


def test_thinning_as_clouds_come_keeps_what_thinning_all_at_once_would():
    cap = 900
    kept = LabelledRows(cap, SEED)
    for i, (index, F, y, folds) in enumerate(clouds()):
        kept.add(i, len(index) + 5, index, F, y, folds)
    # at once: each class keeps its q points of the smallest keys over every cloud
    everything = clouds()
    y_all = np.concatenate([y for _, _, y, _ in everything])
    keys = np.concatenate([point_keys(i, index, THIN_SALT, SEED) for i, (index, *_) in enumerate(everything)])
    q = water_level(np.bincount(y_all), cap)
    chosen = np.zeros(len(y_all), bool)
    for c in np.unique(y_all):
        members = np.flatnonzero(y_all == c)
        chosen[members[np.argsort(keys[members])[:q]]] = True
    starts = np.cumsum([0] + [len(index) for index, *_ in everything])
    for i in range(len(everything)):
        np.testing.assert_array_equal(kept.chosen(i), np.flatnonzero(chosen[starts[i]:starts[i + 1]]))
    assert kept.total == chosen.sum() <= cap
    counts = np.bincount(y_all[chosen], minlength=4)
    np.testing.assert_array_equal(counts, np.minimum(np.bincount(y_all), q))  # every class kept, the rare ones whole
    assert kept.sizes == {0: 705, 1: 1205, 2: 305} and kept.max_label == 3


def test_rows_are_the_kept_rows_in_cloud_then_point_order():
    data = clouds()
    kept = LabelledRows(None, SEED)
    for i, (index, F, y, folds) in enumerate(data):
        kept.add(i, len(index), index, F, y, folds)
    assert kept.total == sum(len(index) for index, *_ in data)
    F, y, folds = kept.rows()
    np.testing.assert_array_equal(F, np.concatenate([F for _, F, _, _ in data]))
    np.testing.assert_array_equal(y, np.concatenate([y for _, _, y, _ in data]))
    np.testing.assert_array_equal(folds, np.concatenate([f for *_, f in data]))
    assert all(part[1] is None for part in kept.parts.values())  # the concatenated copy is the only one kept
    thinned = LabelledRows(50, SEED)
    index, F, y, folds = data[0]
    thinned.add(4, len(index), index, F, y, folds)
    rows = thinned.rows()
    np.testing.assert_array_equal(rows[0], F[thinned.chosen(4)])
    assert thinned.chosen(0) is None


@pytest.mark.parametrize(("sizes", "size"), [((700, 1200, 300), 1000), ((700, 1200, 300, 2500, 900, 1500, 400), 300)])
def test_the_encoding_sample_is_the_smallest_keys_over_every_cloud(sizes, size):
    # the second case cuts its candidates as clouds come (twice the sample held), the first only at the end
    data = clouds(sizes)
    sample = EncodingSample(size, SEED)
    for i, (_, F, _, _) in enumerate(data):
        sample.add(i, F.astype(np.float64))
    keys = np.concatenate([point_keys(i, np.arange(len(F)), SAMPLE_SALT, SEED) for i, (_, F, _, _) in enumerate(data)])
    everything = np.concatenate([F for _, F, _, _ in data])
    expected = everything[np.sort(np.argsort(keys)[:size])]
    assert sample.rows().dtype == np.float32
    np.testing.assert_array_equal(sample.rows(), expected)
    whole = EncodingSample(10_000, SEED)
    whole.add(0, data[0][1])
    assert whole.rows() is not data[0][1]  # a copy: the cloud's features are let go
    np.testing.assert_array_equal(whole.rows(), data[0][1])


def test_a_workers_candidates_keep_what_the_whole_rows_keep():
    """Sending only each cloud's thinning and sample candidates (what a Dask worker sends) keeps
    the rows and the sample that adding every labelled row keeps."""
    import numpy as np

    from stacklsh.sampling import EncodingSample, LabelledRows, sample_candidates, thinning_candidates

    rng = np.random.default_rng(3)
    clouds = [(rng.integers(0, 3, n).astype(np.int64), rng.standard_normal((n, 4)).astype(np.float32)) for n in (900, 1500, 400)]
    whole, sent = LabelledRows(200, seed=7), LabelledRows(200, seed=7)
    sample_whole, sample_sent = EncodingSample(300, seed=7), EncodingSample(300, seed=7)
    for i, (y, F) in enumerate(clouds):
        index = np.arange(len(y))
        whole.add(i, len(y), index, F, y, np.zeros(len(y), np.int64))
        keep = thinning_candidates(i, index, y, 200, seed=7)
        assert len(keep) == np.minimum(np.bincount(y), 200).sum()
        sent.add(i, len(y), index[keep], F[keep], y[keep], np.zeros(len(keep), np.int64), seen=np.bincount(y, minlength=256))
        sample_whole.add(i, F)
        pick = sample_candidates(i, index, 300, seed=7)
        sample_sent.add(i, F[pick], index=index[pick])
    for i in range(len(clouds)):
        assert np.array_equal(whole.chosen(i), sent.chosen(i))
    assert np.array_equal(whole.rows()[0], sent.rows()[0])
    assert np.array_equal(sample_whole.rows(), sample_sent.rows())
    assert whole.total < sum(len(y) for y, _ in clouds)  # the cap thinned: the test is of the thinning


def test_the_limits_from_the_labels_alone_keep_what_the_rows_keep():
    """thinning_limits and sample_limit, from labels and sizes before any feature, keep under
    them exactly the points LabelledRows and EncodingSample keep."""
    from stacklsh.sampling import sample_limit, thinning_limits

    rng = np.random.default_rng(4)
    clouds = [rng.integers(0, 3, n).astype(np.int64) for n in (800, 1300, 500)]
    rows, sample = LabelledRows(300, seed=SEED), EncodingSample(250, seed=SEED)
    for i, y in enumerate(clouds):
        F = np.arange(len(y), dtype=np.float32)[:, None]
        rows.add(i, len(y), np.arange(len(y)), F, y, np.zeros(len(y), np.int64))
        sample.add(i, F)
    limits = thinning_limits([(i, np.arange(len(y)), y) for i, y in enumerate(clouds)], 300, SEED)
    for i, y in enumerate(clouds):
        under = np.flatnonzero(point_keys(i, np.arange(len(y)), THIN_SALT, SEED) <= limits[y])
        assert np.array_equal(under, rows.chosen(i))
    below = sample_limit([(i, len(y)) for i, y in enumerate(clouds)], 250, SEED)
    drawn = np.concatenate([np.flatnonzero(point_keys(i, np.arange(len(y)), SAMPLE_SALT, SEED) <= below) for i, y in enumerate(clouds)])
    assert len(drawn) == 250 and np.array_equal(np.sort(sample.rows()[:, 0]), np.sort(drawn.astype(np.float32)))
    assert (limits == np.iinfo(np.uint64).max).sum() == 256 - 3  # only the classes present are cut


def test_splitmix64_is_the_published_generator_on_scalars_and_arrays():
    from stacklsh.sampling import GOLDEN_GAMMA, splitmix64

    def reference(state):  # Steele, Lea and Flood's splitmix64, in Python's integers
        z = (state + GOLDEN_GAMMA) % (1 << 64)
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) % (1 << 64)
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) % (1 << 64)
        return z ^ (z >> 31)

    # the generator's first outputs from seed 0: its state moves by the gamma each step
    assert [int(splitmix64(np.uint64(k * GOLDEN_GAMMA % (1 << 64)))) for k in range(2)] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4]
    states = np.random.default_rng(5).integers(0, 1 << 63, 1000, dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    assert splitmix64(states).tolist() == [reference(int(s)) for s in states]
    assert int(splitmix64(states[3])) == reference(int(states[3]))
