"""SemanticKITTI scans (stacklsh.io.kitti): a .bin and its ../labels/.label read, bad files refused
with clear messages, .label files written; the benchmark's yaml as a class table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stacklsh.classes import ClassTable
from stacklsh.io import ClassTableError, CloudFormatError, read_class_table, read_cloud, read_kitti, write_kitti_labels, write_las
from stacklsh.io.kitti import labels_path

#: a few lines of the benchmark's semantic-kitti.yaml (its layout, ids and names)
KITTI_YAML = """name: "kitti"
labels:
  0 : "unlabeled"
  1 : "outlier"
  10: "car"
  40: "road"
  50: "building"
  52: "other-structure"
  70: "vegetation"
  252: "moving-car"
  258: "moving-truck"
  18: "truck"
color_map:
  0 : [0, 0, 0]
  10: [245, 150, 100]
learning_map:
  0 : 0
  1 : 0
  10: 1
  18: 2
  40: 3
  50: 4
  52: 0
  70: 5
  252: 1
  258: 2
learning_map_inv:
  0: 0
  1: 10
  2: 18
  3: 40
  4: 50
  5: 70
learning_ignore:
  0: True
  1: False
"""


def write_scan(folder: Path, frame: str, xyzr, labels=None) -> Path:
    """A scan in the benchmark's layout under ``folder``: velodyne/FRAME.bin and, when given,
    labels/FRAME.label (uint32, as given)."""
    scan = folder / "velodyne" / f"{frame}.bin"
    scan.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(xyzr, "<f4").tofile(scan)
    if labels is not None:
        (folder / "labels").mkdir(exist_ok=True)
        np.asarray(labels, "<u4").tofile(folder / "labels" / f"{frame}.label")
    return scan


@pytest.fixture
def scan_rows():
    rng = np.random.default_rng(3)
    xyzr = np.column_stack([rng.normal(0, 20, (50, 3)), rng.uniform(0, 1, 50)]).astype(np.float32)
    semantic = rng.choice([0, 10, 40, 252, 258], 50).astype(np.uint32)
    instance = rng.integers(0, 2**16, 50).astype(np.uint32)
    return xyzr, semantic, instance


def test_a_scan_and_its_labels_beside_the_velodyne_folder(tmp_path, scan_rows):
    xyzr, semantic, instance = scan_rows
    scan = write_scan(tmp_path / "sequences" / "07", "000042", xyzr, (instance << 16) | semantic)
    assert labels_path(scan) == tmp_path / "sequences" / "07" / "labels" / "000042.label"
    cloud = read_cloud(scan)  # by its suffix
    assert cloud.points.dtype == np.float64 and cloud.points.shape == (50, 3)
    np.testing.assert_array_equal(cloud.points, xyzr[:, :3].astype(np.float64))
    assert cloud.fields["intensity"].dtype == np.float32
    np.testing.assert_array_equal(cloud.fields["intensity"], xyzr[:, 3])
    assert cloud.labels.dtype == np.int64 and cloud.labels.tolist() == semantic.tolist()  # the lower 16 bits
    assert cloud.fields["instance"].tolist() == instance.tolist()  # the upper 16
    assert cloud.source == str(scan) and not cloud.offset.any()


def test_a_scan_without_labels_is_points_and_remission(tmp_path, scan_rows):
    xyzr, _, _ = scan_rows
    cloud = read_kitti(write_scan(tmp_path, "000000", xyzr))
    assert cloud.labels is None and set(cloud.fields) == {"intensity"} and len(cloud) == 50


@pytest.mark.parametrize(("damage", "message"), [
    (lambda scan, labels: scan.write_bytes(scan.read_bytes()[:-5]), r"000000\.bin: 795 bytes is not a whole number of points \(16 bytes each.*11 bytes after 49 points"),
    (lambda scan, labels: scan.write_bytes(b""), r"000000\.bin: no points \(the file is empty\)"),
    (lambda scan, labels: _set(scan, [(3, 1, np.nan), (7, 0, np.inf)]), r"000000\.bin: coordinate is not finite.*2 such point\(s\)"),
    (lambda scan, labels: _set(scan, [(9, 3, np.nan)]), r"000000\.bin: the remission of point 10 is not finite; 1 such point\(s\)"),
    (lambda scan, labels: labels.write_bytes(labels.read_bytes()[:-4]), r"000000\.label: holds 49 labels and 000000\.bin 50 points"),
    (lambda scan, labels: labels.write_bytes(labels.read_bytes() + b"\0\0"), r"000000\.label: 202 bytes is not a whole number of points \(4 bytes each"),
    (lambda scan, labels: scan.unlink(), r"000000\.bin: no such file"),
])
def test_bad_scans_are_refused_naming_the_file_and_the_fault(tmp_path, scan_rows, damage, message):
    xyzr, semantic, _ = scan_rows
    scan = write_scan(tmp_path, "000000", xyzr, semantic)
    damage(scan, labels_path(scan))
    with pytest.raises(CloudFormatError, match=message):
        read_cloud(scan)


def _set(scan: Path, cells) -> None:
    rows = np.fromfile(scan, "<f4").reshape(-1, 4)
    for row, column, value in cells:
        rows[row, column] = value
    rows.tofile(scan)


def test_label_files_are_written_as_the_benchmark_reads_them(tmp_path, scan_rows):
    xyzr, semantic, _ = scan_rows
    scan = write_scan(tmp_path, "000001", xyzr)
    labels_path(scan).parent.mkdir()
    write_kitti_labels(labels_path(scan), semantic.astype(np.uint16))
    assert labels_path(scan).stat().st_size == 4 * 50
    assert read_kitti(scan).labels.tolist() == semantic.tolist() and not read_kitti(scan).fields["instance"].any()
    with pytest.raises(ValueError, match=r"semantic id is 0..65535, got 0..70000"):
        write_kitti_labels(tmp_path / "x.label", np.array([0, 70000]))
    with pytest.raises(ValueError, match="one integer a point"):
        write_kitti_labels(tmp_path / "x.label", np.array([1.5]))
    assert not (tmp_path / "x.label").exists()


def test_the_benchmark_yaml_is_a_class_table(tmp_path):
    (tmp_path / "semantic-kitti.yaml").write_text(KITTI_YAML)
    table = read_class_table(tmp_path / "semantic-kitti.yaml")
    # learning_map's classes in order, named and written by learning_map_inv
    assert table.names == ("car", "truck", "road", "building", "vegetation")
    assert table.writes == (10, 18, 40, 50, 70)
    assert [spec.reads for spec in table.classes] == [(10, 252), (18, 258), (40,), (50,), (70,)]
    assert sorted(table.ignore) == [0, 1, 52]
    assert table.labels_of([10, 252, 258, 18, 0, 52, 70]).tolist() == [0, 0, 1, 1, 255, 255, 4]
    assert table.codes_of([0, 1, 4]).tolist() == [10, 18, 70]
    assert ClassTable.from_doc(table.to_doc()) == table  # it travels in a model as any table


@pytest.mark.parametrize(("text", "message"), [
    ("learning_map: {0: 0, 1: 0}", "no class to learn"),
    ("learning_map: {0: 0, 10: car}", "learning_map must map integer ids to int values"),
    ("learning_map: {10: 1}\nlabels: {10: 7}", "labels must map integer ids to str values"),
    ("learning_map: {70000: 1}", "codes are integers 0..65535, got 70000"),
])
def test_a_bad_benchmark_yaml_names_the_file_and_the_fault(tmp_path, text, message):
    (tmp_path / "kitti.yaml").write_text(text)
    with pytest.raises(ClassTableError, match=f"kitti.yaml: .*{message}"):
        read_class_table(tmp_path / "kitti.yaml")


def test_codes_beyond_a_byte_are_read_and_written_but_never_into_las(tmp_path, sample_las):
    table = ClassTable.from_doc({"classes": [{"name": "moving", "reads": [259], "writes": 259}, {"name": "road", "reads": [40]}]})
    assert table.labels_of([259, 40]).tolist() == [0, 1]
    codes = table.codes_of([0, 1])
    assert codes.dtype == np.uint16 and codes.tolist() == [259, 40]
    assert ClassTable.from_doc({"classes": [{"name": "road", "reads": [40]}]}).codes_of([0]).dtype == np.uint8  # LAS's, as before
    n = len(read_cloud(sample_las))
    with pytest.raises(ValueError, match="LAS classification holds codes 0-255 and the model's class table writes code 259"):
        write_las(tmp_path / "out.las", sample_las, np.zeros(n, np.uint8), table=table)
    assert not (tmp_path / "out.las").exists()


def test_the_shared_sample_reads_with_the_benchmarks_classes(kitti_sample):
    cloud = read_cloud(kitti_sample / "sequences" / "00" / "velodyne" / "000000.bin")
    assert 100_000 < len(cloud) < 150_000 and cloud.labels is not None
    assert 0 <= float(cloud.fields["intensity"].min()) and float(cloud.fields["intensity"].max()) <= 1
    assert np.abs(cloud.points).max() < 200  # metres around the car
    table = read_class_table(kitti_sample / "semantic-kitti.yaml")
    assert len(table) == 19 and table.names[:2] == ("car", "bicycle") and table.names[-1] == "traffic-sign"
    labels = table.labels_of(cloud.labels)  # every raw id of the scan is a class or not scored
    assert {"road", "building", "vegetation"} <= {table.names[k] for k in np.unique(labels[labels != 255])}
