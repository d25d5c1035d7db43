"""Online equals batch: stream the Oakland training cloud through a fleet, three passes, and
score the fleet's model on the test cloud beside the batch model trained on the same points.

    python -m bench.online_vs_batch --data DIR [--passes 3] [--tiles 4] [--out online.json]

The training cloud (part3_an, 36,397 labelled points among 100,000) goes over the bus as
``--tiles`` strips along x, each with a 5 m margin of geometry-only points (label 255), so
features and context at a strip's core see what the whole cloud shows. Each strip waits for
the previous one to be learned (the fleet learns online; a stream faster than it is a
throughput question, see ``bench.bench_fleet``). Both models are then scored on part3_am:
the fleet's through ``POST /v1/classify``, the batch one in process.

    python -m bench.online_vs_batch --kitti SHARED/semantickitti-sample [--passes 3] [--out online_kitti.json]

A new sensor, learned online from nothing: a fleet started with only the benchmark's class
table (``semantic-kitti.yaml``: 19 classes) and ``--scale auto`` (its scale from the first
labelled cloud's point spacing) streams scan 000000 of the SemanticKITTI sample, the points
ahead of the car (x > 0) labelled and the others geometry, ``--passes`` times as one cloud,
while a sensor sends scan 000001 to be labelled at ``--scan-hz`` (every scan's answer is
reported); its model is scored on scan 000001's points behind the car (x < 0), as ``bench.bench_sensors``'
``kitti`` protocol scores ``stacklsh train``: mean IoU over the classes present in the scored
truth or predicted. Beside it, on the same points: ``stacklsh train`` (BEST, as a user runs
it: ``--attributes none``, since a fleet learns x, y, z alone) and the fleet's configuration
fitted in batch.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stacklsh.classes import OAKLAND_CLASSES
from stacklsh.configs import FLEET, model_for
from stacklsh.featureset import FEATURE_SETS
from trainer import oakland
from trainer.metrics import scores
from worker.localfleet import running_fleet
from worker.messages import decode_labels, encode_cloud


def classify_over_http(fleet, points) -> tuple[np.ndarray, int]:
    status, body = fleet.client.post("/v1/classify", encode_cloud("am", 0, points), "application/msgpack", accept="application/msgpack", timeout=300)
    if status != 200:
        raise RuntimeError(f"classify answered {status}: {body[:300]!r}")
    doc = decode_labels(body)
    return doc["labels"], doc["model_version"]


def kitti_scan(root: Path, frame: str, table, keep) -> tuple[np.ndarray, np.ndarray]:
    """Scan ``frame`` of the sample's sequence 00: points (float32) and class indices, 255 where
    the benchmark does not score or ``keep(points)`` is false."""
    from stacklsh.io import read_kitti

    cloud = read_kitti(root / "sequences" / "00" / "velodyne" / f"{frame}.bin")
    points = cloud.points.astype(np.float32)
    labels = table.labels_of(cloud.labels)
    labels[~keep(points)] = 255
    return points, labels


def kitti_main(args) -> int:
    """``--kitti``: a fleet from nothing on a new sensor (the module's docstring)."""
    from bench.bench_sensors import KITTI, kitti_scan_file
    from bench.rigs import Scans, run_stacklsh
    from stacklsh.io import read_class_table
    from stacklsh.snapshot import load_model

    root = Path(args.kitti)
    if root.name != KITTI or not (root / "sequences" / "00").is_dir():
        raise SystemExit(f"--kitti: expected the {KITTI} folder (sequences/00 and semantic-kitti.yaml), got {root}")
    table_path = root / "semantic-kitti.yaml"
    table = read_class_table(table_path)
    train = kitti_scan(root, "000000", table, lambda p: p[:, 0] > 0)
    test = kitti_scan(root, "000001", table, lambda p: p[:, 0] < 0)
    names = list(table.names)
    report = {"passes": args.passes, "points_labelled": int((train[1] != 255).sum()), "points_scored": int((test[1] != 255).sum())}

    def figures(labels) -> dict:
        s = scores(test[1], labels, names)
        cm = np.asarray(s["confusion"])
        present = [c for c, truth, predicted in zip(names, cm.sum(axis=1), cm.sum(axis=0), strict=True) if truth or predicted]  # the mean's classes
        return {"overall_accuracy": s["overall_accuracy"], "mean_iou": s["mean_iou"], "mean_f1": s["mean_f1"], "iou_classes": s["iou_classes"],
                "per_class_iou": {c: s["per_class"][c]["iou"] for c in present},
                "predicted_points": {c: int(n) for c, n in zip(names, cm.sum(axis=0), strict=True) if n}}

    env = {"STACKLSH_CLASSES": str(table_path.resolve()), "STACKLSH_SCALE": "auto"}
    with tempfile.TemporaryDirectory() as tmp, running_fleet(Path(tmp), "online-kitti", features=None, bits=None, env=env, timeout=120) as fleet:
        print(f"fleet up (19 classes, scale auto); streaming scan 000000 {args.passes} times, scan 000001 sent to be labelled at {args.scan_hz:g} Hz meanwhile")
        scans = Scans(fleet.client, test[0], args.scan_hz, sensor="kitti").start()
        try:
            report["stream"] = fleet.teach(*train, passes=args.passes, strips=1, frame="kitti-000000")
        finally:
            scans.stop()
        report["scans"] = {"sent": scans.sent, "hz": args.scan_hz, "answers": scans.answers()}
        print(f"scans sent while it learned: {scans.sent}, answers {report['scans']['answers']}")
        report["fleet_model"] = fleet.client.model_info()
        labels, version = classify_over_http(fleet, test[0])
        report["online"] = {**figures(labels), "model_version": version}
        print(f"online: OA {report['online']['overall_accuracy']:.4f}, mean IoU {report['online']['mean_iou']:.4f}")

        print("stacklsh train on the same scan (--attributes none), and the fleet's configuration in batch")
        scan = kitti_scan_file(Path(tmp), root.parent, "000000", lambda p: p[:, 0] > 0)  # the same points, the same labels, as files
        model_path = Path(tmp) / "batch.slh"
        run_stacklsh(["train", str(scan), "--classes", str(table_path), "--attributes", "none", "--out", str(model_path), "--quiet"], [])
        batch_model = load_model(model_path, estimator=False)
        report["stacklsh_train"] = {**figures(batch_model.predict(test[0])), "scale": getattr(batch_model, "scale_", batch_model.scale)}
    fleet_config = model_for(FLEET.method, FLEET.bits, FLEET.features, folds=FLEET.folds, class_table=table.to_doc(), scale="auto")
    fleet_config.fit(*train)
    report["fleet_configuration_in_batch"] = {**figures(fleet_config.predict(test[0])), "scale": fleet_config.scale_}
    report["online"]["scale"] = report["fleet_model"].get("scale")
    report["gap_mean_iou"] = report["stacklsh_train"]["mean_iou"] - report["online"]["mean_iou"]
    for name in ("online", "stacklsh_train", "fleet_configuration_in_batch"):
        r = report[name]
        print(f"{name:<30} OA {r['overall_accuracy']:.4f}, mean IoU {r['mean_iou']:.4f} over {r['iou_classes']} classes, mean F1 {r['mean_f1']:.4f}, scale {r['scale']}")
    print(f"mean IoU gap to stacklsh train: {report['gap_mean_iou']:+.4f} ({'within' if abs(report['gap_mean_iou']) <= 0.01 else 'NOT within'} 0.01)")
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"report written to {args.out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.online_vs_batch", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    parser.add_argument("--passes", type=int, default=3)
    parser.add_argument("--tiles", type=int, default=4)
    parser.add_argument("--features", default=FLEET.features, choices=FEATURE_SETS, help="default: the fleet's, %(default)s")
    parser.add_argument("--bits", type=int, default=FLEET.bits)
    parser.add_argument("--kitti", help="the semantickitti-sample folder: a fleet from nothing learns its scan 000000 online (the module's docstring)")
    parser.add_argument("--scan-hz", type=float, default=2.0, help="with --kitti: scan 000001 sent to be labelled at this rate while the fleet learns (default: %(default)s)")
    parser.add_argument("--out", default="online.json")
    args = parser.parse_args(argv)
    if args.kitti:
        return kitti_main(args)

    root = oakland.resolve_data_dir(args.data)
    train, test = oakland.load_train(root), oakland.load_test(root)
    report = {"features": args.features, "bits": args.bits, "passes": args.passes, "tiles": args.tiles}

    with tempfile.TemporaryDirectory() as tmp, running_fleet(Path(tmp), "online", features=args.features, bits=args.bits, timeout=120) as fleet:
        print(f"fleet up; streaming {args.passes} passes of {args.tiles} strips of the training cloud")
        report["stream"] = fleet.teach(train.points, train.labels, passes=args.passes, strips=args.tiles, frame="an-strip")
        report["fleet_model"] = fleet.client.model_info()
        t0 = time.perf_counter()
        labels, version = classify_over_http(fleet, test.points)
        online = scores(test.labels, labels, OAKLAND_CLASSES)
        report["online"] = {"overall_accuracy": online["overall_accuracy"], "mean_f1": online["mean_f1"], "model_version": version,
                            "classify_seconds": time.perf_counter() - t0, "per_class": online["per_class"]}

    print("batch model on the same points")
    batch_model = model_for(FLEET.method, args.bits, args.features, folds=FLEET.folds)
    t0 = time.perf_counter()
    batch_model.fit(train.points, train.labels)
    fit_seconds = time.perf_counter() - t0
    batch = scores(test.labels, batch_model.predict(test.points), OAKLAND_CLASSES)
    report["batch"] = {"overall_accuracy": batch["overall_accuracy"], "mean_f1": batch["mean_f1"], "fit_seconds": fit_seconds, "per_class": batch["per_class"]}
    gap = batch["overall_accuracy"] - online["overall_accuracy"]
    report["gap"] = gap
    print(f"\nonline (fleet, {args.passes} passes): overall accuracy {online['overall_accuracy']:.4f}, mean F1 {online['mean_f1']:.4f}")
    print(f"batch (same points):          overall accuracy {batch['overall_accuracy']:.4f}, mean F1 {batch['mean_f1']:.4f}")
    print(f"gap {gap:+.4f} ({'within' if abs(gap) <= 0.02 else 'NOT within'} 0.02)")
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"report written to {args.out}")
    return 0 if abs(gap) <= 0.02 else 1


if __name__ == "__main__":
    sys.exit(main())
