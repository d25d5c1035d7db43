"""Oakland as files: the benchmark's training and test clouds written as LAS with ASPRS codes,
trained on with ``stacklsh train FILE.las`` and scored with ``stacklsh eval --model M am.las``,
beside ``stacklsh train oakland``: the two must agree (overall accuracy within 0.002).

    python -m bench.bench_files --data DIR --out bench_files.json [--work /tmp/stacklsh-files]

The clouds are the whole raw parts (an: 100,000 points, am: 99,976), coordinates as read
(float64, written at 1 mm); a point of the protocol's labelled subset gets the code its class
writes in :data:`~stacklsh.classes.OAKLAND_TABLE` (vegetation 5, wire 14, pole 64, ground 2,
facade 6), every other point 1 (ASPRS "unclassified", which a table made from the codes
present reads as not labelled). The three commands run as subprocesses of this Python, as a
user would run them; the LAS files, models and reports go to ``--work`` (default: a folder
under /tmp).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.rigs import run_stacklsh
from stacklsh.classes import OAKLAND_TABLE, UNLABELLED
from stacklsh.io import atomic_writer

#: LAS 1.4 point format that holds codes above 31 (64, pole)
POINT_FORMAT = 6


def write_coded_las(path, points, codes, *, scale: float = 0.001) -> None:
    """A LAS 1.4 file (point format 6) of ``points`` (float64 N x 3, absolute) with the
    classification ``codes`` (N integers 0..255); the offset is the whole metres below the
    points' minimum, the scale ``scale`` on every axis. Written atomically."""
    import laspy

    points = np.asarray(points, np.float64)
    codes = np.asarray(codes)
    if points.ndim != 2 or points.shape[1] != 3 or codes.shape != (len(points),):
        raise ValueError(f"points must be (N, 3) and codes (N,), got {points.shape} and {codes.shape}")
    if codes.size and (codes.min() < 0 or codes.max() > 255):
        raise ValueError("codes must lie in 0..255")
    header = laspy.LasHeader(point_format=POINT_FORMAT, version="1.4")
    header.offsets = np.floor(points.min(axis=0))
    header.scales = np.full(3, scale)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.classification = codes.astype(np.uint8)
    with atomic_writer(path) as out:
        las.write(out)


def _run(command: list[str], log) -> tuple[str, float]:
    """Run a stacklsh command as a user would (:func:`bench.rigs.run_stacklsh`); its stdout and wall seconds."""
    stdout, seconds, _ = run_stacklsh(command, log)
    return stdout, seconds


def run(data_dir, work: Path) -> dict:
    """Write the LAS files, run the three commands, compare: the figures as a dict."""
    from trainer import oakland
    from trainer.oakland_files import read_oakland_raw

    work.mkdir(parents=True, exist_ok=True)
    root = oakland.resolve_data_dir(data_dir)
    written = {}
    for part, load in (("an", oakland.load_train), ("am", oakland.load_test)):
        raw = read_oakland_raw(root / "raw_xyz_label_conf" / f"oakland_part3_{part}.xyz_label_conf")
        cloud = load(root)  # the protocol's labels, in the raw file's point order
        codes = OAKLAND_TABLE.codes_of(cloud.labels)  # 255 (not in the subset) writes 1, unclassified
        path = work / f"oakland_part3_{part}.las"
        write_coded_las(path, raw.points, codes)
        written[part] = {"file": str(path), "points": len(raw.points), "labelled": int((cloud.labels != UNLABELLED).sum()),
                         "codes": {str(c): int(n) for c, n in zip(*np.unique(codes, return_counts=True), strict=True)}}
        print(f"wrote {path} ({len(raw.points):,} points, {written[part]['labelled']:,} labelled)", flush=True)
    log = []
    out, oakland_seconds = _run(["train", "oakland", "--data", str(root), "--out", str(work / "oakland.slh"), "--quiet"], log)
    found = re.search(r"test \(am\): overall accuracy ([0-9.]+), mean F1 ([0-9.]+)", out)
    if found is None:
        raise RuntimeError("`stacklsh train oakland` printed no test accuracy")
    benchmark = {"overall_accuracy": float(found[1]), "mean_f1": float(found[2]), "seconds": round(oakland_seconds, 1)}
    _, las_seconds = _run(["train", written["an"]["file"], "--out", str(work / "las.slh"), "--quiet"], log)
    report_path = work / "am_report.json"
    _run(["eval", "--model", str(work / "las.slh"), written["am"]["file"], "--out", str(report_path), "--quiet"], log)
    report = json.loads(report_path.read_text())
    pooled = report["pooled"]
    agreement = _agreement(work / "oakland.slh", work / "las.slh", Path(written["am"]["file"]))
    difference = pooled["overall_accuracy"] - benchmark["overall_accuracy"]
    return {
        "what": "stacklsh train oakland vs the LAS round trip: train FILE.las (an), eval --model M am.las",
        "files": written,
        "train_oakland": benchmark,
        "las_round_trip": {"overall_accuracy": pooled["overall_accuracy"], "mean_f1": pooled["mean_f1"], "points_scored": pooled["points_scored"],
                           "classes": report["classes"], "train_seconds": round(las_seconds, 1)},
        "accuracy_difference": round(difference, 4),
        "within_0.002": abs(difference) <= 0.002,
        "label_agreement_on_am": agreement,
        "commands": log,
    }


def _agreement(benchmark_model: Path, las_model: Path, am_las: Path) -> dict:
    """How often the two models give a point of am the same class (compared by the code each
    class writes: their tables order the classes differently)."""
    from stacklsh.io import read_las
    from stacklsh.snapshot import load_model

    points = read_las(am_las).points
    a, b = load_model(benchmark_model), load_model(las_model)
    codes_a = a.classes_table().codes_of(a.predict(points))
    codes_b = b.classes_table().codes_of(b.predict(points))
    return {"points": len(points), "same_code": round(float((codes_a == codes_b).mean()), 4)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_files", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    parser.add_argument("--out", default="bench_files.json", help="the JSON of the figures (default: %(default)s)")
    parser.add_argument("--work", help="where the LAS files, models and reports go (default: a new folder under /tmp)")
    args = parser.parse_args(argv)
    from trainer.oakland import default_data_dir

    data = Path(args.data) if args.data else default_data_dir()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="stacklsh-files-", dir="/tmp"))
    result = run(data, work)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"train oakland: overall accuracy {result['train_oakland']['overall_accuracy']:.4f}; "
          f"LAS round trip: {result['las_round_trip']['overall_accuracy']:.4f} "
          f"({result['accuracy_difference']:+.4f}, {'within' if result['within_0.002'] else 'NOT within'} 0.002); "
          f"same label on {result['label_agreement_on_am']['same_code']:.2%} of am's points")
    print(f"figures written to {args.out}")
    return 0 if result["within_0.002"] else 1


if __name__ == "__main__":
    sys.exit(main())
