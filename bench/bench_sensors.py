"""Other sensors than Oakland's, trained and scored as a user would: a car's spinning scanner
(SemanticKITTI) and airborne LiDAR (IGN LiDAR HD), each with ``stacklsh train FILE --classes F``
and ``stacklsh eval --model M FILE`` run as subprocesses of this Python.

    python -m bench.bench_sensors --data ../shared/data --out bench_sensors.json [--work DIR] [--only NAME ...]

The protocols (``--only`` runs some of them):

- ``kitti``: trained on scan 000000 of ``semantickitti-sample`` with only the points ahead of the
  car (x > 0) labelled, the others kept as geometry (raw label 0, which the benchmark's
  ``semantic-kitti.yaml`` does not score), and scored on scan 000001's points behind the car
  (x < 0), its points ahead as geometry: the scored street is not the trained one. Classes and
  scoring as the benchmark's: ``learning_map``'s 19 classes, mean IoU over the classes present.
- ``airborne``: ``ign-lidarhd-sample/st_barth_west.laz``, trained on its north half (y above the
  middle of its y extent) with the south half's classification set to 1 (geometry), scored on
  the south half, the north half as geometry (classification 1); ground 2, vegetation 5,
  building 6, codes 1 and 7 (noise) not labels (:data:`AIRBORNE_CLASSES`).
- ``transfer``: trained on all of st_barth_west, scored on the ground and building points of
  ``870000_6618000.subset.50mx100m.laz`` (a tile from elsewhere, its code 1 not scored).
- the same splits the other way round, so that a change is not judged on one split of two
  scans and a tile: ``kitti-back`` (scan 000001 behind the car -> scan 000000 ahead of it),
  ``kitti-swap`` (scan 000000 behind -> scan 000001 ahead), ``airborne-back`` (the south half
  -> the north half).

For each: the wall seconds of ``stacklsh train`` (reading included) and the fit seconds it
prints, the peak resident memory of the training process, and the scores of ``stacklsh eval``
(overall accuracy, mean IoU, mean F1, per-class IoU; and the mean IoU over the classes of the
scored truth alone, ``mean_iou_truth_classes``, which leaves out a class only predicted). The files written, the models and the
reports go to ``--work`` (default: a new folder under /tmp).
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
from trainer.metrics import mean_iou_truth_classes

#: the class table of the airborne protocols: the ASPRS codes the IGN tiles label
AIRBORNE_CLASSES = {
    "classes": [{"name": "ground", "reads": [2]}, {"name": "vegetation", "reads": [5]}, {"name": "building", "reads": [6]}],
    "ignore": [0, 1, 7],
}

KITTI = "semantickitti-sample"
IGN = "ign-lidarhd-sample"
PROTOCOLS = ("kitti", "airborne", "transfer", "kitti-back", "kitti-swap", "airborne-back")


def kitti_scan_file(work: Path, data: Path, frame: str, keep) -> Path:
    """Scan ``frame`` of sequence 00 written under ``work`` in the benchmark's layout, its labels
    0 (unlabeled) where ``keep(points)`` is false; the path of its ``.bin``."""
    source = data / KITTI / "sequences" / "00"
    raw = np.fromfile(source / "velodyne" / f"{frame}.bin", dtype="<f4")
    labels = np.fromfile(source / "labels" / f"{frame}.label", dtype="<u4")
    labels[~keep(raw.reshape(-1, 4)[:, :3])] = 0
    scan = work / "sequences" / "00" / "velodyne" / f"{frame}.bin"
    scan.parent.mkdir(parents=True, exist_ok=True)
    (work / "sequences" / "00" / "labels").mkdir(exist_ok=True)
    raw.tofile(scan)
    labels.tofile(work / "sequences" / "00" / "labels" / f"{frame}.label")
    return scan


def _half_tile(source: Path, out: Path, keep) -> Path:
    """``source`` (LAS/LAZ) written to ``out`` with the classification of the points where
    ``keep(y, middle)`` is false set to 1 (unclassified: geometry, not labels)."""
    import laspy

    las = laspy.read(source)
    y = np.asarray(las.y, np.float64)
    middle = (y.min() + y.max()) / 2.0
    codes = np.asarray(las.classification).copy()
    codes[~keep(y, middle)] = 1
    las.classification = codes
    las.write(out)
    return out


def _figures(work: Path, name: str, train: list[str], classes: Path, scored: list[str], log: list) -> dict:
    """Train on ``train`` with the table ``classes``, score on ``scored``: the protocol's figures."""
    model, report_path = work / f"{name}.slh", work / f"{name}_report.json"
    out, seconds, peak = run_stacklsh(["train", *train, "--classes", str(classes), "--out", str(model), "--quiet"], log)
    fitted = re.search(r"in ([0-9.]+) s on", out)
    run_stacklsh(["eval", "--model", str(model), *scored, "--out", str(report_path), "--quiet"], log)
    report = json.loads(report_path.read_text())
    pooled = report["pooled"]
    confusion = np.array(pooled["confusion"])
    present = [c for c, truth, predicted in zip(report["classes"], confusion.sum(axis=1), confusion.sum(axis=0)) if truth or predicted]
    return {
        "trained_on": train, "scored": scored,
        "train_seconds": round(seconds, 1), "fit_seconds": float(fitted[1]) if fitted else None,
        "train_peak_rss_mib": round(peak / 2**20, 1),
        "overall_accuracy": pooled["overall_accuracy"], "mean_iou": pooled["mean_iou"], "mean_f1": pooled["mean_f1"],
        "iou_classes": pooled["iou_classes"], "points_scored": pooled["points_scored"],
        # the mean over the classes of the scored truth alone, as the figures of today were taken
        "mean_iou_truth_classes": mean_iou_truth_classes(pooled),
        "per_class_iou": {c: pooled["per_class"][c]["iou"] for c in present},  # the classes of the mean
        "per_class_support": {c: pooled["per_class"][c]["support"] for c in present},
    }


def run(data: Path, work: Path, protocols=PROTOCOLS) -> dict:
    """Write the protocols' files under ``work``, train and score each: the figures as a dict."""
    work.mkdir(parents=True, exist_ok=True)
    results, log = {}, []
    ahead, behind = (lambda p: p[:, 0] > 0), (lambda p: p[:, 0] < 0)
    for name, (trained, trained_keep, scored_frame, scored_keep, what) in {
        "kitti": ("000000", ahead, "000001", behind, "scan 000000 ahead of the car (x > 0) -> scan 000001 behind it (x < 0)"),
        "kitti-back": ("000001", behind, "000000", ahead, "scan 000001 behind the car -> scan 000000 ahead of it"),
        "kitti-swap": ("000000", behind, "000001", ahead, "scan 000000 behind the car -> scan 000001 ahead of it"),
    }.items():
        if name in protocols:
            train = kitti_scan_file(work / name, data, trained, trained_keep)
            scored = kitti_scan_file(work / name, data, scored_frame, scored_keep)
            results[name] = {"what": f"SemanticKITTI 00: {what}",
                             **_figures(work, name, [str(train)], data / KITTI / "semantic-kitti.yaml", [str(scored)], log)}
    if {"airborne", "airborne-back", "transfer"} & set(protocols):
        table = work / "airborne_classes.json"
        table.write_text(json.dumps(AIRBORNE_CLASSES, indent=2) + "\n")
        west = data / IGN / "st_barth_west.laz"
        if {"airborne", "airborne-back"} & set(protocols):
            north = _half_tile(west, work / "st_barth_west_north.las", lambda y, mid: y > mid)
            south = _half_tile(west, work / "st_barth_west_south.las", lambda y, mid: y <= mid)
        if "airborne" in protocols:
            results["airborne"] = {"what": "IGN LiDAR HD st_barth_west: north half (y above the middle) -> south half",
                                   **_figures(work, "airborne", [str(north)], table, [str(south)], log)}
        if "airborne-back" in protocols:
            results["airborne-back"] = {"what": "IGN LiDAR HD st_barth_west: south half -> north half",
                                        **_figures(work, "airborne-back", [str(south)], table, [str(north)], log)}
        if "transfer" in protocols:
            other = data / IGN / "870000_6618000.subset.50mx100m.laz"
            results["transfer"] = {"what": "IGN LiDAR HD st_barth_west, all of it -> 870000_6618000's ground and building",
                                   **_figures(work, "transfer", [str(west)], table, [str(other)], log)}
    return {"protocols": results, "work": str(work), "commands": log}


def format_figures(report: dict) -> str:
    """The figures as text: a line a protocol (mean IoU over the classes in the scored truth or
    predicted, and over those of the truth alone), then each protocol's per-class IoU."""
    head = (f"{'protocol':<13} {'OA':>6} {'mean IoU':>9} {'truth IoU':>10} {'mean F1':>8} {'scored':>9} {'train s':>8} {'fit s':>7} "
            f"{'peak MiB':>9}")
    lines = [head, "-" * len(head)]
    for name, r in report["protocols"].items():
        fit = f"{r['fit_seconds']:.1f}" if r["fit_seconds"] is not None else "-"
        lines.append(f"{name:<13} {r['overall_accuracy']:>6.3f} {r['mean_iou']:>9.3f} {r['mean_iou_truth_classes']:>10.3f} {r['mean_f1']:>8.3f} {r['points_scored']:>9,} "
                     f"{r['train_seconds']:>8.1f} {fit:>7} {r['train_peak_rss_mib']:>9.0f}")
    for sensor in ("kitti", "airborne"):
        split = [r["mean_iou"] for name, r in report["protocols"].items() if name.startswith(sensor)]
        if len(split) > 1:
            lines.append(f"{sensor}: mean IoU {np.mean(split):.3f} over its {len(split)} splits")
    for name, r in report["protocols"].items():
        lines.append(f"{name} IoU ({r['iou_classes']} classes in the mean): " + ", ".join(f"{c} {v:.3f}" for c, v in r["per_class_iou"].items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_sensors", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="../shared/data", help="the folder holding semantickitti-sample/ and ign-lidarhd-sample/ (default: %(default)s)")
    parser.add_argument("--out", default="bench_sensors.json", help="the JSON of the figures (default: %(default)s)")
    parser.add_argument("--work", help="where the files, models and reports go (default: a new folder under /tmp)")
    parser.add_argument("--only", nargs="+", choices=PROTOCOLS, default=list(PROTOCOLS), help="the protocols to run (default: all)")
    args = parser.parse_args(argv)
    data = Path(args.data).resolve()
    for folder in {KITTI if p.startswith("kitti") else IGN for p in args.only}:
        if not (data / folder).is_dir():
            parser.error(f"{data / folder}: no such folder (--data is the folder that holds {folder}/)")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="stacklsh-sensors-", dir="/tmp"))
    report = run(data, work.resolve(), args.only)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(format_figures(report))
    print(f"figures written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
