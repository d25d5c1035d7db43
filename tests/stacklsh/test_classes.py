"""Class tables: names, the codes each class reads and writes, the codes ignored."""

import json

import numpy as np
import pytest

from stacklsh.classes import ASPRS_CODE_OF_CLASS, OAKLAND_CLASSES, OAKLAND_TABLE, UNLABELLED, ClassTable
from stacklsh.io import ClassTableError, read_class_table
from stacklsh.model import StackedLSHClassifier
from stacklsh.snapshot import model_from_bytes, model_to_bytes
from stacklsh.synthetic import street_scene

SEVEN = {
    "classes": [
        {"name": "ground", "reads": [2, 11]}, {"name": "low vegetation", "reads": [3]}, {"name": "medium vegetation", "reads": [4]},
        {"name": "high vegetation", "reads": [5]}, {"name": "building", "reads": [6]}, {"name": "wire", "reads": [13, 14], "writes": 14},
        {"name": "other", "reads": [7, 64, 65], "writes": 64},
    ],
    "ignore": [0, 1, 18],
}


def test_codes_become_class_indices_and_back():
    table = ClassTable.from_doc(SEVEN)
    codes = np.array([2, 11, 3, 4, 5, 6, 13, 14, 7, 64, 65, 0, 1, 18])
    labels = table.labels_of(codes)
    assert labels.tolist() == [0, 0, 1, 2, 3, 4, 5, 5, 6, 6, 6, 255, 255, 255]
    assert table.codes_of(labels).tolist() == [2, 2, 3, 4, 5, 6, 14, 14, 64, 64, 64, 1, 1, 1]
    assert ClassTable.from_doc(table.to_doc()) == table
    assert json.loads(json.dumps(table.to_doc())) == table.to_doc()  # plain data


def test_codes_the_table_does_not_know_are_named():
    with pytest.raises(ValueError, match=r"codes \[9, 17\].*9 water, 17 bridge deck"):
        ClassTable.from_doc(SEVEN).labels_of([2, 9, 17])


@pytest.mark.parametrize("doc, match", [
    ({"classes": []}, "1 to 254 classes"),
    ({"classes": [{"name": "a", "reads": [2]}, {"name": "a", "reads": [3]}]}, "distinct"),
    ({"classes": [{"name": "a", "reads": [2]}, {"name": "b", "reads": [2]}]}, "code 2 is read by both 'a' and 'b'"),
    ({"classes": [{"name": "a", "reads": [1]}]}, "code 1 is both read by 'a' and ignored"),
    ({"classes": [{"name": "a", "reads": [2], "writes": 9}, {"name": "b", "reads": [3], "writes": 9}]}, "both write code 9"),
    ({"classes": [{"name": "a", "reads": [70000]}]}, "integers 0..65535"),
    ({"classes": ["ground"]}, "give its codes"),
    ({"classes": [{"name": "a"}]}, "needs a name and its codes"),
    ({"classes": [{"name": "a", "reads": [2], "colour": "red"}]}, "unknown fields"),
    ({"classes": [{"name": "a", "reads": [2]}], "extra": 1}, "unknown fields"),
    ({"classes": [{"name": "a", "reads": [2]}], "ignore": "0"}, "ignore must be a list"),
    ([1, 2], "a map with a list of classes"),
])
def test_a_table_that_does_not_hold_together_says_why(doc, match):
    with pytest.raises(ValueError, match=match):
        ClassTable.from_doc(doc)


def test_a_table_from_the_asprs_classes_present():
    table = ClassTable.from_codes(np.array([0, 1, 2, 2, 6, 5, 70]))
    assert table.names == ("ground", "high vegetation", "building", "code 70")
    assert table.labels_of([1, 2, 5, 6, 70]).tolist() == [255, 0, 1, 2, 3]
    with pytest.raises(ValueError, match="no labelled point"):
        ClassTable.from_codes([0, 1, 1])


def test_oaklands_table_writes_the_codes_the_project_always_wrote():
    assert OAKLAND_CLASSES == ("vegetation", "wire", "pole", "ground", "facade")
    assert ASPRS_CODE_OF_CLASS == (5, 14, 64, 2, 6)
    assert OAKLAND_TABLE.labels_of([3, 4, 5, 14, 64, 2, 11, 6]).tolist() == [0, 0, 0, 1, 2, 3, 3, 4]


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_class_table_files(tmp_path, suffix):
    import yaml

    path = tmp_path / f"classes{suffix}"
    path.write_text(yaml.safe_dump(SEVEN) if suffix == ".yaml" else json.dumps(SEVEN))
    assert read_class_table(path) == ClassTable.from_doc(SEVEN)


@pytest.mark.parametrize("name, text, match", [
    ("bad.yaml", "classes: [name: {", "bad.yaml: not YAML"),
    ("bad.json", "{", "bad.json: Expecting"),
    ("codes.yaml", "classes: [{name: a, reads: [2]}, {name: b, reads: [2]}]", "codes.yaml: code 2 is read by both"),
    ("table.txt", "classes: []", "table.txt: a class table is .yaml"),
])
def test_bad_class_table_files_name_the_file_and_the_fault(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(ClassTableError, match=match):
        read_class_table(tmp_path / name)
    with pytest.raises(ClassTableError, match="no such file"):
        read_class_table(tmp_path / "missing.yaml")


def test_a_model_carries_its_class_table_into_its_snapshot():
    points, labels = street_scene(4000, seed=2)
    table = {"classes": [{"name": f"class {i}", "reads": [10 + i]} for i in range(7)]}
    model = StackedLSHClassifier(bits=2, folds=2, class_table=table).fit(points, labels)
    assert len(model.classes_) == 7  # the table's classes, not only the labels present (0..4)
    loaded = model_from_bytes(model_to_bytes(model))
    assert loaded.class_names() == [f"class {i}" for i in range(7)]
    assert loaded.classes_table() == ClassTable.from_doc(table)
    with pytest.raises(ValueError, match="class 0"):
        StackedLSHClassifier(class_table={"classes": [{"name": "class 0", "reads": [1]}]}).fit(points, labels)
    with pytest.raises(ValueError, match="not one of the 2 classes"):
        StackedLSHClassifier(class_table={"classes": [{"name": "a", "reads": [2]}, {"name": "b", "reads": [3]}]}).fit(points, labels)


def test_partial_fit_takes_its_classes_from_the_table():
    points, labels = street_scene(4000, seed=3)
    model = StackedLSHClassifier(bits=2, folds=2, class_table=OAKLAND_TABLE.to_doc()).partial_fit(points, labels)
    assert model.class_names() == list(OAKLAND_CLASSES) and len(model.classes_) == 5


def test_a_withheld_point_has_a_code_no_table_reads():
    from stacklsh.classes import WITHHELD

    table = ClassTable.from_codes([2, 6, WITHHELD, 1])
    assert [spec.reads for spec in table.classes] == [(2,), (6,)]  # neither 1 nor WITHHELD makes a class
    assert table.labels_of([2, WITHHELD, 6, 1]).tolist() == [0, UNLABELLED, 1, UNLABELLED]
    with pytest.raises(ValueError, match="codes must lie in 0..65535"):
        table.labels_of([-2])
