"""The replay sample of the online local learners (stacklsh.replay) and what it keeps."""

import numpy as np
import pytest

from stacklsh.classes import UNLABELLED
from stacklsh.online import CodeLearners
from stacklsh.replay import ReplaySample, replay_count
from stacklsh.stacked import StackedLSH
from stacklsh.synthetic import street_scene


def stream_into(sample, n, batches):
    """Rows 0 .. n-1 (each row its own index) offered to ``sample`` in ``batches`` cuts."""
    index = np.arange(n)
    for part in np.array_split(index, batches):
        sample.add(part[:, None].astype(np.float32), part)


@pytest.mark.parametrize("batches", [1, 7, 100], ids=["one batch", "seven", "a hundred"])
def test_a_sample_holds_an_even_share_of_the_whole_stream_however_it_came(batches):
    sample = ReplaySample(500, seed=3)
    stream_into(sample, 20_000, batches)
    (rows, index) = sample.held()
    assert sample.seen == 20_000 and len(sample) == 500
    assert np.array_equal(rows[:, 0], index)  # the columns of a row stay together
    assert len(np.unique(index)) == 500  # no row held twice
    # each twentieth of the stream holds about 25 of the 500 (a binomial's sd is about 5):
    # the first rows are not kept over the later, nor the later over the first
    per_twentieth = np.bincount(index // 1000, minlength=20)
    assert per_twentieth.min() >= 8 and per_twentieth.max() <= 45, per_twentieth


def test_a_sample_fills_before_it_replaces_and_draws_only_what_it_holds():
    sample = ReplaySample(100, seed=0)
    stream_into(sample, 60, 3)
    assert len(sample) == 60 and np.array_equal(np.sort(sample.held()[1]), np.arange(60))
    rows, index = sample.draw(1000)
    assert len(index) == 1000 and set(index.tolist()) <= set(range(60))
    assert np.array_equal(rows[:, 0], index)
    assert len(ReplaySample(10).draw(5)) == 0  # nothing added: no columns to draw
    assert replay_count(1000, 0, 0.5) == 0 and replay_count(1000, 10, 0.5) == 500 and replay_count(1000, 10, 0.0) == 0


def test_a_sample_refuses_ragged_rows_and_holds_nothing_at_capacity_zero():
    sample = ReplaySample(10)
    with pytest.raises(ValueError, match="one length"):
        sample.add(np.zeros((3, 2)), np.zeros(2))
    sample.add(np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="of 2"):
        sample.add(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="0 rows or more"):
        ReplaySample(-1)
    empty = ReplaySample(0)
    empty.add(np.zeros((3, 2)), np.zeros(3))
    assert empty.seen == 3 and len(empty) == 0 and empty.draw(4) == ()


def test_a_restored_sample_goes_on_as_the_original():
    original = ReplaySample(50, seed=[7, 1])
    stream_into(original, 400, 4)
    original.draw(10)
    restored = ReplaySample(50, seed=[7, 1])
    restored.restore(original.seen, original.draws, original.held())
    for sample in (original, restored):
        sample.add(np.arange(400, 500, dtype=np.float32)[:, None], np.arange(400, 500))
    assert np.array_equal(original.held()[1], restored.held()[1])
    assert np.array_equal(original.draw(30)[1], restored.draw(30)[1])
    with pytest.raises(ValueError, match="holds 50 rows"):
        restored.restore(400, 0, [np.zeros((10, 1)), np.zeros(10)])


def test_kept_rows_are_all_the_sample_holds_after():
    sample = ReplaySample(100, seed=0)
    stream_into(sample, 1000, 5)
    sample.keep(lambda rows, index: index % 2 == 0)
    kept = sample.held()[1]
    assert len(kept) > 30 and (kept % 2 == 0).all() and sample.seen == len(kept)
    assert (sample.draw(200)[1] % 2 == 0).all()


# -- in the learners ---------------------------------------------------------------------------
PARAMS = dict(bits=4, folds=2, min_code_points=50, n_jobs=1)


def one_class_place(seed, keep=0):
    """A street where only class ``keep`` is labelled: a place that teaches one class alone."""
    points, labels = street_scene(6000, seed=seed)
    labels = labels.astype(np.int64)
    labels[labels != keep] = UNLABELLED
    return points, labels


def local_accuracy(model, points, labels):
    return float((model.local_scores(points)[0].argmax(axis=1) == labels).mean())


def test_the_replay_keeps_what_the_local_learners_knew_while_a_place_teaches_one_class():
    test_points, test_labels = street_scene(6000, seed=900)
    kept = {}
    for share in (0.0, 0.5):
        model = StackedLSH(**PARAMS, online_replay=share)
        for seed in range(3):
            model.partial_fit(*street_scene(6000, seed=100 + seed), classes=np.arange(5) if seed == 0 else None)
        before = local_accuracy(model, test_points, test_labels)
        for k in range(40):
            model.partial_fit(*one_class_place(200 + k % 3))
        kept[share] = (before, local_accuracy(model, test_points, test_labels))
        codes = model.online_codes_
        # the replayed rows are steps, not points learned
        assert codes.points_learned == sum(int((street_scene(6000, seed=100 + s)[1] != UNLABELLED).sum()) for s in range(3)) + sum(
            int((one_class_place(200 + k % 3)[1] != UNLABELLED).sum()) for k in range(40))
        assert (codes.rows_replayed > 0) == (share > 0)
    (before, without), (before_with, with_replay) = kept[0.0], kept[0.5]
    assert abs(before - before_with) < 0.01  # the first place learned as well either way
    # without the replay, forty clouds of one class erase much of the others
    assert without < before - 0.1 and with_replay > without + 0.05, kept


def test_a_model_without_replay_has_the_encoding_it_had_before_the_replay():
    points, labels = street_scene(3000, seed=1)
    without = StackedLSH(**PARAMS, online_replay=0.0).partial_fit(points, labels, classes=np.arange(5))
    with_replay = StackedLSH(**PARAMS).partial_fit(points, labels, classes=np.arange(5))
    assert "online_replay" not in without.encoding().params and with_replay.encoding().params["online_replay"] == 0.5
    # an encoding from before the replay (no key) replays nothing
    assert StackedLSH.params_from_doc(without.encoding().params)["online_replay"] == 0.0
    assert CodeLearners(without.encoding()).replay_share == 0.0 and CodeLearners(with_replay.encoding()).replay_share == 0.5


def test_online_replay_is_checked():
    for value, error in ((-0.1, ValueError), (float("nan"), ValueError), (11.0, ValueError), ("0.5", TypeError), (True, TypeError)):
        with pytest.raises(error, match="online_replay"):
            StackedLSH(online_replay=value).validate_params()


def test_a_snapshot_of_a_model_without_replay_has_the_parameters_of_before_the_replay():
    from stacklsh.codec import unpack
    from stacklsh.snapshot import model_from_bytes, model_to_bytes

    points, labels = street_scene(3000, seed=1)
    for share in (0.0, 0.5):
        model = StackedLSH(**PARAMS, online_replay=share).partial_fit(points, labels, classes=np.arange(5))
        data = model_to_bytes(model)
        assert ("online_replay" in unpack(data)["params"]) == (share > 0)
        loaded = model_from_bytes(data, estimator=False)
        assert loaded.online_replay == share
        # `stacklsh info` says what a fleet started from it replays
        from cli.info import format_description

        assert loaded.describe()["online"] == {"replay": share}
        assert ("replays 0.5 of each labelled batch" if share else "no replay") in format_description(loaded.describe())


def test_a_class_change_leaves_no_row_in_the_sample_that_the_new_table_would_misread():
    from stacklsh.classes import ClassChange

    table = {"classes": [{"name": "vegetation", "reads": [3, 4, 5]}, {"name": "wire", "reads": [14]}, {"name": "pole", "reads": [64]},
                         {"name": "ground", "reads": [2, 11]}, {"name": "facade", "reads": [6]}]}
    model = StackedLSH(**PARAMS, class_table=table)
    for seed in range(2):
        model.partial_fit(*street_scene(6000, seed=100 + seed))
    codes = model.online_codes_
    held = codes.replay.held()[2].copy()  # held() gives views of the sample
    assert set(np.unique(held)) == set(range(5))
    # a removed class: its rows leave the sample, the others stay
    model.change_classes(ClassChange("remove", "wire"))
    left = codes.replay.held()[2].copy()
    assert 1 not in left and len(left) == int((held != 1).sum())
    # a rename changes what no row means
    model.change_classes(ClassChange("rename", "pole", to="post"))
    assert np.array_equal(codes.replay.held()[2], left)
    # an added class (and a split): the old rows are of a world without it, and go
    model.change_classes(ClassChange("add", "car", reads=(10,)))
    assert len(codes.replay) == 0
    points, labels = street_scene(6000, seed=102)
    model.partial_fit(points, np.where(labels == 1, UNLABELLED, labels))  # no wire any more
    assert len(codes.replay) > 0 and 1 not in codes.replay.held()[2]
