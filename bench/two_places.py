"""Oakland, then a new city, online: both places' accuracy against the points learned, and what
the second place costs the first.

    python -m bench.two_places --data DIR --kitti DIR [--seeds 0,1,2] [--passes 3] [--tiles 4]
                               [--kitti-passes N] [--online-replay SHARE] [--out two_places.json]
                               [--plot two_places.png] [--fleet]

The fleet's configuration learns online as a fleet does (``partial_fit``, :mod:`stacklsh.online`):
``--passes`` passes over Oakland's training cloud (part3_an) in ``--tiles`` strips, then
``--kitti-passes`` (by default as many) over SemanticKITTI's scan 000000, its points ahead of
the car labelled (x > 0) and the others geometry, in strips too; the code learners replay
their past as the model's ``online_replay`` says (``--online-replay``: FLEET's 0.5 by
default, 0 for none; :mod:`stacklsh.replay`). After every strip both places are scored: Oakland's test cloud
(part3_am) and scan 000001's points behind the car (x < 0), the street the KITTI protocols score
(``bench.bench_sensors``). Beside that stream, for the second place: the same KITTI stream
learned from nothing, and ``stacklsh train``'s configuration (BEST, its scale from the scan's
spacing) fitted on the same points in batch.

One class table for both places: Oakland's five classes, each KITTI class read as the Oakland
class whose raw ids mean the same (PROTOCOL.md of oakland3d: ground is load-bearing ground,
paved road, walkway and grass; facade is facade, wall and column; pole is utility pole, post
and trunk): :data:`KITTI_AS_OAKLAND`. KITTI's other classes (vehicles, people, fences, signs)
are geometry, as Oakland's vehicles and signs are. KITTI holds no wire, so a model that knows
wire from Oakland may predict it there, and a mean over the classes present in truth or
predictions would count that class at 0 against a model that never learned it: the scores of
the second place are overall accuracy and the mean IoU over the classes of its scored truth
(``mean_iou_truth_classes``, as ``bench.bench_sensors`` gives it), with the mean over the
classes present in either beside them.

Each figure is the mean over ``--seeds`` (the model's ``random_state``), with every seed's
curve in the JSON; ``--plot`` draws both places' accuracy against the labelled points learned.
``--fleet`` also runs the two streams through a fleet (``stacklsh up --online-replay``, over
the bus, each strip once the last is learned), both places scored over HTTP after each stream.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.online_vs_batch import classify_over_http, kitti_scan
from stacklsh.classes import OAKLAND_CLASSES, OAKLAND_TABLE, UNLABELLED
from stacklsh.configs import BEST, FLEET
from trainer import oakland
from trainer.metrics import mean_iou_truth_classes, scores
from worker.client import strips

#: Each SemanticKITTI class that means one of Oakland's, by the raw ids of oakland3d's PROTOCOL.md.
KITTI_AS_OAKLAND = {
    "road": "ground", "parking": "ground", "sidewalk": "ground", "other-ground": "ground", "terrain": "ground",
    "building": "facade", "vegetation": "vegetation", "trunk": "pole", "pole": "pole",
}


def kitti_lookup(kitti_names) -> np.ndarray:
    """Oakland's class index (255: geometry) of each SemanticKITTI class index, and of 255.

    >>> kitti_lookup(["car", "road", "trunk"])[:3].tolist()
    [255, 3, 2]
    """
    lookup = np.full(UNLABELLED + 1, UNLABELLED, np.uint8)
    for i, name in enumerate(kitti_names):
        if name in KITTI_AS_OAKLAND:
            lookup[i] = OAKLAND_CLASSES.index(KITTI_AS_OAKLAND[name])
    return lookup


def kitti_place(root: Path) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Scan 000000 ahead of the car and scan 000001 behind it, in Oakland's classes."""
    from stacklsh.io import read_class_table

    table = read_class_table(root / "semantic-kitti.yaml")
    lookup = kitti_lookup(table.names)
    train = kitti_scan(root, "000000", table, lambda p: p[:, 0] > 0)
    test = kitti_scan(root, "000001", table, lambda p: p[:, 0] < 0)
    return (train[0], lookup[train[1]]), (test[0], lookup[test[1]])


def place_scores(model, points, truth) -> dict:
    """:func:`labels_scores` of ``model``'s labels of ``points``."""
    return labels_scores(truth, model.predict(points))


def labels_scores(truth, predicted) -> dict:
    """Overall accuracy, the mean IoU over the classes present in truth or predicted, and over
    the classes of the truth alone."""
    s = scores(truth, predicted, OAKLAND_CLASSES)
    return {"overall_accuracy": s["overall_accuracy"], "mean_iou": s["mean_iou"], "mean_iou_truth_classes": mean_iou_truth_classes(s)}


def stream(model, clouds, places: dict, curve: list, stage: str, learned: int) -> int:
    """``model`` learns each of ``clouds`` in turn, every place of ``places`` scored after each
    into ``curve`` (with the rows its code learners replayed so far); returns the labelled
    points learned since the model's start."""
    for points, labels in clouds:
        model.partial_fit(points, labels)
        learned += int((labels != UNLABELLED).sum())
        curve.append({"stage": stage, "points_learned": learned, "rows_replayed": model.online_codes_.rows_replayed, **{name: place_scores(model, *cloud) for name, cloud in places.items()}})
    return learned


def one_seed(seed: int, oakland_train, places: dict, kitti_train, passes: int, tiles: int, kitti_passes: int, online_replay: float) -> dict:
    """Oakland then KITTI, KITTI alone, and KITTI in batch, at ``seed``, the online learners
    replaying ``online_replay``."""
    oakland_pieces = list(strips(*oakland_train, tiles)) * passes
    kitti_pieces = list(strips(*kitti_train, tiles)) * kitti_passes
    model = FLEET.estimator(random_state=seed, class_table=OAKLAND_TABLE.to_doc(), online_replay=online_replay)
    curve: list = []
    learned = stream(model, oakland_pieces, places, curve, "oakland", 0)
    stream(model, kitti_pieces, places, curve, "kitti", learned)
    alone = FLEET.estimator(random_state=seed, class_table=OAKLAND_TABLE.to_doc(), online_replay=online_replay)
    alone_curve: list = []
    stream(alone, kitti_pieces, {"kitti": places["kitti"]}, alone_curve, "kitti", 0)
    batch = BEST.estimator(random_state=seed, class_table=OAKLAND_TABLE.to_doc(), scale="auto")
    batch.fit(*kitti_train)
    return {"seed": seed, "curve": curve, "kitti_alone_curve": alone_curve, "kitti_batch": place_scores(batch, *places["kitti"])}


def fleet_run(oakland_train, places: dict, kitti_train, passes: int, kitti_passes: int, tiles: int, online_replay: float) -> dict:
    """The two streams through a fleet of FLEET's configuration replaying ``online_replay``,
    both places scored over HTTP after Oakland's and after KITTI's."""
    from worker.localfleet import running_fleet

    out = {}
    env = {"STACKLSH_ONLINE_REPLAY": str(online_replay)}
    with tempfile.TemporaryDirectory() as tmp, running_fleet(Path(tmp), "two-places", features=FLEET.features, bits=FLEET.bits, timeout=120, env=env) as fleet:
        for stage, (points, labels), frame, n in (("oakland", oakland_train, "an-strip", passes), ("kitti", kitti_train, "kitti-000000-strip", kitti_passes)):
            stream_report = fleet.teach(points, labels, passes=n, strips=tiles, frame=frame)
            scored = {}
            for name, (test_points, truth) in places.items():
                predicted, version = classify_over_http(fleet, test_points)
                scored[name] = {**labels_scores(truth, predicted), "model_version": version}
            info = fleet.client.model_info()
            out[f"after_{stage}"] = {"stream": stream_report, **scored, "model": {k: info.get(k) for k in ("online_replay", "rows_replayed", "points_learned")}}
            print(f"fleet, after {stage}: Oakland am OA {scored['oakland']['overall_accuracy']:.4f}, KITTI OA {scored['kitti']['overall_accuracy']:.4f}, "
                  f"mean IoU {scored['kitti']['mean_iou_truth_classes']:.4f} (model version {scored['kitti']['model_version']})", flush=True)
    out["oakland_change"] = round(out["after_kitti"]["oakland"]["overall_accuracy"] - out["after_oakland"]["oakland"]["overall_accuracy"], 4)
    return out


def summary(runs: list[dict]) -> dict:
    """The means over the seeds: each place before and after the KITTI stream, KITTI alone and in batch."""
    def mean(values):
        return round(float(np.mean(values)), 4)

    def last_of(run, stage):
        return [c for c in run["curve"] if c["stage"] == stage][-1]

    out = {}
    for key in ("overall_accuracy", "mean_iou_truth_classes", "mean_iou"):
        out[key] = {
            "oakland_before_kitti": mean([last_of(r, "oakland")["oakland"][key] for r in runs]),
            "oakland_after_kitti": mean([last_of(r, "kitti")["oakland"][key] for r in runs]),
            "kitti_before_kitti": mean([last_of(r, "oakland")["kitti"][key] for r in runs]),
            "kitti_after_oakland": mean([last_of(r, "kitti")["kitti"][key] for r in runs]),
            "kitti_alone": mean([r["kitti_alone_curve"][-1]["kitti"][key] for r in runs]),
            "kitti_batch": mean([r["kitti_batch"][key] for r in runs]),
        }
    oa, iou = out["overall_accuracy"], out["mean_iou_truth_classes"]
    out["oakland_change"] = round(oa["oakland_after_kitti"] - oa["oakland_before_kitti"], 4)
    out["kitti_against_batch"] = round(iou["kitti_after_oakland"] - iou["kitti_batch"], 4)
    out["oakland_within_0.01"] = out["oakland_change"] >= -0.01  # a gain is no loss
    out["kitti_within_0.01_of_batch"] = out["kitti_against_batch"] >= -0.01
    return out


def plot(report: dict, path: Path) -> None:
    """Both places' overall accuracy (and KITTI's mean IoU) against the labelled points
    learned, the mean of the seeds; the KITTI stream from nothing dashed, from where the
    stream after Oakland starts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = report["runs"]
    x = np.array([c["points_learned"] for c in runs[0]["curve"]]) / 1000

    def mean_curve(curves, place, key):
        return np.mean([[c[place][key] for c in curve] for curve in curves], axis=0)

    curves = [r["curve"] for r in runs]
    alone = [r["kitti_alone_curve"] for r in runs]
    # KITTI from nothing drawn from where the stream after Oakland starts: the same KITTI points at each x
    switch = [c["points_learned"] for c in runs[0]["curve"] if c["stage"] == "oakland"][-1] / 1000
    x_alone = switch + np.array([c["points_learned"] for c in runs[0]["kitti_alone_curve"]]) / 1000
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(x, mean_curve(curves, "oakland", "overall_accuracy"), "o-", color="tab:green", label="Oakland am, OA")
    ax.plot(x, mean_curve(curves, "kitti", "overall_accuracy"), "o-", color="tab:blue", label="KITTI scan 000001 behind, OA")
    ax.plot(x, mean_curve(curves, "kitti", "mean_iou_truth_classes"), "s-", color="tab:purple", label="KITTI, mean IoU (truth's classes)")
    ax.plot(x_alone, mean_curve(alone, "kitti", "mean_iou_truth_classes"), "s--", color="tab:purple", alpha=0.5, label="KITTI from nothing, mean IoU")
    ax.axhline(report["summary"]["mean_iou_truth_classes"]["kitti_batch"], color="tab:purple", lw=0.8, ls=":", label="KITTI in batch (BEST), mean IoU")
    ax.axvline(switch, color="grey", lw=0.8)
    ax.text(switch, 0.03, " KITTI stream starts", color="grey", fontsize=8)
    ax.set_xlabel("labelled points learned (thousands)")
    ax.set_ylabel("score")
    ax.set_ylim(0.0, 1.0)
    ax.set_title(f"Oakland, then KITTI, online (FLEET; mean of {len(runs)} seeds)")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.two_places", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    parser.add_argument("--kitti", required=True, help="the semantickitti-sample folder")
    parser.add_argument("--seeds", type=lambda text: [int(v) for v in text.split(",")], default=[0, 1, 2],
                        help="random_state of each run, comma-separated (default: 0,1,2)")
    parser.add_argument("--passes", type=int, default=3, help="passes over each place's training cloud (default: %(default)s)")
    parser.add_argument("--tiles", type=int, default=4, help="strips along x a pass streams, one at a time (default: %(default)s)")
    parser.add_argument("--kitti-passes", type=int, help="passes over the KITTI scan (default: --passes)")
    parser.add_argument("--online-replay", type=float, default=FLEET.params()["online_replay"],
                        help="the share of each batch the code learners learn again from their past (the model's online_replay; default: %(default)s, 0: none)")
    parser.add_argument("--out", default="two_places.json")
    parser.add_argument("--plot", default="two_places.png", help="the curves as a PNG (default: %(default)s)")
    parser.add_argument("--fleet", action="store_true", help="also stream both places through a fleet over the bus (its seed, 0)")
    args = parser.parse_args(argv)
    args.kitti_passes = args.passes if args.kitti_passes is None else args.kitti_passes
    if args.passes < 1 or args.tiles < 1 or args.kitti_passes < 1:
        parser.error("--passes, --kitti-passes and --tiles must be at least 1")
    if not 0 <= args.online_replay <= 10:
        parser.error("--online-replay must be in [0, 10]")
    root = Path(args.kitti)
    if not (root / "semantic-kitti.yaml").is_file() or not (root / "sequences" / "00").is_dir():
        parser.error(f"--kitti: expected the semantickitti-sample folder (sequences/00 and semantic-kitti.yaml), got {root}")

    data = oakland.resolve_data_dir(args.data)
    train, test = oakland.load_train(data), oakland.load_test(data)
    kitti_train, kitti_test = kitti_place(root)
    places = {"oakland": (test.points, test.labels), "kitti": kitti_test}
    report = {"config": {"method": FLEET.method, "bits": FLEET.bits, "features": FLEET.features, "folds": FLEET.folds},
              "passes": args.passes, "kitti_passes": args.kitti_passes, "online_replay": args.online_replay, "tiles": args.tiles, "seeds": args.seeds, "class_map": KITTI_AS_OAKLAND,
              "kitti_points_labelled": int((kitti_train[1] != UNLABELLED).sum()), "kitti_points_scored": int((kitti_test[1] != UNLABELLED).sum()), "runs": []}
    for seed in args.seeds:
        run = one_seed(seed, (train.points, train.labels), places, kitti_train, args.passes, args.tiles, args.kitti_passes, args.online_replay)
        report["runs"].append(run)
        end_oakland = [c for c in run["curve"] if c["stage"] == "oakland"][-1]
        end = run["curve"][-1]
        print(f"seed {seed}: Oakland am OA {end_oakland['oakland']['overall_accuracy']:.4f} -> {end['oakland']['overall_accuracy']:.4f} after KITTI; "
              f"KITTI OA {end_oakland['kitti']['overall_accuracy']:.4f} -> {end['kitti']['overall_accuracy']:.4f}, mean IoU {end['kitti']['mean_iou_truth_classes']:.4f} "
              f"(alone {run['kitti_alone_curve'][-1]['kitti']['mean_iou_truth_classes']:.4f}, batch {run['kitti_batch']['mean_iou_truth_classes']:.4f})", flush=True)
    report["summary"] = s = summary(report["runs"])
    oa, iou = s["overall_accuracy"], s["mean_iou_truth_classes"]
    print(f"mean of {len(args.seeds)} seeds: Oakland am OA {oa['oakland_before_kitti']:.4f} before KITTI, {oa['oakland_after_kitti']:.4f} after ({s['oakland_change']:+.4f}); "
          f"KITTI mean IoU {iou['kitti_after_oakland']:.4f} after Oakland, {iou['kitti_alone']:.4f} from nothing, {iou['kitti_batch']:.4f} in batch ({s['kitti_against_batch']:+.4f})")
    if args.fleet:
        report["fleet"] = fleet_run((train.points, train.labels), places, kitti_train, args.passes, args.kitti_passes, args.tiles, args.online_replay)
        print(f"fleet: Oakland am OA {report['fleet']['oakland_change']:+.4f} after KITTI")
    Path(args.out).write_text(json.dumps(report, indent=2))
    plot(report, Path(args.plot))
    print(f"report written to {args.out}, curves to {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
