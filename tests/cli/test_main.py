"""The stacklsh command, in process: help, classify, errors, and the eval report's shape."""

import json

import numpy as np
import pytest

from cli.main import build_parser, main
from stacklsh import StackedLSHClassifier, save_model
from stacklsh.classes import ASPRS_CODE_OF_CLASS
from stacklsh.io import read_cloud, read_ply
from stacklsh.synthetic import street_scene


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A small model fitted on a synthetic street, saved; (model, path)."""
    model = StackedLSHClassifier(bits=3, folds=2, features="paper").fit(*street_scene(5000, seed=1))
    path = tmp_path_factory.mktemp("model") / "tiny.slh"
    save_model(model, path)
    return model, path


@pytest.mark.parametrize("command", ["demo", "eval", "train", "classify", "info", "replay"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: stacklsh " + command in capsys.readouterr().out


def test_classify_writes_one_label_per_point_in_order(tmp_path, capsys):
    points, labels = street_scene(15_000, seed=3)
    # C=0.001 and 2 folds: 7 s of fit where the defaults and 3 folds take 21 s
    model = StackedLSHClassifier(bits=4, folds=2, C=0.001).fit(points, labels)
    save_model(model, tmp_path / "m.slh")
    test_points, _ = street_scene(12_000, seed=4)
    np.save(tmp_path / "cloud.npy", test_points)
    code = main(["classify", "--model", str(tmp_path / "m.slh"), str(tmp_path / "cloud.npy"),
                 "--out", str(tmp_path / "labels.npy"), "--quiet"])
    assert code == 0
    out = np.load(tmp_path / "labels.npy")
    assert out.dtype == np.uint8 and out.shape == (12_000,)
    # in tiles with the model's halo: the labels of the whole cloud
    assert np.array_equal(out, model.predict(test_points))
    assert "12,000 points labelled" in capsys.readouterr().out


def test_classify_collects_rarely_and_gives_the_collector_back_as_it_was(monkeypatch, tmp_path, capsys):
    import gc

    import cli.main as cli

    seen = []

    def failing_run(args):
        seen.append(gc.get_threshold()[0])
        raise ValueError("a malformed cloud")

    before = gc.get_threshold()
    monkeypatch.setattr(cli, "_classify", failing_run)
    assert main(["classify", str(tmp_path / "c.npy"), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / "o.npy"), "--quiet"]) == 2
    assert seen == [cli.CLASSIFY_GC_THRESHOLD] and gc.get_threshold() == before
    assert "a malformed cloud" in capsys.readouterr().err


def test_classify_las_in_las_out(sample_las, tiny_model, tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    model, model_path = tiny_model
    out = tmp_path / "out.las"
    code = main(["classify", str(sample_las), "--model", str(model_path), "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    src, got = laspy.read(sample_las), laspy.read(out)
    assert len(got.points) == len(src.points) == 25408 and got.header.point_count == 25408
    for axis in "XYZ":  # the scaled integer coordinates, bit for bit
        np.testing.assert_array_equal(np.asarray(got[axis]), np.asarray(src[axis]), err_msg=axis)
    assert got.header.scales.tolist() == src.header.scales.tolist()
    assert got.header.offsets.tolist() == src.header.offsets.tolist()
    assert [type(v).__name__ for v in got.header.vlrs] == [type(v).__name__ for v in src.header.vlrs]
    codes = np.asarray(got.classification)
    assert set(np.unique(codes).tolist()) <= set(ASPRS_CODE_OF_CLASS)
    expected = model.predict(read_cloud(sample_las).points)
    np.testing.assert_array_equal(codes, np.array(ASPRS_CODE_OF_CLASS)[expected])
    np.testing.assert_array_equal(np.asarray(got.intensity), np.asarray(src.intensity))
    assert "25,408 points labelled" in capsys.readouterr().out


def test_classify_ply_out(tiny_model, tmp_path):
    model, model_path = tiny_model
    points = street_scene(3000, seed=5)[0] + [2445180.0, 604300.0, 1352.0]  # georeferenced
    np.save(tmp_path / "c.npy", points)
    assert main(["classify", str(tmp_path / "c.npy"), "--model", str(model_path), "--out", str(tmp_path / "o.ply"),
                 "--quiet"]) == 0
    cloud = read_ply(tmp_path / "o.ply")
    np.testing.assert_array_equal(cloud.points, points)  # the input float64 points, not the float32 ones
    np.testing.assert_array_equal(cloud.labels, model.predict(points))


def test_classify_moves_a_las_to_a_format_that_holds_its_codes_and_says_so(tiny_model, tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    model, model_path = tiny_model
    points = street_scene(4000, seed=6)[0] + [512000.0, 4400000.0, 100.0]
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [512000.0, 4400000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.write(tmp_path / "in.laz")
    labels = model.predict(read_cloud(tmp_path / "in.laz").points)
    assert (labels == 2).any()  # a pole: code 64, which format 1 cannot hold
    assert main(["classify", str(tmp_path / "in.laz"), "--model", str(model_path), "--out", str(tmp_path / "o.laz"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "point format 1 keeps classes in 5 bits" in err and "point format 6" in err
    got = laspy.read(tmp_path / "o.laz")
    assert got.header.point_format.id == 6 and np.array_equal(np.asarray(got.classification), np.array(ASPRS_CODE_OF_CLASS)[labels])
    assert main(["classify", str(tmp_path / "in.laz"), "--model", str(model_path), "--out", str(tmp_path / "o8.las"), "--point-format", "8", "--quiet"]) == 0
    assert laspy.read(tmp_path / "o8.las").header.point_format.id == 8
    assert main(["classify", str(tmp_path / "in.laz"), "--model", str(model_path), "--out", str(tmp_path / "o0.las"), "--point-format", "0", "--quiet"]) == 2
    assert "point format 0 keeps the classification in 5 bits" in capsys.readouterr().err
    assert not (tmp_path / "o0.las").exists()


def test_a_corrupt_laz_is_one_clear_error(tiny_model, tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    _, model_path = tiny_model
    header = laspy.LasHeader(point_format=3, version="1.2")
    las = laspy.LasData(header)
    las.x, las.y, las.z = street_scene(60_000, seed=7)[0].T
    las.write(tmp_path / "in.laz")
    data = (tmp_path / "in.laz").read_bytes()
    (tmp_path / "cut.laz").write_bytes(data[: len(data) // 2])
    assert main(["classify", str(tmp_path / "cut.laz"), "--model", str(model_path), "--out", str(tmp_path / "o.laz"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "cut.laz: cannot decompress the LAZ points" in err and "Traceback" not in err
    assert not (tmp_path / "o.laz").exists()


@pytest.mark.parametrize(("out", "message"), [
    ("o.las", "LAS/LAZ output copies the points and header of a LAS/LAZ input, and c.npy is not one"),
    ("o.laz", "LAS/LAZ output"),
    ("o.txt", "the suffix must be .npy"),
])
def test_classify_refuses_an_output_it_cannot_write(tmp_path, capsys, out, message):
    np.save(tmp_path / "c.npy", np.zeros((10, 3)))
    # the model is never loaded: the bad --out is refused before any work
    code = main(["classify", str(tmp_path / "c.npy"), "--model", str(tmp_path / "none.slh"),
                 "--out", str(tmp_path / out), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "none.slh" not in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npy"]


def test_a_malformed_input_is_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.pcd"
    bad.write_text("VERSION .7\nFIELDS x y z\n")
    points, labels = street_scene(5_000, seed=3)
    save_model(StackedLSHClassifier(bits=2, folds=2).fit(points, labels), tmp_path / "m.slh")
    code = main(["classify", "--model", str(tmp_path / "m.slh"), str(bad), "--out", str(tmp_path / "o.npy"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.pcd" in err and "Traceback" not in err


def test_a_missing_model_is_one_clear_error(tmp_path, capsys):
    np.save(tmp_path / "c.npy", np.zeros((10, 3)))
    assert main(["classify", "--model", str(tmp_path / "none.slh"), str(tmp_path / "c.npy"), "--quiet"]) == 2
    assert "none.slh" in capsys.readouterr().err


@pytest.mark.oakland
def test_eval_report_has_the_promised_shape(oakland_dir, tmp_path):
    from stacklsh.configs import BEST
    from trainer.evaluate import PAPER_ROWS, run_oakland, write_report

    rows = [r for r in PAPER_ROWS if r.method in ("majority", "linear-svm-global")]
    report = run_oakland(oakland_dir, rows, wider=False, progress=False)
    write_report(report, tmp_path / "r.json")
    loaded = json.loads((tmp_path / "r.json").read_text())
    assert loaded["dataset"] == "oakland3d" and loaded["classes"] == ["vegetation", "wire", "pole", "ground", "facade"]
    assert loaded["best"] == {"method": BEST.method, "bits": BEST.bits, "features": BEST.features}
    assert "leave_one_out" not in loaded  # run_oakland adds them when asked (the command asks unless --no-loco)
    for row in loaded["rows"]:
        assert {"method", "bits", "overall_accuracy", "mean_recall", "per_class", "confusion", "fit_seconds",
                "predict_seconds", "features"} <= set(row)
        assert set(row["per_class"]["wire"]) >= {"precision", "recall", "f1", "iou"}
    assert loaded["rows"][0]["overall_accuracy"] == 0.7477


def test_every_command_and_flag_has_help():
    import argparse

    from cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert set(helps) == set(sub.choices), "a subcommand without a help line"
    for name, command in sub.choices.items():
        assert helps[name] and command.description, f"stacklsh {name} lacks a help line or a description"
        for action in command._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, f"stacklsh {name} {action.option_strings or action.dest} has no help"
        assert command.format_help()  # formats without error (%% escapes, defaults)


def test_the_parser_offers_every_named_feature_set_and_imports_no_numba():
    import subprocess
    import sys

    assert build_parser().parse_args(["up", "--features", "compact"]).features == "compact"
    # the sets come from their numba-free configuration: building the parser loads no JIT (a fresh process)
    script = "import sys; from cli.main import build_parser; build_parser(); print('numba' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "False", "building the parser imported numba"


def test_info_shows_the_classes_and_codes_of_a_model(tmp_path, capsys):
    from stacklsh.configs import model_for

    model = model_for("stacked-lsh-svm", 2, "paper", folds=2).fit(*street_scene(3000, seed=4))
    save_model(model, tmp_path / "m.slh")
    assert main(["info", str(tmp_path / "m.slh")]) == 0
    text = capsys.readouterr().out
    assert "paper (revision 2, 256 per point)" in text and "3,000 labelled points" in text
    assert f"reach: {model.reach:.1f} m" in text and "lattice unit 8 m" in text
    assert any(line.split()[:2] == ["2", "pole"] and "reads 64  writes 64" in line for line in text.splitlines())
    assert main(["info", str(tmp_path / "m.slh"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [c["writes"] for c in doc["classes"]] == list(ASPRS_CODE_OF_CLASS) and doc["ignore"] == [0, 1]
    assert doc["reach_m"] == model.reach and doc["lattice_unit_m"] == 8.0
    assert main(["info", str(tmp_path / "missing.slh")]) == 2
    assert "missing.slh" in capsys.readouterr().err


def test_a_bad_class_table_stops_the_fleet_before_it_starts(tmp_path, capsys):
    (tmp_path / "bad.yaml").write_text("classes: [{name: a, reads: [2]}, {name: b, reads: [2]}]")
    assert main(["up", "--classes", str(tmp_path / "bad.yaml"), "--state-dir", str(tmp_path / "state")]) == 2
    assert "bad.yaml: code 2 is read by both 'a' and 'b'" in capsys.readouterr().err


def test_the_command_freezes_its_heap_as_it_ends_so_that_exit_does_not_walk_it(tiny_model, monkeypatch, capsys):
    import gc

    from cli.main import command

    monkeypatch.setattr("sys.argv", ["stacklsh", "info", str(tiny_model[1])])
    gc.unfreeze()
    try:
        assert command() == 0
        assert gc.get_freeze_count() > 0
        monkeypatch.setattr("sys.argv", ["stacklsh", "info", "missing.slh"])
        gc.unfreeze()
        assert command() == 2  # a failed command ends the same way
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()  # this test process goes on collecting
    assert "classes" in capsys.readouterr().out
