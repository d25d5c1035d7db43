"""The stacklsh command, in process: help, parsing, info, errors, and the eval report's shape."""

import json

import pytest

from cli.main import build_parser, main
from stacklsh import save_model
from stacklsh.classes import ASPRS_CODE_OF_CLASS
from stacklsh.synthetic import street_scene


@pytest.mark.parametrize("command", ["demo", "eval", "train", "classify", "info", "replay"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: stacklsh " + command in capsys.readouterr().out


@pytest.mark.oakland
def test_eval_report_has_the_promised_shape(oakland_dir, tmp_path):
    from stacklsh.configs import BEST
    from trainer.evaluate import PAPER_ROWS, run_oakland, write_report

    rows = [r for r in PAPER_ROWS if r.method in ("majority", "linear-svm-global")]
    report = run_oakland(oakland_dir, rows, wider=False, progress=False)
    write_report(report, tmp_path / "r.json")
    loaded = json.loads((tmp_path / "r.json").read_text())
    assert loaded["dataset"] == "oakland3d" and loaded["classes"] == ["vegetation", "wire", "pole", "ground", "facade"]
    assert loaded["best"] == {"method": BEST.method, "bits": BEST.bits, "features": BEST.features, "hamming_radius": BEST.hamming_radius}
    assert "leave_one_out" not in loaded  # run_oakland adds them when asked (the command asks unless --no-loco)
    for row in loaded["rows"]:
        assert {"method", "bits", "overall_accuracy", "mean_recall", "per_class", "confusion", "fit_seconds",
                "predict_seconds", "features"} <= set(row)
        assert set(row["per_class"]["wire"]) >= {"precision", "recall", "f1", "iou"}
    assert loaded["rows"][0]["overall_accuracy"] == 0.7477


def test_every_command_and_flag_has_help():
    import argparse

    from cli.main import benchmark_parser, build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert set(helps) == set(sub.choices), "a subcommand without a help line"
    commands = {**sub.choices, "train oakland": benchmark_parser("train"), "eval oakland": benchmark_parser("eval")}
    helps.update({name: commands[name].description for name in ("train oakland", "eval oakland")})
    for name, command in commands.items():
        assert helps[name] and command.description, f"stacklsh {name} lacks a help line or a description"
        for action in command._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, f"stacklsh {name} {action.option_strings or action.dest} has no help"
        assert command.format_help()  # formats without error (%% escapes, defaults)


def test_the_parser_offers_every_named_feature_set():
    from stacklsh.featureset import FEATURE_SETS

    for name in FEATURE_SETS:  # the sets come from their numba-free configuration (test_train_eval_files: no JIT is loaded)
        assert build_parser().parse_args(["up", "--features", name]).features == name


def test_a_fleets_scale_is_auto_or_a_power_of_two_from_its_flag_or_the_environment(capsys):
    from cli.main import _scale_setting

    assert build_parser().parse_args(["up", "--scale", "auto"]).scale == "auto"
    assert build_parser().parse_args(["hasher", "--scale", "4"]).scale == 4.0
    for command in ("up", "hasher"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([command, "--scale", "3"])
        assert "expected auto or a power of two" in capsys.readouterr().err
    assert _scale_setting("8") == 8.0  # STACKLSH_SCALE, which the parser does not see
    with pytest.raises(ValueError, match="scale: expected auto or a power of two"):
        _scale_setting("0.5")


def test_the_online_replay_of_a_fresh_fleet_comes_from_its_flag_or_the_environment(monkeypatch):
    from cli.main import hasher_params
    from worker.settings import HasherSettings, from_args

    for argv in (["up", "--online-replay", "0.25"], ["hasher", "--online-replay", "0.25"], ["train", "f.las", "--online-replay", "0.25"]):
        assert build_parser().parse_args(argv).online_replay == 0.25
    assert hasher_params(from_args(HasherSettings, build_parser().parse_args(["hasher", "--online-replay", "0"])))["online_replay"] == 0.0
    assert hasher_params(from_args(HasherSettings, build_parser().parse_args(["hasher"])))["online_replay"] == 0.5  # FLEET's
    monkeypatch.setenv("STACKLSH_ONLINE_REPLAY", "1.5")
    assert hasher_params(from_args(HasherSettings, build_parser().parse_args(["hasher"])))["online_replay"] == 1.5
    monkeypatch.setenv("STACKLSH_ONLINE_REPLAY", "-1")
    with pytest.raises(Exception, match="online_replay"):
        from_args(HasherSettings, build_parser().parse_args(["hasher"]))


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


def test_a_router_on_a_port_in_use_is_one_line_and_exit_2():
    import socket
    import subprocess
    import sys
    from pathlib import Path

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        done = subprocess.run([sys.executable, "-m", "cli.main", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(f"stacklsh router: error: the router cannot listen on tcp/127.0.0.1:{port}: ")
    assert "Address already in use" in done.stderr and "Traceback" not in done.stderr
