"""Local learner tables: out-of-fold learners never see the rows they label."""

import numpy as np
import pytest

from stacklsh.batchsvm import thin_groups
from stacklsh.hashing import ball_masks, hash_codes, make_hyperplanes
from stacklsh.local import FULL, KNNTable, LinearTable, MajorityTable, assign_slots, ball_counts, slot_groups, thinned_slot_groups

RNG = np.random.default_rng(0)
N, D, CLASSES, FOLDS, BITS = 3000, 12, 4, 5, 3


def setup():
    X = RNG.standard_normal((N, D)).astype(np.float32)
    y = RNG.integers(0, CLASSES, N)  # labels unrelated to X: only memory can predict them
    folds = RNG.integers(0, FOLDS, N)
    codes = hash_codes(X, make_hyperplanes(D, BITS, seed=1))
    masks = ball_masks(BITS, 1)
    slot_of_code, populated = assign_slots(ball_counts(codes, masks, 1 << BITS), 20)
    return X, y, folds, codes, masks, slot_of_code, len(populated) + 1


def test_ball_counts_count_the_rows_of_every_codes_ball():
    codes = RNG.integers(0, 1 << BITS, 400)
    masks = ball_masks(BITS, 1)
    in_ball = codes[:, None] ^ masks[None, :]  # the ball codes each row lies in
    expected = [(in_ball == code).any(axis=1).sum() for code in range(1 << BITS)]
    assert ball_counts(codes, masks, 1 << BITS).tolist() == expected


def test_no_point_is_labelled_by_a_learner_that_saw_it():
    X, y, folds, codes, masks, slot_of_code, n_slots = setup()
    table = KNNTable(CLASSES, FOLDS, k=1).fit(X, y, folds, codes, masks, slot_of_code, n_slots)
    slots = slot_of_code[codes]
    # the full learner holds every row: 1-NN finds the row itself, at distance 0
    full = table.scores(X, slots, None).argmax(axis=1)
    assert (full == y).mean() == 1.0
    # out of fold, the row is not there: random labels are guessed at chance
    oof = table.scores(X, slots, folds).argmax(axis=1)
    assert (oof == y).mean() < 1.0 / CLASSES + 0.05


def test_fold_learners_are_trained_without_their_fold():
    X, y, folds, codes, masks, slot_of_code, n_slots = setup()
    table = LinearTable(CLASSES, FOLDS, C=0.1).fit(X, y, folds, codes, masks, slot_of_code, n_slots)
    per = FOLDS + 1
    # the global learner of fold f saw exactly the rows outside fold f
    for f in range(FOLDS):
        assert table.n_seen_[f] == (folds != f).sum()
    assert table.n_seen_[FOLDS] == N
    # and a code's learners saw its Hamming ball's rows outside the fold
    slot = 1
    members = np.flatnonzero((slot_of_code[codes[:, None] ^ masks[None, :]] == slot).any(axis=1))
    for f in range(FOLDS):
        assert table.n_seen_[slot * per + f] == (folds[members] != f).sum()


@pytest.mark.parametrize("shard", [(0, 1), (0, 2), (1, 2)])
@pytest.mark.parametrize("with_global", [True, False])
def test_slot_groups_give_each_slot_the_rows_of_its_ball_in_row_order(shard, with_global):
    codes = RNG.integers(0, 1 << BITS, 500)
    masks = ball_masks(BITS, 1)
    own = np.arange(shard[0], 1 << BITS, shard[1])  # a shard's codes; the others have no slot here
    slot_of_code = np.zeros(1 << BITS, np.int64)
    slot_of_code[own] = np.arange(1, len(own) + 1)
    slots, starts, rows = slot_groups(codes, masks, slot_of_code, with_global=with_global)
    expected = {0: np.arange(len(codes))} if with_global else {}
    for code in own:
        in_ball = np.flatnonzero(((codes[:, None] ^ masks[None, :]) == code).any(axis=1))
        if len(in_ball):
            expected[int(slot_of_code[code])] = in_ball
    assert slots.tolist() == sorted(expected)
    assert len(starts) == len(slots) + 1 and starts[0] == 0 and starts[-1] == len(rows)
    for g, slot in enumerate(slots):
        assert np.array_equal(rows[starts[g]:starts[g + 1]], expected[int(slot)]), slot


def test_slot_groups_of_no_rows_are_none_and_codes_beyond_the_table_are_refused():
    masks = ball_masks(BITS, 1)
    slot_of_code = np.arange(1 << BITS)
    slots, starts, rows = slot_groups(np.zeros(0, np.int64), masks, slot_of_code)
    assert len(slots) == len(rows) == 0 and starts.tolist() == [0]
    with pytest.raises(ValueError, match="must lie in 0..7"):
        slot_groups(np.array([8]), masks, slot_of_code)
    with pytest.raises(ValueError, match="must lie in 0..2"):  # 2 ^ 1 is 3: past a table of 3
        slot_groups(np.array([2]), np.array([1, 2]), np.arange(3))


@pytest.mark.parametrize("n_folds", [0, 3])
@pytest.mark.parametrize("with_global", [True, False])
def test_thinned_slot_groups_are_the_slot_groups_thinned(n_folds, with_global):
    # the groups thinned as they are made: the rows, weights and counts of thinning them whole
    bits = 5
    share = 0.7 ** np.arange(1 << bits)
    codes = RNG.choice(1 << bits, 20_000, p=share / share.sum())  # the high codes' balls rare
    masks = ball_masks(bits, 2)
    y = np.minimum(RNG.integers(0, 6, len(codes)), RNG.integers(0, 6, len(codes)))  # classes of 6,000 to 600 rows
    folds = RNG.integers(0, max(n_folds, 1), len(codes))
    slot_of_code, _ = assign_slots(ball_counts(codes, masks, 1 << bits), 3_000)  # some codes served by the global slot alone
    assert (slot_of_code == 0).any() and (slot_of_code > 0).any()
    slots, starts, rows = slot_groups(codes, masks, slot_of_code, with_global=with_global)
    kept_starts, kept, weights, seen = thin_groups(y, starts, rows, folds, 6, n_folds, 300, seed=4)
    assert len(kept) < len(rows) / 3  # the bound thins
    got = thinned_slot_groups(codes, masks, slot_of_code, y, folds, 6, n_folds, 300, seed=4, with_global=with_global)
    for a, b in zip(got[:4], (slots, kept_starts, kept, weights), strict=True):
        np.testing.assert_array_equal(a, b)
    counts = got[4]
    assert counts.shape == (len(slots), n_folds + 1, 6)
    np.testing.assert_array_equal(counts.sum(axis=2), seen)
    for g in range(len(slots)):
        members = rows[starts[g]:starts[g + 1]]
        for f in range(n_folds + 1):
            own = members if f == n_folds else members[folds[members] != f]
            np.testing.assert_array_equal(counts[g, f], np.bincount(y[own], minlength=6))
    import numba

    threads = numba.get_num_threads()
    try:  # one chunk of rows, or as many as the threads: the same groups
        numba.set_num_threads(1)
        alone = thinned_slot_groups(codes, masks, slot_of_code, y, folds, 6, n_folds, 300, seed=4, with_global=with_global)
    finally:
        numba.set_num_threads(threads)
    assert all(np.array_equal(a, b) for a, b in zip(alone, got, strict=True))
    with pytest.raises(ValueError, match="one label and one fold a row"):
        thinned_slot_groups(codes, masks, slot_of_code, y[:-1], folds, 6, n_folds, 300, seed=4)
    with pytest.raises(ValueError, match="labels must lie in 0..4"):
        thinned_slot_groups(codes, masks, slot_of_code, y, folds, 5, n_folds, 300, seed=4)


def test_a_linear_tables_bounded_fit_is_that_of_its_groups_thinned_whole():
    from stacklsh.batchsvm import fit_svms

    X, y, folds, codes, masks, slot_of_code, n_slots = setup()
    bounded = LinearTable(CLASSES, FOLDS, C=0.1, class_rows=200).fit(X, y, folds, codes, masks, slot_of_code, n_slots)
    # the groups written whole, thinned inside the solver
    slots, starts, rows = slot_groups(codes, masks, slot_of_code)
    coef, intercept, n_seen = fit_svms(X, y, starts, rows, CLASSES, 0.1, row_fold=folds, n_folds=FOLDS, class_rows=200)
    index = (slots[:, None] * (FOLDS + 1) + np.arange(FOLDS + 1)).ravel()
    np.testing.assert_array_equal(bounded.coef_[index], coef.reshape(len(index), CLASSES, -1))
    np.testing.assert_array_equal(bounded.intercept_[index], intercept.reshape(len(index), -1))
    np.testing.assert_array_equal(bounded.n_seen_[index], n_seen.ravel())
    every = LinearTable(CLASSES, FOLDS, C=0.1).fit(X, y, folds, codes, masks, slot_of_code, n_slots)
    assert not np.array_equal(every.coef_, bounded.coef_)  # the bound thinned something


def test_majority_counts_match_the_fold_protocol():
    X, y, folds, codes, masks, slot_of_code, n_slots = setup()
    table = MajorityTable(CLASSES, FOLDS).fit(X, y, folds, codes, masks, slot_of_code, n_slots)
    counts = table.counts_.reshape(n_slots, FOLDS + 1, CLASSES)
    assert np.array_equal(counts[0, FOLDS], np.bincount(y, minlength=CLASSES))
    assert np.array_equal(counts[0, 2], np.bincount(y[folds != 2], minlength=CLASSES))
    scores = table.scores(X, slot_of_code[codes], None)
    assert np.allclose(scores.sum(axis=1), 1.0)


def test_online_linear_table_learns_a_separable_problem():
    centres = np.array([[3.0, 0.0], [-3.0, 0.0], [0.0, 3.0], [0.0, -3.0]])
    y = RNG.integers(0, 4, 4000)
    X = (centres[y] + 0.7 * RNG.standard_normal((4000, 2))).astype(np.float32)
    codes = np.zeros(4000, np.int64)
    masks = np.array([0])
    slot_of_code = np.zeros(1, np.int64)
    table = LinearTable(4, 0, C=1.0)
    for batch in np.array_split(np.arange(4000), 8):
        table.partial_fit(X[batch], y[batch], np.zeros(len(batch), np.int64), codes[batch], masks, slot_of_code, 1)
    predicted = table.scores(X, np.zeros(4000, np.int64), None).argmax(axis=1)
    assert (predicted == y).mean() > 0.9
    # a table rebuilt from its arrays resumes where it stopped
    clone = LinearTable(4, 0, C=1.0).load_state(table.state())
    assert np.array_equal(clone.scores(X, np.zeros(4000, np.int64), None), table.scores(X, np.zeros(4000, np.int64), None))
    clone.partial_fit(X[:500], y[:500], np.zeros(500, np.int64), codes[:500], masks, slot_of_code, 1)
    assert (clone.scores(X, np.zeros(4000, np.int64), None).argmax(axis=1) == y).mean() > 0.9


def test_out_of_fold_index_defers_to_global_when_a_learner_is_empty():
    X, y, folds, codes, masks, slot_of_code, n_slots = setup()
    table = LinearTable(CLASSES, FOLDS).fit(X, y, folds, codes, masks, slot_of_code, n_slots)
    table.n_seen_[(FOLDS + 1) * 1 + 0] = 0  # pretend slot 1, fold 0 saw nothing
    slots = np.ones(5, np.int64)
    f = np.zeros(5, np.int64)
    assert np.allclose(table.scores(X[:5], slots, f), table.scores(X[:5], np.zeros(5, np.int64), f))
    assert FULL == -1


def test_online_knn_index_follows_slots_not_codes():
    X, y, folds, codes, masks, slot_of_code, n_slots = setup()
    # slots handed out out of code order, as online growth does
    reversed_slots = np.zeros_like(slot_of_code)
    populated = np.flatnonzero(slot_of_code)
    reversed_slots[populated] = slot_of_code[populated][::-1]
    table = KNNTable(CLASSES, FOLDS, k=1).fit(X[:1500], y[:1500], folds[:1500], codes[:1500], masks, reversed_slots, n_slots)
    table.partial_fit(X[1500:], y[1500:], folds[1500:], codes[1500:], masks, reversed_slots, n_slots)
    full = table.scores(X, reversed_slots[codes], None).argmax(axis=1)
    assert (full == y).mean() == 1.0


def test_sgd_pass_by_slot_equals_each_learner_alone():
    """Every learner of a slot steps through the slot's rows outside its fold, in their order,
    exactly as it would alone; a slot in no group is left as it was."""
    from stacklsh.sgd import hinge_sgd_pass

    rng = np.random.default_rng(3)
    n_folds, per, c, d = 3, 4, 3, 5
    X = rng.standard_normal((400, d)).astype(np.float32)
    y, row_fold = rng.integers(0, c, 400), rng.integers(0, n_folds, 400)
    rows_of = {0: rng.permutation(400), 2: rng.permutation(400)[:150]}
    coef, b, steps = np.zeros((3 * per, c, d), np.float32), np.zeros((3 * per, c), np.float32), np.zeros(3 * per, np.int64)
    avg, avg_b = coef.copy(), b.copy()
    slots = np.array([2, 0])
    hinge_sgd_pass(coef, b, avg, avg_b, steps, X, y, row_fold, slots, np.array([0, 150, 550]), np.r_[rows_of[2], rows_of[0]], n_folds, 0.01)
    assert not coef[per:2 * per].any() and not steps[per:2 * per].any()
    for slot, rows in rows_of.items():
        for f in range(per):
            mine = rows if f == n_folds else rows[row_fold[rows] != f]
            one = [np.zeros((1, c, d), np.float32), np.zeros((1, c), np.float32), np.zeros((1, c, d), np.float32), np.zeros((1, c), np.float32), np.zeros(1, np.int64)]
            hinge_sgd_pass(*one, X, y, row_fold, [0], [0, len(mine)], mine, 0, 0.01)
            L = slot * per + f
            assert steps[L] == len(mine) == one[4][0]
            np.testing.assert_allclose(coef[L], one[0][0], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(avg[L], one[2][0], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(avg_b[L], one[3][0], rtol=1e-5, atol=1e-6)


def test_sgd_pass_refuses_unknown_or_repeated_slots():
    from stacklsh.sgd import hinge_sgd_pass

    coef, b, steps = np.zeros((2, 3, 4), np.float32), np.zeros((2, 3), np.float32), np.zeros(2, np.int64)
    X, y, fold = np.ones((1, 4), np.float32), np.zeros(1, np.int64), np.zeros(1, np.int64)
    with pytest.raises(ValueError, match="slots must lie"):
        hinge_sgd_pass(coef, b, coef.copy(), b.copy(), steps, X, y, fold, [2], [0, 1], [0], 0, 0.1)
    with pytest.raises(ValueError, match="one group only"):
        hinge_sgd_pass(coef, b, coef.copy(), b.copy(), steps, X, y, fold, [1, 1], [0, 1, 1], [0], 0, 0.1)


def test_a_windowed_mean_follows_a_class_that_comes_late_where_the_whole_past_lags():
    from stacklsh.sgd import AVERAGE_WINDOW, hinge_sgd_pass

    rng = np.random.default_rng(0)
    centres = np.array([[1, 0], [-1, 0], [0, 1]], np.float32)

    def rows(n, classes):
        y = rng.choice(classes, n)
        return (centres[y] + rng.normal(0, 0.2, (n, 2))).astype(np.float32), y

    recall = {}
    for window in (0, AVERAGE_WINDOW):
        rng = np.random.default_rng(0)  # the same rows for both
        coef, b = np.zeros((1, 3, 2), np.float32), np.full((1, 3), -1.0, np.float32)  # class 2: "surely not" until it comes
        avg, avg_b, steps = coef.copy(), b.copy(), np.zeros(1, np.int64)
        for n, classes in ((8_000, [0, 1]), (8_000, [0, 1, 2])):  # a past of two classes, then the third among them
            X, y = rows(n, classes)
            hinge_sgd_pass(coef, b, avg, avg_b, steps, X, y, np.zeros(n, np.int64), np.array([0]), np.array([0, n]), np.arange(n), 0, 0.1, window=window)
        X, y = rows(3_000, [0, 1, 2])
        predicted = np.argmax(X @ avg[0].T + avg_b[0], axis=1)
        recall[window] = [(predicted[y == c] == c).mean() for c in range(3)]
    assert min(recall[AVERAGE_WINDOW][:2]) > 0.99 and min(recall[0][:2]) > 0.99  # the classes of the past hold either way
    assert recall[AVERAGE_WINDOW][2] > 0.4 > 0.2 > recall[0][2], recall  # the new one: the past's zeros outweigh it in the whole mean
