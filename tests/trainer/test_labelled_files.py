"""Labelled files of your own (trainer.files): which files, the codes of their points, the class
table, and train/eval over them (trainer.train, trainer.evaluate)."""

import json

import numpy as np
import pytest

from bench.bench_files import write_coded_las
from stacklsh.classes import OAKLAND_TABLE, UNLABELLED, ClassTable
from stacklsh.io import write_ply
from trainer.files import (
    LabelledFiles,
    check_read,
    expand_inputs,
    label_codes,
    read_codes,
    training_table,
    unread_note,
)


def _pcd(path, points, codes):
    lines = ["VERSION .7", "FIELDS x y z label", "SIZE 8 8 8 4", "TYPE F F F U", "COUNT 1 1 1 1",
             f"WIDTH {len(points)}", "HEIGHT 1", f"POINTS {len(points)}", "DATA ascii"]
    lines += [f"{x!r} {y!r} {z!r} {c}" for (x, y, z), c in zip(points.tolist(), codes.tolist(), strict=True)]
    path.write_text("\n".join(lines) + "\n")


def test_every_format_gives_points_and_codes(tmp_path, asprs_street):
    points, codes = asprs_street(500, 1)
    points = points + [2_445_180.25, 604_300.5, 1352.0]  # georeferenced: read as float64, absolute
    write_coded_las(tmp_path / "a.las", points, codes)
    write_ply(tmp_path / "a.ply", points, codes)  # a uchar `label` property
    _pcd(tmp_path / "a.pcd", points, codes)
    np.save(tmp_path / "a.npy", points)
    np.save(tmp_path / "a.labels.npy", codes.astype(np.int32))
    for name in ("a.las", "a.ply", "a.pcd", "a.npy"):
        got_points, got_codes, _ = read_codes(tmp_path / name)
        assert got_points.dtype == np.float64
        np.testing.assert_allclose(got_points, points, atol=5e-4 if name == "a.las" else 0, err_msg=name)
        np.testing.assert_array_equal(got_codes, codes, err_msg=name)
    # Oakland raw: the protocol's mapping, coded as Oakland's table writes
    (tmp_path / "o.xyz_label_conf").write_text("# x y z label_id confidence\n1 2 3 1203 2\n4 5 6 1300 2\n7 8 9 1501 2\n")
    np.testing.assert_array_equal(read_codes(tmp_path / "o.xyz_label_conf")[1], [2, 5, 1])


def test_an_npy_clouds_rows_without_a_return_and_their_codes_are_left_out(tmp_path, asprs_street):
    points, codes = asprs_street(300, 1)
    organised = np.full((400, 3), np.nan)
    organised[100:] = points  # an organised scan's first 100 pixels without a return
    np.save(tmp_path / "a.npy", organised)
    np.save(tmp_path / "a.labels.npy", np.concatenate([np.full(100, 99), codes]).astype(np.int32))  # whatever the codes there
    got_points, got_codes, _ = read_codes(tmp_path / "a.npy")
    np.testing.assert_array_equal(got_points, points)
    np.testing.assert_array_equal(got_codes, codes)


def test_bad_files_say_what_is_wrong(tmp_path, asprs_street):
    points, codes = asprs_street(200, 1)
    np.save(tmp_path / "a.npy", points)
    with pytest.raises(ValueError, match=r"a\.npy: no codes: expected a\.labels\.npy beside it"):
        read_codes(tmp_path / "a.npy")
    np.save(tmp_path / "a.labels.npy", codes[:-1])
    with pytest.raises(ValueError, match=r"a\.labels\.npy: must hold one code per row of a\.npy \(200,\)"):
        read_codes(tmp_path / "a.npy")
    np.save(tmp_path / "a.labels.npy", codes + 70_000)
    with pytest.raises(ValueError, match=r"a\.labels\.npy: codes must be codes 0\.\.65535"):
        read_codes(tmp_path / "a.npy")
    (tmp_path / "b.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n")
    with pytest.raises(ValueError, match=r"b\.ply: no label property in its vertices \(one of label, classification, class\)"):
        read_codes(tmp_path / "b.ply")


def test_inputs_folders_and_their_errors(tmp_path, capsys):
    folder = tmp_path / "scans"
    (folder / "deeper").mkdir(parents=True)
    for name in ("b.las", "a.PLY", "c.npy", "c.labels.npy", "notes.txt", ".hidden.las", "deeper/d.las"):
        (folder / name).write_bytes(b"")
    (tmp_path / "x.las").write_bytes(b"")
    paths, notes = expand_inputs([str(folder), str(tmp_path / "x.las"), str(folder / "b.las")])
    assert [p.name for p in paths] == ["a.PLY", "b.las", "c.npy", "x.las"]  # sorted, not recursive, once each
    assert notes == [f"{folder}: 1 file(s) of other kinds skipped (notes.txt)"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: no labelled point-cloud file in this folder \(it is empty\)"):
        expand_inputs([str(tmp_path / "empty")])
    with pytest.raises(ValueError, match=r"notes\.txt: unknown suffix '\.txt'; a labelled cloud is \.las, \.laz"):
        expand_inputs([str(folder / "notes.txt")])
    with pytest.raises(ValueError, match=r"c\.labels\.npy: holds the codes of c\.npy; give that file"):
        expand_inputs([str(folder / "c.labels.npy")])
    with pytest.raises(FileNotFoundError, match="nowhere.las: no such file or folder"):
        expand_inputs([str(tmp_path / "nowhere.las")])


def test_the_class_table_of_a_training_run(tmp_path, asprs_street):
    points, codes = asprs_street(600, 1)
    codes[:5] = 7  # low point (noise)
    write_coded_las(tmp_path / "a.las", points, codes)
    write_coded_las(tmp_path / "none.las", points, np.ones(len(points), np.uint8))
    files = LabelledFiles([tmp_path / "a.las"])
    scans = files.scan()
    table = training_table(scans)  # the codes present, ASPRS 0 and 1 not labelled
    assert table.names == ("ground", "low vegetation", "medium vegetation", "high vegetation", "building",
                           "low point (noise)", "wire - conductor (phase)", "code 64")
    assert table.ignore == (0, 1)
    (tmp_path / "six.yaml").write_text("classes:\n" + "".join(f"  - {{name: c{c}, reads: [{c}]}}\n" for c in (2, 3, 4, 5, 6, 14)))
    six = training_table(scans, tmp_path / "six.yaml")
    assert len(six) == 6
    note = unread_note(scans, six, "geometry only")
    assert note.startswith(f"{int(np.isin(codes, [1, 7, 64]).sum()):,} points in 1 file(s) have codes the class table does not read")
    assert "code 1 (unclassified)" in note and "code 7 (low point (noise)) 5 points" in note and "code 64 (user definable)" in note
    labels = label_codes(six, codes)
    assert (labels[np.isin(codes, [1, 7, 64])] == UNLABELLED).all() and (labels[codes == 14] == 5).all()
    # a file without a labelled point, a class file with a code no table can read
    with pytest.raises(ValueError, match=r"none\.las: no labelled point to train on: code 1 \(unclassified\) 600 points, and ASPRS 0 and 1 mean not labelled"):
        training_table(LabelledFiles([tmp_path / "a.las", tmp_path / "none.las"]).scan())
    with pytest.raises(ValueError, match=r"a\.las: no labelled point to train on: .*; the class table reads codes \[9\]"):
        training_table(scans, _yaml(tmp_path / "water.yaml", "classes: [{name: water, reads: [9]}]"))
    with pytest.raises(ValueError, match=r"bad\.yaml: class 'x': codes are integers 0\.\.65535, got 70000"):
        training_table(scans, _yaml(tmp_path / "bad.yaml", "classes: [{name: x, reads: [70000]}]"))
    with pytest.raises(ValueError, match=r"a\.las: no labelled point to score"):
        check_read(scans, ClassTable.from_doc({"classes": [{"name": "water", "reads": [9]}]}), "score")
    # Oakland raw files alone: Oakland's table
    (tmp_path / "o.xyz_label_conf").write_text("1 2 3 1203 2\n4 5 6 1300 2\n")
    assert training_table(LabelledFiles([tmp_path / "o.xyz_label_conf"]).scan()) == OAKLAND_TABLE


def _yaml(path, text):
    path.write_text(text)
    return path


def test_train_and_eval_files_through_the_trainer(tmp_path, asprs_street):
    from stacklsh.snapshot import load_model
    from trainer.evaluate import evaluate_files, write_plots
    from trainer.train import train_files

    unclassified = {}
    for seed, name in ((1, "a"), (2, "b")):
        points, codes = asprs_street(2000, seed)
        codes[:20] = 7
        write_coded_las(tmp_path / f"{name}.las", points, codes)
        unclassified[name] = int((codes == 1).sum())
    summary = train_files([tmp_path / "a.las"], tmp_path / "m.slh", features="compact", bits=2, max_points=1000, progress=False)
    assert summary["points_learned"] == sum(c["learned"] for c in summary["classes"]) <= 1000
    assert all(c["learned"] > 0 for c in summary["classes"]) and len(summary["classes"]) == 8
    model = load_model(tmp_path / "m.slh")
    assert model.class_names()[5] == "low point (noise)" and model.bits == 2
    assert model.online_replay == 0.5  # what a fleet started from it replays, by default
    train_files([tmp_path / "a.las"], tmp_path / "m0.slh", features="compact", bits=2, max_points=1000, progress=False, online_replay=0.0)
    assert load_model(tmp_path / "m0.slh").online_replay == 0.0
    clouds = []
    report = evaluate_files(tmp_path / "m.slh", [tmp_path / "b.las", tmp_path / "a.las"], progress=False, scored_clouds=clouds)
    assert [f["file"] for f in report["files"]] == ["b.las", "a.las"]
    assert report["pooled"]["points_scored"] == sum(f["points_scored"] for f in report["files"]) == 4000 - sum(unclassified.values())
    assert report["files"][0]["codes_not_scored"] == {"1": unclassified["b"]}  # code 7 is a class of this model
    pooled = np.array(report["pooled"]["confusion"])
    np.testing.assert_array_equal(pooled, np.add(*(np.array(f["confusion"]) for f in report["files"])))
    assert report["pooled"]["overall_accuracy"] > 0.8
    assert {"precision", "recall", "f1", "iou", "support"} <= set(report["pooled"]["per_class"]["building"])
    json.dumps(report)  # plain data
    assert [p.name for p in write_plots(report, tmp_path / "plots")] == ["confusion.png", "confusion_b.las.png", "confusion_a.las.png"]
    # with the scored clouds, a top-down picture of each: truth beside prediction, errors marked
    assert [c.name for c in clouds] == ["b.las", "a.las"] and len(clouds[0].points) == 2000
    for cloud, f in zip(clouds, report["files"]):
        assert int(((cloud.truth != UNLABELLED) & (cloud.truth != cloud.predicted)).sum()) == f["points_scored"] - int(np.trace(f["confusion"]))
    paths = write_plots(report, tmp_path / "plots", clouds)
    assert [p.name for p in paths][-2:] == ["topdown_b.las.png", "topdown_a.las.png"]
    assert_topdown_picture(paths[-2], model.class_names(), errors=True)


def assert_topdown_picture(path, classes, *, errors: bool):
    """The picture's left half (truth) and right half (prediction) draw class colours; the
    error colour is on the right only (and there, only if there are errors)."""
    from PIL import Image

    from stacklsh.display import class_colours, rgb_bytes
    from trainer.evaluate import ERROR_COLOUR

    image = np.asarray(Image.open(path).convert("RGB")).astype(int)
    body = image[: int(image.shape[0] * 0.88)]  # above the legend, which shows every colour
    halves = body[:, : body.shape[1] // 2], body[:, body.shape[1] // 2:]

    def count(half, colour):
        return int((np.abs(half - rgb_bytes([colour])[0].astype(int)).max(axis=2) <= 10).sum())

    for half in halves:
        assert sum(count(half, c) > 0 for c in class_colours(classes)) >= 3
    assert count(halves[0], ERROR_COLOUR) == 0 and (count(halves[1], ERROR_COLOUR) > 0) == errors


@pytest.mark.parametrize("stacked", [False, True])
def test_fit_model_shows_every_step_of_an_auto_fit(stacked):
    import io

    from tqdm import tqdm

    from stacklsh.model import StackedLSHClassifier
    from stacklsh.synthetic import street_scene
    from trainer.train import Steps, fit_model, fit_step_count

    points, labels = street_scene(4_000, seed=5)
    model = StackedLSHClassifier(bits="auto", hamming_radius=1, local="majority", folds=2, stacked=stacked)
    total = fit_step_count(model, 1)
    assert total == fit_step_count(StackedLSHClassifier(bits=4, stacked=stacked), 1) + 1  # the choice is a step
    with tqdm(total=total, file=io.StringIO()) as bar:
        steps = Steps(bar)
        fit_model(model, [(points, labels)], ["scene"], steps)
        steps.finish()
        assert bar.n == total
    assert model.bits_ in range(2, 13)


def test_a_large_las_trains_tile_by_tile_each_labelled_point_once(tmp_path, asprs_street):
    from trainer.train import train_files

    points, codes = asprs_street(12_000, 1)
    write_coded_las(tmp_path / "big.las", points + [512_000.0, 4_400_000.0, 0.0], codes, scale=0.01)
    options = {"features": "compact", "bits": 2, "progress": False}
    tiled = train_files([tmp_path / "big.las"], tmp_path / "tiled.slh", tile_points=2_000, **options)
    whole = train_files([tmp_path / "big.las"], tmp_path / "whole.slh", **options)
    assert tiled["files"] == whole["files"] == ["big.las"]
    labelled = int(np.isin(codes, [c for c in np.unique(codes) if c > 1]).sum())
    assert tiled["points_learned"] == whole["points_learned"] == labelled
    assert [c["learned"] for c in tiled["classes"]] == [c["learned"] for c in whole["classes"]]
    from stacklsh.snapshot import load_model

    test_points, test_codes = asprs_street(12_000, 2)
    a, b = load_model(tmp_path / "tiled.slh"), load_model(tmp_path / "whole.slh")
    truth = a.classes_table().labels_of(np.where(test_codes > 1, test_codes, 1))
    scored = truth != 255
    acc_tiled = (a.predict(test_points)[scored] == truth[scored]).mean()
    acc_whole = (b.predict(test_points)[scored] == truth[scored]).mean()
    assert acc_tiled > acc_whole - 0.03, (acc_tiled, acc_whole)


def test_the_summary_table_columns_fit_their_longest_entry():
    from trainer.train import format_summary

    classes = [
        {"index": 0, "name": "car", "reads": [10, 252], "writes": 10, "labelled": 8_621, "learned": 8_621},
        {"index": 1, "name": "other-vehicle", "reads": [13, 16, 20, 256, 257, 259], "writes": 20, "labelled": 0, "learned": 0},
        {"index": 2, "name": "vegetation of a name longer than the column", "reads": [70], "writes": 70, "labelled": 54_239, "learned": 54_239},
    ]
    summary = {"files": ["a.bin"], "method": "stacked-lsh-svm", "bits": 8, "features": "compact", "scale": 1.0, "fit_seconds": 1.0,
               "points": 100, "points_learned": 62_860, "model": "m.slh", "bytes": 1e6, "attributes": [], "classes": classes}
    table = [line for line in format_summary(summary).splitlines() if line.startswith(("class", "0", "1", "2"))]
    assert len(table) == 4
    # each column starts where its header does, on every row
    header = table[0]
    for column, values in (("reads", ["10 252", "13 16 20 256 257 259", "70"]), ("writes", ["10", "20", "70"])):
        end = header.index(column) + len(column)
        for line, value in zip(table[1:], values, strict=True):
            if column == "reads":
                assert line[header.index("reads"):].startswith(value)
            else:
                assert line[:end].endswith(value)
    assert len({len(line) for line in table}) == 1
