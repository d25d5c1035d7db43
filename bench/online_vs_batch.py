"""Online equals batch: stream the Oakland training cloud through a fleet, three passes, and
score the fleet's model on the test cloud beside the batch model trained on the same points.

    python -m bench.online_vs_batch --data DIR [--passes 3] [--tiles 4] [--out online.json]

The training cloud (part3_an, 36,397 labelled points among 100,000) goes over the bus as
``--tiles`` strips along x, each with a 5 m margin of geometry-only points (label 255), so
features and context at a strip's core see what the whole cloud shows. Each strip waits for
the previous one to be learned (the fleet learns online; a stream faster than it is a
throughput question, see ``bench.bench_fleet``). Both models are then scored on part3_am:
the fleet's through ``POST /v1/classify``, the batch one in process.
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.online_vs_batch", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    parser.add_argument("--passes", type=int, default=3)
    parser.add_argument("--tiles", type=int, default=4)
    parser.add_argument("--features", default=FLEET.features, choices=FEATURE_SETS, help="default: the fleet's, %(default)s")
    parser.add_argument("--bits", type=int, default=FLEET.bits)
    parser.add_argument("--out", default="online.json")
    args = parser.parse_args(argv)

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
