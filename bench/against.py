"""Benchmarks side by side with another revision of this repository, in one run.

This machine's speed drifts by more than the changes worth measuring, within minutes: a
figure of today against one of yesterday, or against one taken ten minutes ago, ranks
nothing. So a benchmark given ``--against REV`` runs the same work on a checkout of ``REV``
(a temporary git worktree) and on this tree in turns, round after round, which of the two
goes first alternating, and reports each one's median and the median of the rounds' ratios
(this tree's time over the revision's: below 1 is faster now).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np

#: this repository's root: the tree a benchmark measures
ROOT = Path(__file__).resolve().parents[1]


def _git(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *argv], capture_output=True, text=True, check=False)


@contextmanager
def revision_tree(revision: str) -> Iterator[tuple[Path, str]]:
    """A checkout of ``revision`` (anything ``git rev-parse`` reads: a hash, ``HEAD~1``, a
    branch) in a temporary git worktree, and the commit's hash; the worktree is removed after.
    A ValueError names a revision that is not a commit of this repository."""
    found = _git("rev-parse", "--verify", "--quiet", f"{revision}^{{commit}}")
    if found.returncode != 0:
        raise ValueError(f"--against {revision}: not a commit of this repository")
    commit = found.stdout.strip()
    work = Path(tempfile.mkdtemp(prefix="stacklsh-against-"))
    tree = work / "tree"
    try:
        added = _git("worktree", "add", "--detach", "--quiet", str(tree), commit)
        if added.returncode != 0:
            raise RuntimeError(f"git worktree add of {commit[:12]} failed: {added.stderr.strip()}")
        yield tree, commit
    finally:
        _git("worktree", "remove", "--force", str(tree))
        shutil.rmtree(work, ignore_errors=True)
        _git("worktree", "prune")


def in_turns(rounds: int) -> Iterator[tuple[str, str]]:
    """The order of each round's two runs, ``"this"`` (this tree) and ``"revision"``: this
    tree first in even rounds, the revision first in odd ones, so that neither always runs
    on the machine the other has just warmed (or slowed)."""
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    for r in range(rounds):
        yield ("this", "revision") if r % 2 == 0 else ("revision", "this")


def paired_figures(mine, theirs, digits: int = 4) -> dict:
    """The medians of this tree's and the revision's figures, one a round, and the median of
    the rounds' ratios this / revision. Runs in turns share the machine's drift, so the ratio
    of a round is worth more than either figure."""
    mine, theirs = np.asarray(mine, dtype=float), np.asarray(theirs, dtype=float)
    return {
        "rounds": len(mine),
        "median": round(float(np.median(mine)), digits),
        "revision_median": round(float(np.median(theirs)), digits),
        "ratio_median": round(float(np.median(mine / theirs)), 4),
        "runs": [round(float(t), digits) for t in mine],
        "revision_runs": [round(float(t), digits) for t in theirs],
    }


def paired_rounds(this: Callable[[], float], base: Callable[[], float], rounds: int) -> dict:
    """``rounds`` rounds of two timed runs (each callable returns its seconds) :func:`in_turns`,
    and their :func:`paired_figures`."""
    runs = {"this": (this, []), "revision": (base, [])}
    for order in in_turns(rounds):
        for name in order:
            run, seconds = runs[name]
            seconds.append(run())
    return paired_figures(runs["this"][1], runs["revision"][1])


#: a worker in one tree (its working directory): loads the model (argv[1]) and the clouds
#: (.npy, argv[2:]), labels them all once to load its kernels, says "ready" and where its
#: stacklsh is, then labels them all one after another for each line read, printing the
#: seconds it took. Only the model snapshot's loader and ``predict``: what every revision has
_PREDICT_WORKER = """
import json, os, sys, time
import numpy as np
import stacklsh
from stacklsh.snapshot import load_model
model = load_model(sys.argv[1])
clouds = [np.load(p) for p in sys.argv[2:]]
for c in clouds:
    model.predict(c)
print("ready", os.path.dirname(os.path.abspath(stacklsh.__file__)), flush=True)
for _ in sys.stdin:
    t0 = time.perf_counter()
    for c in clouds:
        model.predict(c)
    print(json.dumps(time.perf_counter() - t0), flush=True)
"""


class PredictWorker:
    """A process in ``tree`` that labels the same clouds with the same model on request, so two
    trees' inference is timed in the same conditions: each in its own warm process."""

    def __init__(self, tree: Path, model_path, cloud_paths):
        self.tree = Path(tree)
        self._stderr = tempfile.TemporaryFile("w+")  # a file, not a pipe: nothing it writes can block it
        # started in the tree, whose packages then come first on its path
        self.process = subprocess.Popen(
            [sys.executable, "-c", _PREDICT_WORKER, str(model_path), *map(str, cloud_paths)],
            cwd=self.tree, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
        )
        try:
            #: the stacklsh package the worker labels with: the tree's own
            self.package = Path(self._expect("ready").split(" ", 1)[1])
        except BaseException:
            self.close()
            raise

    def _expect(self, what: str) -> str:
        line = self.process.stdout.readline()
        if not line:
            self.process.wait()
            self._stderr.seek(0)
            raise RuntimeError(f"the labelling worker in {self.tree} exited before it was {what}: {self._stderr.read().strip()[-800:]}")
        return line.strip()

    def __call__(self) -> float:
        self.process.stdin.write("go\n")
        self.process.stdin.flush()
        return float(json.loads(self._expect("done")))

    def close(self) -> None:
        with suppress(BrokenPipeError):  # a worker that died has no stdin to flush to
            self.process.stdin.close()  # its loop ends, and so does it
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.process.stdout.close()
        self._stderr.close()

    def __enter__(self) -> PredictWorker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
