"""A live class table: classes added, split, renamed and removed without moving an index, and
learners that go on from what they learned."""

import numpy as np
import pytest

from stacklsh import parts
from stacklsh.classes import UNLABELLED, ClassChange, ClassTable
from stacklsh.encoding import Encoding
from stacklsh.online import CodeLearners, ContextLearner, RowsRefused
from stacklsh.snapshot import model_from_bytes, model_to_bytes
from stacklsh.stacked import StackedLSH
from stacklsh.synthetic import street_scene

# the synthetic street's classes without its facades (label 4), which a change brings in later
FOUR = {"classes": [{"name": "vegetation", "reads": [3, 4, 5]}, {"name": "wire", "reads": [14]}, {"name": "pole", "reads": [64]},
                    {"name": "ground", "reads": [2]}]}
FACADE = ClassChange("add", "facade", reads=(6,))
PARAMS = dict(bits=4, folds=2, min_code_points=50, n_jobs=1)


def street(seed, n=6000, *, with_facades=False):
    """A synthetic street in the four-class table (facades unlabelled), or with facades as class 4."""
    points, labels = street_scene(n, seed=seed)
    labels = labels.astype(np.int64)
    if not with_facades:
        labels[labels == 4] = UNLABELLED
    return points, labels


def four_class_model(clouds=3):
    model = StackedLSH(class_table=FOUR, **PARAMS)
    for seed in range(clouds):
        points, labels = street(100 + seed)
        model.partial_fit(points, labels)
    return model


# -- the table ---------------------------------------------------------------------------------
TABLE = ClassTable.from_doc({"classes": [{"name": "ground", "reads": [2, 11]}, {"name": "vegetation", "reads": [3, 4, 5]},
                                         {"name": "building", "reads": [6]}], "ignore": [0, 1, 10]})


def test_an_added_class_comes_last_and_reads_its_codes():
    after = ClassChange("add", "car", reads=(10, 12)).apply(TABLE)
    assert after.names == ("ground", "vegetation", "building", "car")
    assert after.classes[3].writes == 10 and 10 not in after.ignore  # an ignored code is read from then on
    assert after.labels_of([2, 10, 12, 6]).tolist() == [0, 3, 3, 2]


def test_a_split_moves_codes_to_a_new_class_and_the_parent_writes_what_it_keeps():
    after = ClassChange("split", "vegetation", to="tree", reads=(5,)).apply(TABLE)
    assert after.names == ("ground", "vegetation", "building", "tree")
    assert after.classes[1].reads == (3, 4) and after.classes[1].writes == 3
    assert after.labels_of([3, 5]).tolist() == [1, 3]
    assert ClassChange("split", "vegetation", to="tree", reads=(5,)).origin(TABLE) == 1


def test_a_removed_class_keeps_its_index_reads_nothing_and_its_codes_are_ignored():
    after = ClassChange("remove", "vegetation").apply(TABLE)
    assert after.names == TABLE.names and after.live.tolist() == [True, False, True]
    assert after.labels_of([3, 4, 5, 6]).tolist() == [UNLABELLED] * 3 + [2]
    assert ClassTable.from_doc(after.to_doc()) == after  # "retired" travels in the document
    assert after.to_doc()["classes"][1] == {"name": "vegetation", "reads": [], "writes": 3, "retired": True}


def test_a_rename_keeps_the_codes():
    after = ClassChange("rename", "building", to="facade").apply(TABLE)
    assert after.names[2] == "facade" and after.classes[2].reads == (6,)


@pytest.mark.parametrize("change, message", [
    (ClassChange("add", "car", reads=(6,)), "read by 'building'"),
    (ClassChange("add", "ground", reads=(20,)), "a class 'ground' already"),
    (ClassChange("split", "vegetation", to="tree", reads=(3, 4, 5)), "rename it instead"),
    (ClassChange("split", "vegetation", to="tree", reads=(6,)), "does not read code 6"),
    (ClassChange("rename", "road", to="street"), "no class 'road'"),
])
def test_a_change_that_cannot_be_made_says_why(change, message):
    with pytest.raises(ValueError, match=message):
        change.apply(TABLE)


def test_a_table_keeps_two_live_classes_and_a_retired_class_stays_retired():
    fewer = ClassChange("remove", "vegetation").apply(TABLE)
    with pytest.raises(ValueError, match="two classes or more"):
        ClassChange("remove", "ground").apply(fewer)
    with pytest.raises(ValueError, match="retired"):
        ClassChange("rename", "vegetation", to="trees").apply(fewer)
    with pytest.raises(ValueError, match="already \\(retired\\)"):
        ClassChange("add", "vegetation", reads=(20,)).apply(fewer)


@pytest.mark.parametrize("doc, message", [
    ({"op": "merge", "name": "a"}, "one of add"),
    ({"op": "add", "name": "car"}, "gives the codes"),
    ({"op": "rename", "name": "car"}, "names the new class"),
    ({"op": "remove", "name": "car", "reads": [3]}, "takes no codes"),
    ({"op": "add", "name": "car", "reads": [70000]}, "integers 0..65535"),
    ({"op": "add", "name": "car", "reads": [10], "colour": "red"}, "unknown fields"),
    ("add car", "is a map"),
])
def test_a_malformed_change_is_refused(doc, message):
    with pytest.raises(ValueError, match=message):
        ClassChange.from_doc(doc)


# -- the encoding ------------------------------------------------------------------------------
def test_a_changed_encoding_keeps_the_codes_and_knows_where_it_came_from():
    encoding = four_class_model(1).encoding()
    added = encoding.with_class_change(FACADE)
    assert added.n_classes == 5 and added.id != encoding.id
    for name in ("feature_mean", "feature_scale", "hyperplanes", "masks"):
        np.testing.assert_array_equal(getattr(added, name), getattr(encoding, name))
    renamed = added.with_class_change(ClassChange("rename", "pole", to="post"))
    assert [c.op for c in renamed.changes_since(encoding)] == ["add", "rename"]
    assert renamed.changes_since(added) == [ClassChange("rename", "pole", to="post")]
    assert added.changes_since(renamed) is None and encoding.changes_since(encoding) == []
    other = StackedLSH(class_table=FOUR, **PARAMS).partial_fit(*street(500)).encoding()  # other scaling: not this encoding changed
    assert other.with_class_change(FACADE).changes_since(encoding) is None
    # the changes travel with it, and the id checks them
    doc = parts.unpack_part(parts.pack_part(renamed.to_doc()))
    assert Encoding.from_doc(doc) == renamed
    doc["class_changes"][1]["to"] = "mast"
    with pytest.raises(Exception, match="id does not match"):
        Encoding.from_doc(doc)


def test_an_encoding_without_changes_has_the_id_and_document_it_had():
    encoding = four_class_model(1).encoding()
    assert "class_changes" not in encoding.to_doc()
    assert Encoding.from_doc(encoding.to_doc()).id == encoding.id


# -- the learners ------------------------------------------------------------------------------
def test_an_added_class_is_learned_from_the_next_clouds_and_the_others_keep_theirs():
    model = four_class_model()
    test_points, test_labels = street(900, with_facades=True)
    before = model.predict(test_points)
    model.change_classes(FACADE)
    assert model.class_names() == ["vegetation", "wire", "pole", "ground", "facade"]
    assert model.encoding().changes_since(four_class_model().encoding()) == [FACADE]
    assert (model.predict(test_points) != before).mean() < 0.02  # a class that knows nothing is "surely not" nearly everywhere
    for seed in (200, 201, 202):
        model.partial_fit(*street(seed, with_facades=True))
    predicted = model.predict(test_points)
    # nearly as well as by a model that had the class from the start and saw every facade
    # since (here the local learners never predict facades: the final classifier learns
    # them, at the pace of its other classes)
    known = StackedLSH(class_table={"classes": FOUR["classes"] + [{"name": "facade", "reads": [6]}]}, **PARAMS)
    for seed in (100, 101, 102, 200, 201, 202):
        known.partial_fit(*street(seed, with_facades=True))
    facades = test_labels == 4
    recall, known_recall = (predicted[facades] == 4).mean(), (known.predict(test_points)[facades] == 4).mean()
    # (the rows the learners replay are steps too, and their steps shrink with every step:
    # here 0.23 of the facades found with the replay, 0.28 without; on Oakland's vehicles the
    # replay finds more, docs/BENCHMARKS.md)
    assert recall > 0.2 and recall > known_recall - 0.2, (recall, known_recall)
    ground = test_labels == 3
    assert (predicted[ground] == 3).mean() > 0.95 and (before[ground] == 3).mean() > 0.95


def test_a_cloud_labelled_mostly_where_the_added_class_is_leaves_the_others_where_they_were():
    # a class stepping and averaging as a fresh one learned this cloud's mix of classes (mostly
    # facades) and labelled a fifth of the street facade, old classes' accuracy 0.09 down
    model = four_class_model()
    test_points, test_labels = street(900, with_facades=True)
    old = (test_labels != 4) & (test_labels != UNLABELLED)
    accuracy_before = (model.predict(test_points)[old] == test_labels[old]).mean()
    model.change_classes(FACADE)
    points, labels = street(200, with_facades=True)
    others = (labels != 4) & (labels != UNLABELLED)
    labels[others & (np.random.default_rng(0).random(len(labels)) > 0.1)] = UNLABELLED
    model.partial_fit(points, labels)
    predicted = model.predict(test_points)
    assert (predicted[old] == test_labels[old]).mean() > accuracy_before - 0.02
    assert (predicted == 4).sum() <= 2 * (test_labels == 4).sum()


@pytest.mark.parametrize("change", [ClassChange("split", "vegetation", to="tree", reads=(5,)), ClassChange("rename", "wire", to="cable")])
def test_a_split_class_starts_as_its_parent_and_a_renamed_one_as_itself_and_no_label_changes(change):
    model = four_class_model()
    test_points, _ = street(900)
    before = model.predict(test_points)
    model.change_classes(change)
    np.testing.assert_array_equal(model.predict(test_points), before)  # a copy ties with its parent, which comes first


def test_a_removed_class_is_never_predicted_and_its_labels_are_refused():
    model = four_class_model()
    test_points, _ = street(900)
    assert (model.predict(test_points) == 0).any()
    model.change_classes(ClassChange("remove", "vegetation"))
    assert not (model.predict(test_points) == 0).any()
    points, labels = street(300)
    with pytest.raises(RowsRefused, match="retired"):
        model.partial_fit(points, labels)  # vegetation's labels
    labels[labels == 0] = UNLABELLED
    model.partial_fit(points, labels)
    assert not (model.predict(test_points) == 0).any()


def test_a_changed_model_saves_and_loads_with_its_changes():
    model = four_class_model(2).change_classes(FACADE)
    loaded = model_from_bytes(model_to_bytes(model), estimator=False)
    assert loaded.encoding().id == model.encoding().id
    test_points, _ = street(900)
    np.testing.assert_array_equal(loaded.predict(test_points), model.predict(test_points))


def test_learners_take_one_change_at_a_time_and_only_of_their_own_encoding():
    model = four_class_model(1)
    encoding = model.encoding()
    codes, context = CodeLearners(encoding), ContextLearner(encoding)
    with pytest.raises(ValueError, match="one class change"):
        codes.change_classes(StackedLSH(class_table=FOUR, **PARAMS).partial_fit(*street(500)).encoding().with_class_change(FACADE))
    twice = encoding.with_class_change(FACADE).with_class_change(ClassChange("rename", "pole", to="post"))
    with pytest.raises(ValueError, match="one class change"):
        context.change_classes(twice)
    codes.change_classes(encoding.with_class_change(FACADE))
    assert codes.table.coef_.shape[1] == 5 and codes.encoding.n_classes == 5


def test_a_new_context_column_is_scaled_as_its_block_until_its_own_rows_outweigh_that():
    from stacklsh.sgd import moments_scaling

    model = four_class_model()
    context = model.online_context_
    _, before = moments_scaling(context.moments)
    model.change_classes(FACADE)
    mean, scale = moments_scaling(context.moments)
    # rows of a cloud the local learners do not know facades in: its columns all but constant
    rng = np.random.default_rng(0)
    rows = (mean + scale * rng.standard_normal((5000, len(mean)))).astype(np.float32)
    new = np.arange(len(mean)) % 5 == 4
    rows[:, new] = 0.0
    rows[0, new] = 0.01
    context.learn(np.clip(rows, *context_bounds(context)), rng.integers(0, 5, 5000))
    _, after = moments_scaling(context.moments)
    for b in range(len(mean) // 5):
        assert after[b * 5 + 4] > 0.25 * before[b * 4:(b + 1) * 4].mean(), b  # not the near-zero spread of its own rows


def context_bounds(context):
    from stacklsh.online import context_row_bounds

    return context_row_bounds(context.encoding)
