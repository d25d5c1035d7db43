"""The training benchmark's inputs: KITTI scans read, mapped, turned and written as the sets."""

import numpy as np
import pytest
import yaml

from bench.bench_training import SETS, TURNS, class_table, main, read_scans, turned, write_sets
from stacklsh.io import read_cloud

LABELS = {0: "unlabeled", 10: "car", 40: "road", 50: "building"}
#: raw id -> class of the benchmark; 19 classes, three of them named here
LEARNING_MAP = {0: 0, 10: 1, 40: 9, 50: 13, 52: 0}


def sample(root, n=400, seed=0):
    """A folder shaped like the SemanticKITTI sample: two scans, their labels, the yaml."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    inverse = {i: 0 for i in range(20)} | {1: 10, 9: 40, 13: 50}
    labels = dict(LABELS) | {raw: f"raw {raw}" for raw in range(1, 20) if raw not in LABELS}
    (root / "semantic-kitti.yaml").write_text(yaml.safe_dump({"labels": labels, "learning_map": LEARNING_MAP, "learning_map_inv": inverse}))
    for sub in ("velodyne", "labels"):
        (root / "sequences" / "00" / sub).mkdir(parents=True)
    raws = []
    for i in range(2):
        scan = rng.uniform(-20, 20, (n, 4)).astype(np.float32)
        raw = rng.choice(list(LEARNING_MAP), n).astype(np.uint32)
        scan.tofile(root / "sequences" / "00" / "velodyne" / f"{i:06d}.bin")
        (raw | (np.uint32(7) << np.uint32(16))).tofile(root / "sequences" / "00" / "labels" / f"{i:06d}.label")  # an instance id above
        raws.append((scan, raw))
    return raws


def test_scans_are_read_with_the_benchmarks_classes(tmp_path):
    raws = sample(tmp_path)
    names, scans = read_scans(tmp_path)
    assert len(names) == 19 and names[0] == "car" and names[8] == "road" and names[12] == "building"
    for (scan, raw), (points, codes) in zip(raws, scans, strict=True):
        np.testing.assert_array_equal(points, scan[:, :3].astype(np.float64))
        np.testing.assert_array_equal(codes, np.vectorize(LEARNING_MAP.get)(raw))  # the instance ids masked off
    table = class_table(names)
    assert table["ignore"] == [0] and table["classes"][8] == {"name": "road", "reads": [9]}


def test_a_turn_keeps_range_and_height():
    points = np.random.default_rng(1).normal(size=(50, 3))
    for degrees in TURNS:
        out = turned(points, degrees)
        np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), np.hypot(points[:, 0], points[:, 1]))
        np.testing.assert_array_equal(out[:, 2], points[:, 2])
    np.testing.assert_allclose(turned(points, 90)[:, :2], np.column_stack([-points[:, 1], points[:, 0]]), atol=1e-12)


def test_the_sets_label_what_the_protocol_says(tmp_path):
    sample(tmp_path / "kitti")
    _, scans = read_scans(tmp_path / "kitti")
    sets = write_sets(tmp_path, scans, SETS)
    (p0, c0), (p1, c1) = scans
    ahead = read_cloud(sets["protocol"]["files"][0])
    assert (ahead.labels[p0[:, 0] <= 0] == 0).all() and np.array_equal(ahead.labels[p0[:, 0] > 0], c0[p0[:, 0] > 0])
    assert sets["protocol"]["labelled"] == int(((c0 > 0) & (p0[:, 0] > 0)).sum())
    np.testing.assert_array_equal(sets["protocol"]["truth"], np.where(p1[:, 0] < 0, c1, 0))
    assert len(sets["kitti2"]["files"]) == 2 and sets["kitti2"]["labelled"] == int((c0 > 0).sum() + (c1 > 0).sum())
    assert len(sets["2m"]["files"]) == 2 * len(TURNS) and sets["2m"]["labelled"] == len(TURNS) * sets["kitti2"]["labelled"]


def test_unknown_sets_and_rounds_are_refused(capsys):
    with pytest.raises(SystemExit):
        main(["--sets", "kitti3"])
    assert "--sets" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--rounds", "0"])
