"""The Oakland 3-D protocol: label mapping, point matching, and the loaders on the real data."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from trainer import oakland
from trainer.oakland import (
    HOMEWORK_TO_CLASS,
    RAW_TO_CLASS,
    RGB_TO_CLASS,
    LabelledCloud,
    default_data_dir,
    load_raw_labelled,
    load_test,
    load_train,
    load_wider,
    map_raw_labels,
    match_subset,
)

# --------------------------------------------------------------------------- pure functions


def test_tables_cover_the_five_classes():
    for table in (RAW_TO_CLASS, HOMEWORK_TO_CLASS, RGB_TO_CLASS):
        assert set(table.values()) == set(range(len(OAKLAND_CLASSES)))
    assert RAW_TO_CLASS[1303] == OAKLAND_CLASSES.index("pole")  # trunks count as poles
    assert RGB_TO_CLASS[8388608] == OAKLAND_CLASSES.index("ground")


def test_map_raw_labels():
    ids = np.array([[1300, 1306, 1100], [1412, 1205, 9999]])
    out = map_raw_labels(ids)
    assert out.dtype == np.uint8 and out.shape == ids.shape
    assert out.tolist() == [[0, 0, 1], [4, UNLABELLED, UNLABELLED]]
    every = np.array(sorted(RAW_TO_CLASS))
    assert map_raw_labels(every).tolist() == [RAW_TO_CLASS[k] for k in every]
    assert map_raw_labels(np.array([0, -5, 10**9])).tolist() == [UNLABELLED] * 3
    assert map_raw_labels([]).shape == (0,)


def test_match_subset_rounding_and_duplicates():
    cloud = np.array([[221.12, 257.69, 8.31], [1.0, 2.0, 3.0], [221.12, 257.69, 8.31], [-4.0, 0.0, 0.01]])
    subset = np.array([[221.12, 257.69, 8.31], [-4.0, 0.0, 0.01], [1.004, 1.996, 3.0]], dtype=np.float32)
    assert match_subset(cloud, subset).tolist() == [0, 3, 1]
    assert match_subset(cloud, np.empty((0, 3))).tolist() == []


def test_match_subset_unmatched_count():
    cloud = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    with pytest.raises(ValueError, match="2 of 3 subset points"):
        match_subset(cloud, [[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [5.0, 5.0, 5.0]])


def test_match_subset_huge_extent_falls_back():
    cloud = np.array([[0.0, 0.0, 0.0], [1e6, 1e6, 1e6], [5.0, 5.0, 5.0]])
    assert match_subset(cloud, [[1e6, 1e6, 1e6], [5.0, 5.0, 5.0]]).tolist() == [1, 2]


def test_match_subset_large_random():
    rng = np.random.default_rng(0)
    cloud = np.round(rng.uniform(0, 300, (50_000, 3)), 2)
    pick = rng.choice(len(cloud), 5_000, replace=False)
    idx = match_subset(cloud, cloud[pick].astype(np.float32))
    np.testing.assert_array_equal(cloud[idx], cloud[pick])


def test_default_data_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("STACKLSH_DATA", raising=False)
    with pytest.raises(FileNotFoundError, match="--data"):
        default_data_dir()
    monkeypatch.setenv("STACKLSH_DATA", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="does not hold the Oakland"):
        default_data_dir()
    (tmp_path / "oakland3d" / "raw_xyz_label_conf").mkdir(parents=True)
    assert default_data_dir() == tmp_path / "oakland3d"
    monkeypatch.setenv("STACKLSH_DATA", str(tmp_path / "oakland3d"))
    assert default_data_dir() == tmp_path / "oakland3d"


def test_labelled_cloud_checks_shapes():
    with pytest.raises(ValueError, match="points must be"):
        LabelledCloud("x", np.zeros((3, 3), np.float32), np.zeros(2, np.uint8))


def test_unknown_part_lists_available(tmp_path):
    raw = tmp_path / "raw_xyz_label_conf"
    raw.mkdir()
    (raw / "oakland_part3_am.xyz_label_conf").write_text("1 2 3 1203 2\n")
    assert load_raw_labelled(tmp_path, "am").labels.tolist() == [3]
    with pytest.raises(FileNotFoundError, match="available: am"):
        load_raw_labelled(tmp_path, "zz")


# --------------------------------------------------------------------------- real data


@pytest.fixture
def numpy_parser_only(monkeypatch):
    """The text readers' line-by-line Python paths, which only an error message needs (which
    line is bad, the file line of a row), made to fail: a good file is parsed by numpy's C
    parser alone, about 0.1 s a file (the time bench.bench_inference reports as
    test_load_seconds), where reading it line by line in Python takes many times that."""
    import stacklsh.io.text

    def refused(*args, **kwargs):
        raise AssertionError("a good file was read line by line")

    monkeypatch.setattr(stacklsh.io.text, "data_lines", refused)
    monkeypatch.setattr(stacklsh.io.text, "locate_bad_line", refused)


def check_cloud(cloud: LabelledCloud, n_points: int):
    assert len(cloud) == n_points
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (n_points, 3)
    assert cloud.labels.dtype == np.uint8 and cloud.labels.shape == (n_points,)
    assert set(np.unique(cloud.labels).tolist()) <= set(range(len(OAKLAND_CLASSES))) | {UNLABELLED}


@pytest.mark.oakland
def test_load_train(oakland_dir, numpy_parser_only):
    cloud = load_train(oakland_dir)
    check_cloud(cloud, 100_000)
    assert cloud.name == "oakland_part3_an"
    assert int((cloud.labels != UNLABELLED).sum()) == 36_397
    # node_label counts of the homework file (SOURCE.md): 1004, 1100, 1103, 1200, 1400.
    assert cloud.class_counts().tolist() == [14135, 2389, 1086, 14085, 4702]


@pytest.mark.oakland
def test_load_test(oakland_dir, numpy_parser_only):
    cloud = load_test(oakland_dir)
    check_cloud(cloud, 99_976)
    counts = cloud.class_counts()
    assert counts.tolist() == [8322, 818, 1429, 67161, 12092]
    # The paper's majority baseline: "everything is ground".
    labelled = cloud.labels[cloud.labels != UNLABELLED]
    assert labelled.size == 89_822
    accuracy = np.mean(labelled == OAKLAND_CLASSES.index("ground"))
    assert accuracy == 67161 / 89822 and round(accuracy, 3) == 0.748


@pytest.mark.oakland
def test_load_test_rejects_wrong_counts(oakland_dir, monkeypatch):
    monkeypatch.setattr(oakland, "TEST_CLASS_COUNTS", (1, 2, 3, 4, 5))
    with pytest.raises(ValueError, match=r"class counts differ .* vegetation 8322 \(expected 1\)"):
        load_test(oakland_dir)


@pytest.mark.oakland
def test_load_wider(oakland_dir, numpy_parser_only):
    clouds = load_wider(oakland_dir.parent)  # the folder holding oakland3d/ works too
    assert [c.name for c in clouds] == [f"oakland_part3_{p}" for p in ("aj", "ak", "al", "ao", "ap")]
    for cloud, n in zip(clouds, (83459, 100000, 90366, 100000, 40826)):
        check_cloud(cloud, n)
    # Raw histogram of part3_ap (SOURCE.md): 1102:258 1202:770 1203:18449 1300:19393 1401:1956.
    assert clouds[-1].class_counts().tolist() == [19393, 258, 0, 770 + 18449, 1956]


@pytest.mark.oakland
def test_load_raw_labelled_matches_test_subset(oakland_dir):
    raw = load_raw_labelled(oakland_dir, "am")
    test = load_test(oakland_dir)
    np.testing.assert_array_equal(raw.points, test.points)
    scored = test.labels != UNLABELLED
    # SOURCE.md: every am.pcd point's class agrees with its raw label's class.
    np.testing.assert_array_equal(raw.labels[scored], test.labels[scored])


@pytest.mark.oakland
def test_the_training_and_test_clouds_are_at_the_reference_spacing(oakland_dir):
    from stacklsh.featureset import REFERENCE_SPACING, scale_for_spacing
    from stacklsh.spacing import SpacingSample

    spacings = {}
    for cloud in (load_train(oakland_dir), load_test(oakland_dir)):
        sample = SpacingSample()
        sample.add(cloud.points)
        spacings[cloud.name] = sample.spacing()
    # the reference is part3_an's spacing, and the test cloud is near enough to share its scale
    assert spacings["oakland_part3_an"] == pytest.approx(REFERENCE_SPACING, rel=1e-3)
    assert scale_for_spacing(spacings["oakland_part3_am"]) == 1.0, spacings
