"""The stacklsh command, in process: help, classify, errors, and the eval report's shape."""

import json

import numpy as np
import pytest

from cli.main import build_parser, main
from stacklsh import StackedLSHClassifier, save_model
from stacklsh.synthetic import street_scene


@pytest.mark.parametrize("command", ["demo", "eval", "train", "classify"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: stacklsh " + command in capsys.readouterr().out


def test_classify_writes_one_label_per_point_in_order(tmp_path, capsys):
    points, labels = street_scene(15_000, seed=3)
    model = StackedLSHClassifier(bits=4, folds=3).fit(points, labels)
    save_model(model, tmp_path / "m.slh")
    test_points, _ = street_scene(12_000, seed=4)
    np.save(tmp_path / "cloud.npy", test_points)
    code = main(["classify", "--model", str(tmp_path / "m.slh"), str(tmp_path / "cloud.npy"),
                 "--out", str(tmp_path / "labels.npy"), "--quiet"])
    assert code == 0
    out = np.load(tmp_path / "labels.npy")
    assert out.dtype == np.uint8 and out.shape == (12_000,)
    assert np.array_equal(out, model.predict(test_points))
    assert "12,000 points labelled" in capsys.readouterr().out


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
    from trainer.evaluate import PAPER_ROWS, run_oakland, write_report

    rows = [r for r in PAPER_ROWS if r.method in ("majority", "linear-svm-global")]
    report = run_oakland(oakland_dir, rows, wider=False, progress=False)
    write_report(report, tmp_path / "r.json")
    loaded = json.loads((tmp_path / "r.json").read_text())
    assert loaded["dataset"] == "oakland3d" and loaded["classes"] == ["vegetation", "wire", "pole", "ground", "facade"]
    for row in loaded["rows"]:
        assert {"method", "bits", "overall_accuracy", "mean_recall", "per_class", "confusion", "fit_seconds",
                "predict_seconds", "features"} <= set(row)
        assert set(row["per_class"]["wire"]) >= {"precision", "recall", "f1", "iou"}
    assert loaded["rows"][0]["overall_accuracy"] == 0.7477
