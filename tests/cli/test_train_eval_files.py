"""stacklsh train FILE_OR_DIR ... and stacklsh eval --model M FILE ...: labelled files of your
own, in process, on small synthetic streets (the fit is kept small: --bits 2, compact features)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.bench_files import write_coded_las
from cli.main import main
from stacklsh.configs import model_for
from stacklsh.io import write_ply
from stacklsh.snapshot import load_model, save_model
from stacklsh.synthetic import street_scene

SMALL = ["--bits", "2", "--features", "compact", "--quiet"]

SEVEN = """classes:
  - {name: ground, reads: [2, 11]}
  - {name: low vegetation, reads: [3]}
  - {name: medium vegetation, reads: [4]}
  - {name: high vegetation, reads: [5]}
  - {name: building, reads: [6]}
  - {name: wire, reads: [13, 14], writes: 14}
  - {name: other, reads: [64]}
"""


@pytest.fixture(scope="module")
def las_files(tmp_path_factory, asprs_street):
    """Three streets as LAS with ASPRS codes of seven classes (and code 1 every tenth point);
    the third has a few points of code 7 (noise), which neither model reads."""
    folder = tmp_path_factory.mktemp("las")
    for seed, name in ((1, "a"), (2, "b"), (3, "c")):
        points, codes = asprs_street(2000, seed)
        if name == "c":
            codes[1:30:2] = 7
        write_coded_las(folder / f"{name}.las", points + [500_000.0, 4_200_000.0, 120.0], codes)
    (folder / "seven.yaml").write_text(SEVEN)
    return folder


@pytest.fixture(scope="module")
def seven_class_model(las_files):
    """The model of `stacklsh train a.las b.las --classes seven.yaml`, and what it printed."""
    out = las_files / "seven.slh"
    code = main(["train", str(las_files / "a.las"), str(las_files / "b.las"), "--classes", str(las_files / "seven.yaml"), "--out", str(out), *SMALL])
    assert code == 0
    return out


def test_train_on_two_las_files_with_a_class_table_and_eval_on_a_third(las_files, seven_class_model, capsys):
    model = load_model(seven_class_model)
    assert model.class_names() == ["ground", "low vegetation", "medium vegetation", "high vegetation", "building", "wire", "other"]
    assert model.bits == 2 and model.features == "compact" and model.points_learned_ == 2 * 1800
    report_path, plots = las_files / "report.json", las_files / "plots"
    code = main(["eval", "--model", str(seven_class_model), str(las_files / "c.las"), "--out", str(report_path), "--plots", str(plots), "--quiet"])
    assert code == 0
    out, err = capsys.readouterr()
    assert "c.las" in out and "pooled" in out and "report written to" in out
    assert "have codes the class table does not read, not scored: code 1 (unclassified) 200 points, code 7 (low point (noise)) 15 points" in err
    report = json.loads(report_path.read_text())
    assert report["classes"] == model.class_names() and report["class_table"]["classes"][5]["reads"] == [13, 14]
    (only,) = report["files"]
    assert only["file"] == "c.las" and only["points"] == 2000 and only["points_scored"] == 1785
    assert only["codes_not_scored"] == {"1": 200, "7": 15}
    pooled = report["pooled"]
    assert pooled["points_scored"] == 1785 and pooled["confusion"] == only["confusion"]
    assert pooled["overall_accuracy"] > 0.85, pooled
    assert set(pooled["per_class"]) == set(model.class_names())
    assert {"precision", "recall", "f1", "iou"} <= set(pooled["per_class"]["wire"])
    assert (plots / "confusion.png").is_file() and (plots / "topdown_c.las.png").is_file()  # the scored cloud from above
    assert f"plot written to {plots / 'topdown_c.las.png'}" in out


def test_train_with_the_table_of_the_codes_present(las_files, capsys):
    out = las_files / "codes.slh"
    assert main(["train", str(las_files / "a.las"), str(las_files / "b.las"), "--out", str(out), *SMALL]) == 0
    printed, err = capsys.readouterr()
    assert "code 1 (unclassified) 400 points" in err and "geometry only (not trained on)" in err
    model = load_model(out)
    assert model.class_names() == ["ground", "low vegetation", "medium vegetation", "high vegetation", "building",
                                   "wire - conductor (phase)", "code 64"]
    assert [c["reads"] for c in model.describe()["classes"]] == [[2], [3], [4], [5], [6], [14], [64]]
    assert f"model written to {out}" in printed and "fitted stacked-lsh-svm b=2 (compact features)" in printed
    rows = [line.split() for line in printed.splitlines() if line[:1].isdigit()]  # index name reads writes labelled learned
    assert [r[0] for r in rows] == [str(i) for i in range(7)] and rows[4][1:5] == ["building", "6", "6", rows[4][4]]
    assert all(r[-2] == r[-1] for r in rows)  # under --max-points: every labelled point learned
    assert sum(int(r[-1].replace(",", "")) for r in rows) == 3600
    # the folder of the files is the same input as the files (c.las too, so the model differs)
    assert main(["eval", "--model", str(out), str(las_files), "--out", str(las_files / "r.json"), "--quiet"]) == 0
    report = json.loads((las_files / "r.json").read_text())
    assert [f["file"] for f in report["files"]] == ["a.las", "b.las", "c.las"]
    assert report["pooled"]["overall_accuracy"] > 0.85


def test_train_measures_the_point_spacing_of_the_files_and_scales_unless_told(las_files, capsys):
    from stacklsh.featureset import scale_for_spacing
    from stacklsh.spacing import SpacingSample
    from trainer.files import read_codes

    sample = SpacingSample()
    for name in ("a.las", "b.las"):
        sample.add(read_codes(las_files / name)[0])
    out = las_files / "auto.slh"
    assert main(["train", str(las_files / "a.las"), str(las_files / "b.las"), "--out", str(out), *SMALL]) == 0
    model = load_model(out)
    assert model.point_spacing_ == pytest.approx(sample.spacing()) and model.scale_ == scale_for_spacing(sample.spacing())
    assert f"at scale {model.scale_:g} (point spacing {model.point_spacing_:.3f} m)" in capsys.readouterr().out
    assert main(["train", str(las_files / "a.las"), "--scale", "2", "--out", str(out), *SMALL]) == 0
    model = load_model(out)
    assert model.scale_ == 2.0 and not hasattr(model, "point_spacing_") and model.lattice_unit == 16.0
    assert "at scale 2 in" in capsys.readouterr().out


def test_train_on_ply_with_a_label_field_and_on_npy_pairs(tmp_path, asprs_street, capsys):
    for seed in (1, 2):
        points, codes = asprs_street(2000, seed)
        write_ply(tmp_path / f"s{seed}.ply", points, codes)  # a uchar `label` property
        np.save(tmp_path / f"n{seed}.npy", points)
        np.save(tmp_path / f"n{seed}.labels.npy", codes)
    assert main(["train", str(tmp_path / "s1.ply"), "--out", str(tmp_path / "ply.slh"), *SMALL]) == 0
    assert main(["eval", "--model", str(tmp_path / "ply.slh"), str(tmp_path / "s2.ply"), "--out", str(tmp_path / "ply.json"), "--quiet"]) == 0
    assert json.loads((tmp_path / "ply.json").read_text())["pooled"]["overall_accuracy"] > 0.8
    assert main(["train", str(tmp_path / "n1.npy"), "--out", str(tmp_path / "npy.slh"), *SMALL]) == 0
    assert main(["eval", "--model", str(tmp_path / "npy.slh"), str(tmp_path / "n2.npy"), "--out", str(tmp_path / "npy.json"), "--quiet"]) == 0
    ply, npy = (json.loads((tmp_path / f"{k}.json").read_text())["pooled"] for k in ("ply", "npy"))
    assert npy == {**ply, "predict_seconds": npy["predict_seconds"]}  # the same points and codes: the same model
    capsys.readouterr()


@pytest.mark.parametrize(("argv", "message"), [
    (["train", "{d}/none.las"], "none.las: no labelled point to train on: code 1 (unclassified) 500 points, and ASPRS 0 and 1 mean not labelled"),
    (["train", "{d}/a.las", "--classes", "{d}/water.yaml"], "a.las: no labelled point to train on: "),
    (["train", "{d}/notes.txt"], "notes.txt: unknown suffix '.txt'; a labelled cloud is .las, .laz, .ply, .pcd, .npy"),
    (["train", "{d}/a.las", "--classes", "{d}/bad.yaml"], "bad.yaml: class 'x': codes are integers 0..65535, got 70000"),
    (["train", "{d}/empty"], "empty: no labelled point-cloud file in this folder (it is empty)"),
    (["train", "{d}/a.npy"], "a.npy: no codes: expected a.labels.npy beside it"),
    (["train", "{d}/a.las", "oakland"], "oakland names the benchmark: `stacklsh train oakland` or `stacklsh eval oakland`, alone"),
    (["train", "{d}/a.las", "--bits", "40"], "bits must be in [0, 16], got 40"),
    (["train", "{d}/a.las", "--max-points", "0"], "--max-points must be at least 1"),
    (["eval", "{d}/a.las", "--model", "{d}/missing.slh"], "missing.slh"),
    (["eval", "{d}/none.las", "--model", "{d}/m.slh"], "none.las: no labelled point to score: code 1 (unclassified) 500 points; the class table reads codes"),
])
def test_bad_input_is_one_clear_line(tmp_path, asprs_street, capsys, argv, message):
    points, codes = asprs_street(500, 1)
    write_coded_las(tmp_path / "a.las", points, codes)
    write_coded_las(tmp_path / "none.las", points, np.ones(len(points), np.uint8))
    np.save(tmp_path / "a.npy", points)
    (tmp_path / "notes.txt").write_text("not a cloud")
    (tmp_path / "empty").mkdir()
    (tmp_path / "water.yaml").write_text("classes: [{name: water, reads: [9]}]")
    (tmp_path / "bad.yaml").write_text("classes: [{name: x, reads: [70000]}]")
    if "m.slh" in " ".join(argv):
        save_model(model_for("stacked-lsh-svm", 2, "paper", folds=2, local="knn").fit(*street_scene(1000, seed=1)), tmp_path / "m.slh")
    argv = [a.format(d=tmp_path) for a in argv]
    assert main([*argv, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "model.slh").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["train", "oakland", "{d}/a.las"], "stacklsh train oakland: error: unrecognized arguments: {d}/a.las"),
    (["train", "oakland", "--classes", "{d}/water.yaml"], "stacklsh train oakland: error: unrecognized arguments: --classes"),
    (["train", "{d}/a.las", "--data", "{d}"], "stacklsh train: error: unrecognized arguments: --data"),
    (["train", "{d}/a.las", "--scale", "3"], "argument --scale: expected auto or a power of two from 1 to 16, got '3'"),
    (["train", "oakland", "--scale", "x"], "argument --scale: expected auto or a power of two from 1 to 16, got 'x'"),
    (["eval", "{d}/a.las"], "stacklsh eval: error: the following arguments are required: --model"),
    (["eval", "oakland", "--model", "{d}/m.slh"], "stacklsh eval oakland: error: unrecognized arguments: --model"),
    (["eval", "{d}/a.npy", "--model", "{d}/m.slh", "--no-loco"], "stacklsh eval: error: unrecognized arguments: --no-loco"),
    (["eval", "{d}/a.npy", "--model", "{d}/m.slh", "--loco-max-points", "10"], "stacklsh eval: error: unrecognized arguments: --loco-max-points 10"),
])
def test_each_command_has_its_own_flags(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit:
        main([a.format(d=tmp_path) for a in argv])
    assert exit.value.code == 2
    err = capsys.readouterr().err
    assert message.format(d=tmp_path) in err
    # the usage beside the error is the command's, not the list of every command
    assert f"usage: stacklsh {' '.join(argv[:2]) if argv[1] == 'oakland' else argv[0]} " in err, err


def test_out_has_a_short_form():
    from cli.main import parse_args

    assert parse_args(["train", "a.las", "-o", "m.slh"]).out == "m.slh"
    assert parse_args(["classify", "a.las", "--model", "m.slh", "-o", "a.ply"]).out == "a.ply"
    assert parse_args(["eval", "a.las", "--model", "m.slh", "-o", "r.json"]).out == "r.json"
    assert parse_args(["train", "oakland", "-o", "m.slh"]).out == "m.slh"
    assert not hasattr(parse_args(["train", "a.las"]), "commands")  # the parsers stay out of the namespace


def test_train_and_eval_take_files_or_the_benchmark():
    from cli.main import cmd_eval_files, cmd_eval_oakland, cmd_train_files, cmd_train_oakland, parse_args
    from trainer.defaults import DEFAULT_MAX_POINTS

    args = parse_args(["train", "a.las", "b/"])
    assert args.func is cmd_train_files and args.inputs == ["a.las", "b/"] and args.max_points == DEFAULT_MAX_POINTS and args.classes is None
    args = parse_args(["train", "oakland", "--data", "d", "--bits", "4"])
    assert args.func is cmd_train_oakland and args.data == "d" and args.bits == 4 and not hasattr(args, "inputs")
    assert parse_args(["eval", "a.las", "--model", "m.slh"]).func is cmd_eval_files
    assert parse_args(["eval", "oakland", "--no-loco"]).func is cmd_eval_oakland


def test_the_command_line_is_parsed_without_the_kernels():
    # `stacklsh --help`, and every command before it runs, never imports numba (0.2 s)
    code = ("import sys\nfrom cli.main import benchmark_parser, build_parser\nbuild_parser(); benchmark_parser('train'); benchmark_parser('eval')\n"
            "print(sorted(m for m in ('numba', 'sklearn', 'zenoh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=Path(__file__).resolve().parents[2]).stdout
    assert out.strip() == "[]"


def test_training_on_files_never_imports_scikit_learn():
    # its import is some 2 s of a training run's start, and the core model fits and saves the same
    code = "import sys\nimport trainer.train\nprint('sklearn' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=Path(__file__).resolve().parents[2]).stdout
    assert out.strip() == "False"


@pytest.mark.oakland
def test_train_oakland_is_the_benchmark_as_before(oakland_dir, tmp_path, capsys):
    import re

    from stacklsh.classes import OAKLAND_CLASSES
    from stacklsh.snapshot import load_model
    from trainer.metrics import scores
    from trainer.oakland import load_test

    assert main(["train", "oakland", "--data", str(oakland_dir), "--out", str(tmp_path / "m.slh"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert " at scale 1 (point spacing " in out  # measured on part3_an: Oakland's own lengths
    accuracy, mean_f1 = (float(v) for v in re.search(r"test \(am\): overall accuracy ([\d.]+), mean F1 ([\d.]+)", out).groups())
    # the benchmark's floor (the best configuration on the paper's split), and the figures are
    # those of the model written
    assert accuracy >= 0.975 and mean_f1 >= 0.88, out
    test = load_test(oakland_dir)
    got = scores(test.labels, load_model(tmp_path / "m.slh").predict(test.points), OAKLAND_CLASSES)
    assert (round(got["overall_accuracy"], 4), round(got["mean_f1"], 4)) == (accuracy, mean_f1)
    assert "on 1 cloud (100,000 points, 36,397 labelled points learned)" in out


def _surveyed_las(path, points, codes):
    """A LAS file whose intensity and returns follow the class, as an airborne survey's: high
    vegetation (5) bright with several returns."""
    import laspy

    rng = np.random.default_rng(len(points))
    header = laspy.LasHeader(point_format=6, version="1.4")  # LAS 1.4: code 64 fits
    header.offsets, header.scales = np.floor(points.min(axis=0)), [0.001] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.classification = codes.astype(np.uint8)
    las.intensity = np.where(codes == 5, 40_000, 12_000) + rng.integers(0, 3_000, len(points))
    las.number_of_returns = np.where(codes == 5, 3, 1)
    las.return_number = np.where(codes == 5, rng.integers(1, 4, len(points)), 1)
    las.write(path)


def test_train_learns_the_attributes_every_file_carries_and_classify_needs_them(tmp_path, asprs_street, capsys):
    for seed in (1, 2):
        points, codes = asprs_street(2000, seed)
        _surveyed_las(tmp_path / f"s{seed}.las", points + [500_000.0, 4_200_000.0, 120.0], codes)
    write_ply(tmp_path / "plain.ply", *asprs_street(2000, 3))  # x y z and a label: no attribute
    assert main(["train", str(tmp_path / "s1.las"), "--out", str(tmp_path / "m.slh"), *SMALL]) == 0
    printed, err = capsys.readouterr()
    assert "per-point attributes learned from: intensity, returns, which every training file carries" in err
    assert "per-point attributes: intensity, returns" in printed
    model = load_model(tmp_path / "m.slh")
    assert model.attributes == ("intensity", "returns")
    assert main(["info", str(tmp_path / "m.slh")]) == 0
    assert "per-point attributes: intensity, returns (a cloud to label must carry them)" in capsys.readouterr().out
    assert main(["eval", "--model", str(tmp_path / "m.slh"), str(tmp_path / "s2.las"), "--out", str(tmp_path / "r.json"), "--quiet"]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["pooled"]["overall_accuracy"] > 0.85
    capsys.readouterr()
    # a file whose intensity its producer left at 0 is labelled, with a note that says so: read in chunks, and whole
    import laspy

    dull = laspy.read(tmp_path / "s2.las")
    dull.intensity = np.zeros(len(dull.points), np.uint16)
    dull.write(tmp_path / "dull.las")
    for source, out in (("s2.las", "o.las"), ("dull.las", "o.las"), ("dull.las", "o.ply")):
        assert main(["classify", str(tmp_path / source), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / out), "--quiet"]) == 0
        err = capsys.readouterr().err
        if source == "s2.las":
            assert "note" not in err, err
        else:
            assert "note: dull.las: the fields of intensity hold one value for every point" in err, err
    assert main(["eval", "--model", str(tmp_path / "m.slh"), str(tmp_path / "dull.las"), str(tmp_path / "s2.las"), "--out", str(tmp_path / "r.json"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "dull.las: the fields of intensity hold one value for every point" in err and "s2.las: the fields" not in err, err
    # a file without them: one clear line naming what is missing (refused before the progress bar starts)
    assert main(["classify", str(tmp_path / "plain.ply"), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / "o.npy")]) == 2
    err = capsys.readouterr().err
    assert "has no intensity, return_number, number_of_returns" in err and len(err.strip().splitlines()) == 1, err
    # with a file that carries none of them among the training files, none is learned; or choose
    assert main(["train", str(tmp_path / "s1.las"), str(tmp_path / "plain.ply"), "--out", str(tmp_path / "n.slh"), *SMALL]) == 0
    assert "per-point attributes learned from: none" in capsys.readouterr().err and load_model(tmp_path / "n.slh").attributes == ()
    assert main(["train", str(tmp_path / "s1.las"), "--attributes", "returns", "--out", str(tmp_path / "r.slh"), *SMALL]) == 0
    assert load_model(tmp_path / "r.slh").attributes == ("returns",)
    capsys.readouterr()
    assert main(["train", str(tmp_path / "plain.ply"), "--attributes", "intensity", "--out", str(tmp_path / "x.slh"), *SMALL]) == 2
    assert "plain.ply: --attributes asks for intensity, and this file does not carry intensity" in capsys.readouterr().err


def test_withheld_points_are_neither_learned_nor_scored_and_keep_their_classification(tmp_path, asprs_street, capsys):
    import laspy

    points, codes = asprs_street(2000, 5)
    path = tmp_path / "w.las"
    write_coded_las(path, points + [500_000.0, 4_200_000.0, 120.0], codes)
    las = laspy.read(path)
    withheld = np.zeros(len(points), bool)
    withheld[(codes == 6).nonzero()[0][::3]] = True  # some building points are flagged not to be processed
    withheld[(codes == 2).nonzero()[0][:5]] = True
    las.withheld = withheld.astype(np.uint8)
    las.write(path)
    labelled = int(((codes != 1) & ~withheld).sum())
    # whole, and in tiles (a file of more points than --tile-points is read in chunks)
    for tile_points, out in ((None, tmp_path / "m.slh"), ("600", tmp_path / "tiled.slh")):
        extra = [] if tile_points is None else ["--tile-points", tile_points]
        assert main(["train", str(path), "--out", str(out), *extra, *SMALL]) == 0
        err = capsys.readouterr().err
        assert f"withheld (flagged not to be processed) {int(withheld.sum())} points" in err, err
        assert load_model(out).points_learned_ == labelled
    assert main(["eval", "--model", str(tmp_path / "m.slh"), str(path), "--out", str(tmp_path / "r.json"), "--quiet"]) == 0
    assert "withheld (flagged not to be processed)" in capsys.readouterr().err
    report = json.loads((tmp_path / "r.json").read_text())
    (only,) = report["files"]
    assert report["pooled"]["withheld_points"] == int(withheld.sum())
    assert only["points_scored"] == labelled
    assert only["withheld_points"] == int(withheld.sum())  # counted apart, not as a code
    assert set(only["codes_not_scored"]) == {"1"}
    assert main(["classify", str(path), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / "out.las"), "--quiet"]) == 0
    got = laspy.read(tmp_path / "out.las")
    assert np.array_equal(np.asarray(got.withheld).astype(bool), withheld)
    assert np.array_equal(np.asarray(got.classification)[withheld], codes[withheld])  # as they were
    model = load_model(tmp_path / "m.slh")
    predicted = model.predict(las.xyz)
    assert np.array_equal(np.asarray(got.classification)[~withheld], model.classes_table().codes_of(predicted)[~withheld])
    assert f"({int(withheld.sum())} flagged withheld: their classification kept)" in capsys.readouterr().out
    # the labels out: 255 where withheld, from the file in tiles (.npy) or whole (.ply)
    assert main(["classify", str(path), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / "out.npy"), "--quiet"]) == 0
    assert "flagged withheld: label 255" in capsys.readouterr().out
    assert np.array_equal(np.load(tmp_path / "out.npy"), np.where(withheld, 255, predicted))
    assert main(["classify", str(path), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / "out.ply"), "--quiet"]) == 0
    from stacklsh.io import read_ply

    assert np.array_equal(read_ply(tmp_path / "out.ply").labels, np.where(withheld, 255, predicted))
    las.withheld = np.ones(len(points), np.uint8)  # every point: nothing to learn, said so
    las.write(tmp_path / "all.las")
    assert main(["train", str(tmp_path / "all.las"), "--out", str(tmp_path / "none.slh"), *SMALL]) == 2
    assert "all.las: no labelled point to train on: every point is flagged withheld (not to be processed)" in capsys.readouterr().err
