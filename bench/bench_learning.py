"""What online learning costs, and what it gives, per stacking-fold count and Hamming radius.

    python -m bench.bench_learning --data DIR [--configs 5:1,3:1,2:1,5:0] [--seeds 0,1,2]
                                     [--out learning.json]

A fleet's learners spend their time in SGD steps: a labelled row steps, in each code of its
Hamming ball (radius ``h``: its own code and those within ``h`` bits) and in the global
learner, the full learner and every fold learner but its own fold's, so ``k`` folds make
``k`` steps a slot. For each ``folds:radius`` pair of ``--configs`` (by default a batch fit's
5:1, fewer folds, the fleet's 2:1 among them, and a ball of the own code alone), the fleet's
configuration with them learns online as a fleet does
(``partial_fit``, :mod:`stacklsh.online`): ``--passes`` passes over the Oakland training cloud
in ``--tiles`` strips (as ``bench.online_vs_batch`` streams it). Then:

- the code learners' CPU seconds per 1M labelled rows, and their updates per row, over the
  rows of the whole training cloud (the fleet's learners run this; the hasher, the router and
  the gateway are apart, ``bench.bench_fleet``);
- overall accuracy and mean F1 on the test cloud (part3_am) and on the wider test set (parts
  aj, ak, al, ao, ap, every point), as ``stacklsh eval oakland`` scores them.

Each configuration learns once per seed of ``--seeds`` (the model's ``random_state``: its
hyperplanes, its folds and the order rows reach the learners); the figures are the mean over
the seeds, with the accuracies' spread (max - min) beside them: a difference between two
configurations smaller than their spread is noise.

Every figure is printed and written as JSON. The CPU figures of one run compare with each
other; the machine is shared, so not with other runs'.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from stacklsh.classes import OAKLAND_CLASSES
from stacklsh.configs import FLEET
from trainer import oakland
from trainer.metrics import scores
from worker.client import strips


def parse_configs(text: str) -> list[tuple[int, int]]:
    """``"5:1,3:1"`` -> ``[(5, 1), (3, 1)]`` (folds, Hamming radius)."""
    pairs = []
    for item in text.split(","):
        folds, _, radius = item.partition(":")
        try:
            pairs.append((int(folds), int(radius)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{item!r} is not FOLDS:RADIUS, e.g. 5:1") from None
        try:
            FLEET.estimator(folds=pairs[-1][0], hamming_radius=pairs[-1][1]).validate_params()
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{item}: {exc}") from None
    return pairs


def learn_online(folds: int, radius: int, seed: int, train, passes: int, n_tiles: int):
    """The fleet's configuration with ``folds``, ``radius`` and ``seed``, learnt online from ``train``."""
    model = FLEET.estimator(folds=folds, hamming_radius=radius, random_state=seed)
    pieces = list(strips(train.points, train.labels, n_tiles))
    for _ in range(passes):
        for points, labels in pieces:
            model.partial_fit(points, labels)
    return model


def learner_cost(model, train, repeat: int) -> dict:
    """CPU of the code learners' SGD over the training cloud's labelled rows, best of ``repeat``
    passes, each on a fresh copy of the learners."""
    rows = model.training_rows(train.points, train.labels)
    keep = rows.labelled
    codes, X, y, folds = rows.codes[keep], rows.X[keep], train.labels[keep], rows.folds[keep]
    best, updates = float("inf"), 0
    for _ in range(repeat):
        learners = model.code_learners()
        learners.check(codes, X, y, folds)
        start = time.process_time()
        updates = learners.learn(codes, X, y, folds, checked=True)
        best = min(best, time.process_time() - start)
    return {"rows": len(y), "updates_per_row": updates / len(y), "cpu_seconds_per_1m_rows": best / len(y) * 1e6}


def accuracy(model, clouds) -> dict:
    """Overall accuracy and mean F1 over ``clouds``, their points pooled."""
    truth = np.concatenate([c.labels for c in clouds])
    predicted = np.concatenate([model.predict(c.points) for c in clouds])
    s = scores(truth, predicted, OAKLAND_CLASSES)
    return {"overall_accuracy": s["overall_accuracy"], "mean_f1": s["mean_f1"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_learning", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    parser.add_argument("--configs", type=parse_configs, default=parse_configs("5:1,3:1,2:1,5:0"),
                        help=f"FOLDS:RADIUS pairs, comma-separated (default: 5:1,3:1,2:1,5:0; the fleet's is {FLEET.folds}:1)")
    parser.add_argument("--seeds", type=lambda text: [int(v) for v in text.split(",")], default=[0, 1, 2],
                        help="random_state of each run of a configuration, comma-separated (default: 0,1,2)")
    parser.add_argument("--passes", type=int, default=3, help="passes over the training cloud (default: %(default)s)")
    parser.add_argument("--tiles", type=int, default=4, help="strips along x a pass streams, one at a time (default: %(default)s)")
    parser.add_argument("--repeat", type=int, default=3, help="timed SGD passes per configuration, the best kept (default: %(default)s)")
    parser.add_argument("--out", default="learning.json")
    args = parser.parse_args(argv)

    root = oakland.resolve_data_dir(args.data)
    train, test, wider = oakland.load_train(root), oakland.load_test(root), oakland.load_wider(root)
    report = {"fleet": {"method": FLEET.method, "bits": FLEET.bits, "features": FLEET.features}, "passes": args.passes, "tiles": args.tiles,
              "seeds": args.seeds, "configs": []}
    print(f"mean of {len(args.seeds)} seeds (spread: max - min)")
    print(f"{'folds':>5} {'radius':>6} {'updates/row':>11} {'CPU s/1M rows':>13} {'am OA':>15} {'am F1':>15} {'wider OA':>15} {'wider F1':>15}")
    for folds, radius in args.configs:
        runs = []
        for seed in args.seeds:
            model = learn_online(folds, radius, seed, train, args.passes, args.tiles)
            runs.append({"seed": seed, **learner_cost(model, train, args.repeat), "test": accuracy(model, [test]), "wider": accuracy(model, wider)})
        row = {"folds": folds, "hamming_radius": radius, "runs": runs}
        for key in ("updates_per_row", "cpu_seconds_per_1m_rows"):
            row[key] = float(np.mean([r[key] for r in runs]))
        for cloud in ("test", "wider"):
            row[cloud] = {}
            for key in ("overall_accuracy", "mean_f1"):
                values = [r[cloud][key] for r in runs]
                row[cloud][key], row[cloud][key + "_spread"] = float(np.mean(values)), float(np.ptp(values))
        report["configs"].append(row)
        cells = [f"{row[cloud][key]:.4f} ({row[cloud][key + '_spread']:.4f})" for cloud in ("test", "wider") for key in ("overall_accuracy", "mean_f1")]
        print(f"{folds:>5} {radius:>6} {row['updates_per_row']:>11.1f} {row['cpu_seconds_per_1m_rows']:>13.2f} " + " ".join(f"{c:>15}" for c in cells), flush=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"report written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
