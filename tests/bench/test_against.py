"""Benchmarks against another revision: rounds in turns, the revision's checkout, its worker."""

import subprocess

import numpy as np
import pytest

from bench.against import ROOT, PredictWorker, in_turns, paired_rounds, revision_tree
from stacklsh import StackedLSHClassifier, save_model
from stacklsh.synthetic import street_scene


def test_rounds_alternate_which_tree_goes_first_and_pair_their_ratios():
    calls, slowdown = [], iter(1.0 + 0.05 * np.arange(100))

    def timed(name, share):
        def run():
            calls.append(name)
            # the machine slows down with every run; this tree takes 0.8 of the revision's time
            return share * next(slowdown)
        return run

    result = paired_rounds(timed("this", 0.8), timed("base", 1.0), rounds=4)
    assert calls == ["this", "base", "base", "this", "this", "base", "base", "this"]
    mine = 0.8 * np.array([1.0, 1.15, 1.2, 1.35])
    theirs = np.array([1.05, 1.1, 1.25, 1.3])
    assert result["runs"] == pytest.approx(mine, abs=1e-4) and result["revision_runs"] == pytest.approx(theirs, abs=1e-4)
    assert result["median"] == pytest.approx(np.median(mine), abs=1e-4)
    assert result["revision_median"] == pytest.approx(np.median(theirs), abs=1e-4)
    # the drift moves either tree's times by a third; the ratio of runs in turns stays near 0.8
    assert result["ratio_median"] == pytest.approx(np.median(mine / theirs), abs=1e-4)
    assert abs(result["ratio_median"] - 0.8) < 0.01
    assert result["rounds"] == 4
    with pytest.raises(ValueError, match="at least 1"):
        paired_rounds(timed("this", 1.0), timed("base", 1.0), rounds=0)
    assert list(in_turns(3)) == [("this", "revision"), ("revision", "this"), ("this", "revision")]


def _head_file(path: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), "show", f"HEAD:{path}"], capture_output=True, text=True, check=True).stdout


def _worktrees() -> str:
    return subprocess.run(["git", "-C", str(ROOT), "worktree", "list"], capture_output=True, text=True, check=True).stdout


def test_a_revision_is_checked_out_apart_and_removed_after():
    with revision_tree("HEAD") as (tree, commit):
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        assert commit == head
        assert tree != ROOT and (tree / "pyproject.toml").read_text() == _head_file("pyproject.toml")
        assert str(tree) in _worktrees()
    assert not tree.exists()
    assert str(tree) not in _worktrees()


def test_a_revision_that_is_no_commit_is_refused():
    with pytest.raises(ValueError, match="not a commit"):
        with revision_tree("no-such-revision-anywhere"):
            pass


def test_the_worker_labels_with_its_own_tree_and_times_the_clouds(tmp_path):
    save_model(StackedLSHClassifier(bits=2, folds=2, features="paper").fit(*street_scene(2000, seed=1)), tmp_path / "m.slh")
    np.save(tmp_path / "cloud.npy", street_scene(1500, seed=2)[0])
    with PredictWorker(ROOT, tmp_path / "m.slh", [tmp_path / "cloud.npy"]) as worker:
        assert worker.package == ROOT / "stacklsh"
        times = [worker() for _ in range(2)]
        assert all(0.0 < t < 30.0 for t in times)
    assert worker.process.returncode == 0
    # in a checkout of HEAD, started there: that checkout's package, not this tree's (no cloud
    # given, so none of its kernels, which would compile afresh there, run)
    with revision_tree("HEAD") as (tree, _), PredictWorker(tree, tmp_path / "m.slh", []) as worker:
        assert worker.package == tree / "stacklsh"


def test_a_worker_that_cannot_start_says_why(tmp_path):
    with pytest.raises(RuntimeError, match="(?s)exited before it was ready.*missing.slh: no such file"):
        PredictWorker(ROOT, tmp_path / "missing.slh", [])
