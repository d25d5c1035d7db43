"""Training speed: ``stacklsh train FILES --classes F`` on SemanticKITTI scans, as a user runs it.

    python -m bench.bench_training [--kitti DIR] [--sets protocol,kitti2,2m] [--out training.json]
                                   [--against REV] [--rounds N]

The two scans of the SemanticKITTI sample (``--kitti``, default
``$STACKLSH_DATA/semantickitti-sample``; a scan's ``.bin`` and ``.label`` read with numpy, its
raw ids mapped to the benchmark's 19 classes by the yaml's ``learning_map``, 0 not labelled)
are written as binary PLY files (a class's code is its index 1..19, 0 for none) with a class
table of the 19 classes, then trained on by the command, each run a fresh process (start,
imports, reading, the fit, the model written). The sets of ``--sets``:

- ``protocol``: scan 000000, its points ahead of the car (x > 0) labelled, the others
  geometry; scored on scan 000001's points behind the car (x < 0): overall accuracy and mean
  IoU over the classes present there (each tree's model labels by this tree's
  ``stacklsh classify``: a model saved before loads and labels here).
- ``kitti2``: both scans, every labelled point (about 240k).
- ``2m``: both scans, each also turned about the sensor's vertical axis by 45, 90, ... 315
  degrees (16 files, about 2M labelled points: copies whose voxels fall elsewhere, so each
  has features of its own), the command's default ``--max-points``.

For each: the command's wall seconds, its peak resident memory and the labelled points it
learned a second (wall time, reading included). For ``kitti2`` also where the time goes
inside the fit, step by step (``fit_clouds``' ``on_step``: features, local learners, context,
final classifier), in this process. ``--against REV`` runs each set's command by a checkout of
``REV`` too, in turns with this tree for ``--rounds`` rounds (:mod:`bench.against`): medians
and the median of the rounds' ratios. The code before the batch solver of
:mod:`stacklsh.batchsvm` took about ten minutes on ``kitti2``, and far longer on ``2m``:
choose the sets of an ``--against`` run accordingly. The targets of issue 38 are checked:
``kitti2`` in 60 s or less, ``2m`` in 180 s or less and at 100k labelled points/s or more.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from bench.against import ROOT, paired_rounds, revision_tree
from bench.bench_inference import _TIMED_RUN, compile_tree
from stacklsh.classes import UNLABELLED

SETS = ("protocol", "kitti2", "2m")

#: the 2M set's turns of each scan about the vertical axis (degrees)
TURNS = tuple(range(0, 360, 45))


def kitti_root(path=None) -> Path:
    """The SemanticKITTI sample folder: ``path``, else ``$STACKLSH_DATA/semantickitti-sample``,
    else the one in ../shared/data beside the checkout."""
    if path:
        return Path(path)
    data = os.environ.get("STACKLSH_DATA")
    return Path(data) / "semantickitti-sample" if data else ROOT.parent / "shared" / "data" / "semantickitti-sample"


def read_scans(root: Path) -> tuple[list[str], list[tuple[np.ndarray, np.ndarray]]]:
    """The benchmark's 19 class names and each scan of sequence 00 as (float64 points,
    class codes 1..19, 0 where the benchmark scores nothing)."""
    doc = yaml.safe_load((root / "semantic-kitti.yaml").read_text())
    learning_map = doc["learning_map"]
    names = [doc["labels"][doc["learning_map_inv"][i]] for i in range(1, 20)]
    lookup = np.zeros(max(learning_map) + 1, np.uint8)
    for raw, cls in learning_map.items():
        lookup[raw] = cls
    scans = []
    for bin_path in sorted((root / "sequences" / "00" / "velodyne").glob("*.bin")):
        points = np.fromfile(bin_path, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        raw = np.fromfile(bin_path.parent.parent / "labels" / f"{bin_path.stem}.label", np.uint32) & 0xFFFF
        scans.append((points, lookup[raw]))
    if len(scans) < 2:
        raise ValueError(f"{root}: expected two labelled scans in sequences/00, found {len(scans)}")
    return names, scans


def class_table(names) -> dict:
    """The 19 classes, class i reading and writing code i + 1; code 0 not labelled."""
    return {"classes": [{"name": name, "reads": [i + 1]} for i, name in enumerate(names)], "ignore": [0]}


def turned(points: np.ndarray, degrees: float) -> np.ndarray:
    """``points`` turned about the z axis through the sensor (the origin)."""
    a = np.radians(degrees)
    out = points.copy()
    out[:, 0] = points[:, 0] * np.cos(a) - points[:, 1] * np.sin(a)
    out[:, 1] = points[:, 0] * np.sin(a) + points[:, 1] * np.cos(a)
    return out


def write_sets(work: Path, scans, sets) -> dict[str, dict]:
    """The PLY files of each set in ``work``: ``{set: {"files": [...], "labelled": n}}``, for
    ``protocol`` the scored scan and its truth too, and ``"warm"``, a small file to train on
    first, untimed."""
    from stacklsh.io import write_ply

    out = {}
    (work / "sets").mkdir(exist_ok=True)

    def write(name, points, codes):
        path = work / "sets" / f"{name}.ply"
        write_ply(path, points, codes)
        return path

    (points0, codes0), (points1, codes1) = scans[:2]
    out["warm"] = {"files": [write("warm", points0[:20_000], codes0[:20_000])]}  # a small fit that compiles or loads the kernels
    if "protocol" in sets:
        ahead = np.where(points0[:, 0] > 0, codes0, 0).astype(np.uint8)
        behind = np.where(points1[:, 0] < 0, codes1, 0).astype(np.uint8)
        out["protocol"] = {"files": [write("scan0-ahead", points0, ahead)], "labelled": int((ahead > 0).sum()),
                           "scored": write("scan1", points1, np.zeros(len(points1), np.uint8)), "truth": behind}
    if "kitti2" in sets:
        out["kitti2"] = {"files": [write(f"scan{i}", p, c) for i, (p, c) in enumerate(scans[:2])],
                         "labelled": int(sum((c > 0).sum() for _, c in scans[:2]))}
    if "2m" in sets:
        files = [write(f"scan{i}-turned{deg}", turned(p, deg), c) for deg in TURNS for i, (p, c) in enumerate(scans[:2])]
        out["2m"] = {"files": files, "labelled": int(len(TURNS) * sum((c > 0).sum() for _, c in scans[:2]))}
    return out


def timed_train(files, classes: Path, model: Path, tree: Path = ROOT) -> tuple[float, float]:
    """One ``stacklsh train FILES --classes F --out MODEL`` by ``tree``'s code, a fresh
    process: its wall seconds and peak resident memory (MiB)."""
    argv = [sys.executable, "-m", "cli.main", "train", *map(str, files), "--classes", str(classes), "--out", str(model), "--quiet"]
    done = subprocess.run([sys.executable, "-c", _TIMED_RUN, *argv], cwd=tree, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"`stacklsh train` in {tree} failed: {done.stderr.strip()[-800:]}")
    seconds, peak_kib = json.loads(done.stdout.strip().splitlines()[-1])
    return seconds, peak_kib / 1024


def protocol_scores(model: Path, scored: Path, truth: np.ndarray, names, work: Path) -> dict:
    """The model's labels of the scored scan (by this tree's ``stacklsh classify``): overall
    accuracy and mean IoU over the classes present in ``truth`` (codes, 0 not scored)."""
    from trainer.metrics import scores

    labels_path = work / f"{model.stem}-labels.npy"
    argv = [sys.executable, "-m", "cli.main", "classify", str(scored), "--model", str(model), "--out", str(labels_path), "--quiet"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"`stacklsh classify` failed: {done.stderr.strip()[-800:]}")
    predicted = np.load(labels_path)
    y = np.where(truth > 0, truth.astype(np.int64) - 1, UNLABELLED)
    result = scores(y, predicted, names)
    present = [name for name in names if result["per_class"][name]["support"] > 0]
    return {"overall_accuracy": result["overall_accuracy"], "mean_iou_present": round(float(np.mean([result["per_class"][n]["iou"] for n in present])), 4),
            "classes_present": present, "points_scored": result["points_scored"]}


def fit_steps(scans, table: dict) -> dict:
    """Seconds of each step of a fit of the two scans in this process (``on_step``), the
    whole fit's, and its labelled points."""
    from stacklsh.classes import ClassTable
    from trainer.train import best_estimator

    model = best_estimator(ClassTable.from_doc(table))
    clouds = [(p, np.where(c > 0, c.astype(np.int64) - 1, UNLABELLED)) for p, c in scans[:2]]
    seconds: dict[str, float] = {}
    last = [None, time.perf_counter()]

    def on_step(step, index):
        now = time.perf_counter()
        if last[0] is not None:
            seconds[last[0]] = seconds.get(last[0], 0.0) + now - last[1]
        last[:] = [step, now]

    t0 = time.perf_counter()
    model.fit_clouds(clouds, on_step=on_step)
    end = time.perf_counter()
    seconds[last[0]] = seconds.get(last[0], 0.0) + end - last[1]
    return {"steps_seconds": {k: round(v, 2) for k, v in seconds.items()}, "fit_seconds": round(end - t0, 2), "points_learned": int(model.points_learned_)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_training", description=__doc__.split("\n\n")[0])
    parser.add_argument("--kitti", help="the semantickitti-sample folder (default: $STACKLSH_DATA/semantickitti-sample)")
    parser.add_argument("--sets", default=",".join(SETS), help=f"comma-separated, of {', '.join(SETS)} (default: %(default)s)")
    parser.add_argument("--out", default="training.json", help="JSON figures (default: %(default)s)")
    parser.add_argument("--against", metavar="REV", help="also train each set by a checkout of this git revision, in turns with this tree (see bench.against)")
    parser.add_argument("--rounds", type=int, default=1, help="rounds of --against, each tree once a round (default: %(default)s: a fit of the code before is minutes)")
    parser.add_argument("--no-steps", action="store_true", help="skip the in-process step timings of kitti2")
    args = parser.parse_args(argv)
    sets = [s for s in args.sets.split(",") if s]
    unknown = set(sets) - set(SETS)
    if unknown or not sets:
        parser.error(f"--sets: expected some of {', '.join(SETS)}, got {args.sets!r}")
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")

    names, scans = read_scans(kitti_root(args.kitti))
    table = class_table(names)
    report = {"machine": {"cpus": os.cpu_count()}, "sets": {}}
    with tempfile.TemporaryDirectory(prefix="stacklsh-bench-training-") as tmp:
        work = Path(tmp)
        classes = work / "classes.yaml"
        classes.write_text(yaml.safe_dump(table))
        written = write_sets(work, scans, sets)
        compile_tree()
        timed_train(written["warm"]["files"], classes, work / "warm.slh")  # kernels compiled or loaded once, untimed
        for name in sets:
            s = written[name]
            model = work / f"{name}.slh"
            seconds, peak = timed_train(s["files"], classes, model)
            entry = {"files": len(s["files"]), "labelled_points": s["labelled"], "seconds": round(seconds, 2), "peak_memory_mib": round(peak, 1),
                     "labelled_points_per_second": round(s["labelled"] / seconds)}
            if name == "protocol":
                entry["scores"] = protocol_scores(model, s["scored"], s["truth"], names, work)
            report["sets"][name] = entry
            print(f"{name}: {len(s['files'])} files, {s['labelled']:,} labelled points: {seconds:.1f} s, "
                  f"{entry['labelled_points_per_second']:,} labelled points/s, peak memory {peak:.0f} MiB", flush=True)
            if "scores" in entry:
                print(f"  scan 000001 behind the car: overall accuracy {entry['scores']['overall_accuracy']:.4f}, mean IoU {entry['scores']['mean_iou_present']:.4f}")
        if "kitti2" in sets and not args.no_steps:
            report["kitti2_steps"] = fit_steps(scans, table)
            print(f"kitti2 in this process, {report['kitti2_steps']['points_learned']:,} points learned: fit {report['kitti2_steps']['fit_seconds']:.1f} s, "
                  + ", ".join(f"{k} {v:.1f} s" for k, v in report["kitti2_steps"]["steps_seconds"].items()))
        if args.against:
            with revision_tree(args.against) as (tree, commit):
                print(f"against {commit[:12]}: its kernels load from numba's cache, or compile in its fresh checkout first (minutes)", flush=True)
                compile_tree(tree)
                timed_train(written["warm"]["files"], classes, work / "warm-revision.slh", tree)
                against = {"revision": commit, "sets": {}}
                for name in sets:
                    s = written[name]
                    runs = {}
                    paired = paired_rounds(lambda s=s, name=name: _record(runs, "this", timed_train(s["files"], classes, work / f"{name}.slh")),
                                           lambda s=s, name=name: _record(runs, "revision", timed_train(s["files"], classes, work / f"{name}-revision.slh", tree)),
                                           args.rounds)
                    paired["peak_memory_mib"] = {k: max(v) for k, v in runs.items()}
                    if name == "protocol":
                        paired["revision_scores"] = protocol_scores(work / f"{name}-revision.slh", s["scored"], s["truth"], names, work)
                    against["sets"][name] = paired
                    print(f"  {name}: {paired['median']:.1f} s against {paired['revision_median']:.1f} s, ratio {paired['ratio_median']:.3f}; "
                          f"peak memory {paired['peak_memory_mib']['this']:.0f} MiB against {paired['peak_memory_mib']['revision']:.0f} MiB", flush=True)
                    if "revision_scores" in paired:
                        rs = paired["revision_scores"]
                        print(f"    the revision's model: overall accuracy {rs['overall_accuracy']:.4f}, mean IoU {rs['mean_iou_present']:.4f}")
                report["against"] = against
    report["targets"] = {}
    if "kitti2" in report["sets"]:
        report["targets"]["kitti2_s<=60"] = report["sets"]["kitti2"]["seconds"] <= 60
    if "2m" in report["sets"]:
        report["targets"]["2m_s<=180"] = report["sets"]["2m"]["seconds"] <= 180
        # a rate of the set large enough to be one: the smaller ones' seconds are mostly the start of a process
        report["targets"]["2m_>=100k_labelled_points/s"] = report["sets"]["2m"]["labelled_points_per_second"] >= 100_000
    print(f"targets: {report['targets']}")
    with open(args.out, "w") as fh:
        json.dump(report, fh, indent=2)
    print(f"figures written to {args.out}")
    return 0


def _record(runs: dict, who: str, run: tuple[float, float]) -> float:
    """Keep a timed run's peak memory under ``who``; its seconds."""
    runs.setdefault(who, []).append(run[1])
    return run[0]


if __name__ == "__main__":
    raise SystemExit(main())
