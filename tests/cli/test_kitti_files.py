"""SemanticKITTI scans through the command, as a user runs it: stacklsh train .../velodyne/NNNNNN.bin
--classes semantic-kitti.yaml, stacklsh eval, stacklsh classify --out x.label (small synthetic
streets in the benchmark's layout; the fit kept small as in test_train_eval_files.py)."""

import json

import numpy as np
import pytest

from cli.main import main
from stacklsh.io import read_cloud
from stacklsh.io.kitti import labels_path
from stacklsh.snapshot import load_model
from stacklsh.synthetic import street_scene

SMALL = ["--bits", "2", "--features", "compact", "--quiet"]

#: the benchmark's yaml for five of its classes; moving-truck (258, beyond a byte) is a truck
YAML = """labels: {0: unlabeled, 18: truck, 40: road, 50: building, 70: vegetation, 80: pole, 258: moving-truck}
learning_map: {0: 0, 18: 1, 40: 2, 50: 3, 70: 4, 80: 5, 258: 1}
learning_map_inv: {0: 0, 1: 18, 2: 40, 3: 50, 4: 70, 5: 80}
"""
#: the raw id of each class of the synthetic street: vegetation, wire (as moving trucks), pole, ground (road), facade (building)
RAW_IDS = np.array([70, 258, 80, 40, 50], np.uint32)


def write_scan(sequence, frame: str, seed: int, n: int = 2500):
    """A synthetic street as scan ``frame`` of ``sequence`` (velodyne/ and labels/), every tenth
    point unlabeled (0); its .bin, points and raw ids."""
    points, labels = street_scene(n, seed=seed)
    raw = RAW_IDS[labels]
    raw[::10] = 0
    scan = sequence / "velodyne" / f"{frame}.bin"
    scan.parent.mkdir(parents=True, exist_ok=True)
    labels_path(scan).parent.mkdir(exist_ok=True)
    remission = np.random.default_rng(seed).uniform(0, 1, n)
    np.column_stack([points, remission]).astype("<f4").tofile(scan)
    (raw | np.uint32(3 << 16)).astype("<u4").tofile(labels_path(scan))  # an instance id in the upper bits
    return scan, points.astype(np.float32).astype(np.float64), raw


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    """Two scans of a sequence, the yaml, and the model of `stacklsh train 000000.bin --classes semantic-kitti.yaml`."""
    root = tmp_path_factory.mktemp("kitti")
    sequence = root / "sequences" / "00"
    scans = [write_scan(sequence, f"00000{i}", seed=i + 1) for i in range(2)]
    (root / "semantic-kitti.yaml").write_text(YAML)
    model = root / "m.slh"
    assert main(["train", str(scans[0][0]), "--classes", str(root / "semantic-kitti.yaml"), "--out", str(model), *SMALL]) == 0
    return root, scans, model


def test_a_scan_trains_with_the_benchmarks_classes_and_is_scored_with_mean_iou(kitti, capsys):
    root, scans, model_path = kitti
    model = load_model(model_path)
    assert model.class_names() == ["truck", "road", "building", "vegetation", "pole"]
    assert model.points_learned_ == 2250  # the unlabeled tenth is geometry only
    report_path = root / "report.json"
    assert main(["eval", "--model", str(model_path), str(scans[1][0]), "--out", str(report_path), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert "code 0 (never classified) 250 points" in err  # not scored, and said so
    head = out.splitlines()[0].split()
    assert head[:7] == ["file", "points", "scored", "accuracy", "mean", "F1", "mean"] and "IoU" in head
    assert "mean IoU over the 5 of 5 classes in the scored truth or predicted" in out
    pooled = json.loads(report_path.read_text())["pooled"]
    assert pooled["points_scored"] == 2250 and pooled["iou_classes"] == 5
    assert pooled["overall_accuracy"] > 0.8 and 0 < pooled["mean_iou"] <= pooled["overall_accuracy"]
    assert pooled["per_class"]["truck"]["support"] == int((scans[1][2] == 258).sum())  # moving trucks scored as trucks


def test_classify_writes_the_raw_ids_of_the_classes_as_a_label_file(kitti, capsys):
    root, scans, model_path = kitti
    scan, points, _ = scans[1]
    out = root / "predicted" / "000001.label"
    out.parent.mkdir()
    assert main(["classify", str(scan), "--model", str(model_path), "--out", str(out), "--quiet"]) == 0
    assert "SemanticKITTI labels" in capsys.readouterr().out
    written = np.fromfile(out, "<u4")
    model = load_model(model_path)
    assert len(written) == len(points) and set(np.unique(written)) <= {18, 40, 50, 70, 80}
    assert model.attributes == ("intensity",)  # the remission every training scan carries
    fields = read_cloud(scan).fields
    np.testing.assert_array_equal(written, model.classes_table().codes_of(model.predict(points, fields=fields)))


@pytest.mark.parametrize(("argv", "message"), [
    (["train", "{s}/velodyne/000000.bin"], "000000.bin: a SemanticKITTI scan's ids are not ASPRS codes; give --classes"),
    (["train", "{s}/velodyne/000002.bin", "--classes", "{r}/semantic-kitti.yaml"], "000002.bin: no codes: expected ../labels/000002.label beside its folder"),
    (["train", "{s}/labels/000000.label", "--classes", "{r}/semantic-kitti.yaml"], "000000.label: holds the codes of ../velodyne/000000.bin; give that file"),
    (["classify", "{s}/velodyne/000000.bin", "--model", "{r}/m.slh", "--out", "{r}/x.las"], "LAS/LAZ output copies the points and header of a LAS/LAZ input"),
])
def test_bad_kitti_input_is_one_clear_line(kitti, capsys, argv, message):
    root, _, _ = kitti
    sequence = root / "sequences" / "00"
    np.zeros((10, 4), "<f4").tofile(sequence / "velodyne" / "000002.bin")  # no labels beside it
    assert main([a.format(s=sequence, r=root) for a in argv] + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
