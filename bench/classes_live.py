"""A sixth class added to a running Oakland fleet: learned from the next labelled clouds, the
five it had kept, no process restarted, every scan answered.

    python -m bench.classes_live --data DIR [--passes 3] [--tiles 4] [--scan-hz 2] [--control] [--in-process] [--out classes_live.json]

A fleet from nothing (`stacklsh up`, Oakland's five classes) learns the training cloud
(part3_an's labelled points) ``--passes`` times in ``--tiles`` strips, as
``bench.online_vs_batch`` streams it; its model is scored on the test cloud (part3_am's
89,822 points) over ``POST /v1/classify``. Meanwhile a sensor sends part3_am's 99,976 points
as scans at ``--scan-hz``, from before the change to the end. Then ``POST /v1/classes`` adds
``vehicle`` (reading the user-definable code 65), and the fleet learns part3_al, a cloud it has
not seen, every point of it labelled by the protocol's mapping of its raw ids and its
vehicles (raw id 1501, 21,166 points) as the new class, in ``--tiles`` strips, each once the
one before is learned. After each strip: the test cloud's overall accuracy over its five
classes, how many of part3_am's 1,649 vehicle points (not among the test points) are
labelled vehicle, and how many points of part3_am are. At the end: whether any process of
the fleet restarted (their pids) and every scan's answer (labelled, or why not).

``--control``: the same stream without the change, al's vehicles not labelled (what learning
al alone does to am). ``--in-process``: the same protocol on one ``StackedLSH`` in this
process (``partial_fit``, ``change_classes``): the same learners, each cloud's context rows
from the model before it, as a hasher's, without the bus, the ordering of a fleet's parts
and its 2 Hz of scans.

The figures are printed and written as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.online_vs_batch import classify_over_http
from bench.rigs import Scans
from trainer import oakland
from trainer.oakland_files import read_oakland_raw
from worker.client import strips
from worker.localfleet import running_fleet

#: the raw Oakland id of a vehicle, the class the benchmark adds
VEHICLE_ID = 1501
VEHICLE = {"op": "add", "name": "vehicle", "reads": [65]}


def raw_with_vehicles(data, part: str):
    """Part ``part``'s raw cloud: points, the protocol's class of each point with its vehicles
    as class 5, and the raw ids."""
    raw = read_oakland_raw(oakland._raw_path(oakland.resolve_data_dir(data), part))
    labels = oakland.map_raw_labels(raw.labels)
    labels[raw.labels == VEHICLE_ID] = 5
    return raw.points.astype(np.float32), labels, raw.labels


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="the oakland3d folder, or the folder holding it")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--tiles", type=int, default=4)
    ap.add_argument("--scan-hz", type=float, default=2.0)
    ap.add_argument("--out", default="classes_live.json")
    ap.add_argument("--control", action="store_true", help="the same stream with no class added, its vehicles not labelled")
    ap.add_argument("--in-process", action="store_true", help="the same with StackedLSH.partial_fit and change_classes in this process, no fleet "
                    "(the same learners and order, no bus)")
    args = ap.parse_args(argv)
    train, test = oakland.load_train(args.data), oakland.load_test(args.data)
    am_points, _, am_raw = raw_with_vehicles(args.data, "am")
    al_points, al_labels, _ = raw_with_vehicles(args.data, "al")
    scored, am_vehicles = test.labels != 255, am_raw == VEHICLE_ID

    def figures(fleet) -> dict:
        labels, version = classify_over_http(fleet, test.points)
        return {"model_version": version, **am_figures(labels, test.labels, scored, am_vehicles)}

    report = {"am_vehicle_points": int(am_vehicles.sum()), "al_vehicle_points": int((al_labels == 5).sum())}
    if args.control:  # al learned as it is, its vehicles geometry: no class to add
        al_labels[al_labels == 5] = 255
    if args.in_process:
        return in_process(args, report, train, test, al_points, al_labels, scored, am_vehicles)
    with tempfile.TemporaryDirectory() as tmp, running_fleet(Path(tmp), "classes-live", features=None, bits=None, timeout=120) as fleet:
        c = fleet.client
        report["an_stream"] = fleet.teach(train.points, train.labels, passes=args.passes, strips=args.tiles, frame="an-strip")
        report["before"] = figures(fleet)
        print(f"before: {report['before']}", flush=True)
        pids = {s["id"]: s["pid"] for s in c.status()}
        scans = Scans(c, am_points, args.scan_hz, sensor="am")
        scans.start()
        time.sleep(2.0)
        started = time.perf_counter()
        if not args.control:
            status, body = c.post("/v1/classes", json.dumps(VEHICLE).encode(), "application/json")
            if status != 200:
                raise RuntimeError(f"POST /v1/classes answered {status}: {body[:300]!r}")
            report["change"] = {"answer": json.loads(body), "seconds": round(time.perf_counter() - started, 3)}
            c.wait_for(lambda: c.model_info()["n_classes"] == 6, 30, f"the gateway's table\n{fleet.log()}")
            report["change"]["seconds_to_gateway"] = round(time.perf_counter() - started, 3)
            report["right_after"] = figures(fleet)
            print(f"added vehicle in {report['change']['seconds']} s (the gateway's in {report['change']['seconds_to_gateway']} s): {report['right_after']}", flush=True)
        learned, curve = c.model_info()["points_learned"], []
        for i, (points, labels) in enumerate(strips(al_points, al_labels, args.tiles)):
            c.train("al-strip", i, points, labels)
            learned += int((labels != 255).sum())
            c.wait_for(lambda n=learned: c.model_info()["points_learned"] >= n, 600, f"strip {i}\n{fleet.log()}")
            c.wait_caught_up()
            curve.append({"strip": i + 1, "vehicle_labels": int((labels == 5).sum()), **figures(fleet)})
            print(f"al strip {i + 1}: {curve[-1]}", flush=True)
        report["al_curve"] = curve
        scans.stop()
        report["scans"] = {"sent": scans.sent, "hz": args.scan_hz, "answers": scans.answers()}
        after = {s["id"]: s["pid"] for s in c.status()}
        report["restarted"] = sorted(ident for ident, pid in pids.items() if after.get(ident) != pid)
    return finish(args, report)


def am_figures(labels, truth, scored, am_vehicles) -> dict:
    """What one labelling of am says: OA over its five classes, and how many of its vehicle
    points (and of all its points) it labels vehicle."""
    return {"oa_five": round(float((labels[scored] == truth[scored]).mean()), 4),
            "am_vehicle_points_labelled_vehicle": int((labels[am_vehicles] == 5).sum()), "am_points_labelled_vehicle": int((labels == 5).sum())}


def in_process(args, report, train, test, al_points, al_labels, scored, am_vehicles) -> int:
    """The protocol on one :class:`~stacklsh.stacked.StackedLSH` in this process."""
    from stacklsh.classes import ClassChange
    from stacklsh.configs import FLEET
    from stacklsh.stacked import StackedLSH

    model = StackedLSH(**FLEET.params())

    def figures() -> dict:
        return am_figures(model.predict(test.points), test.labels, scored, am_vehicles)

    for _ in range(args.passes):
        for points, labels in strips(train.points, train.labels, args.tiles):
            model.partial_fit(points, labels)
    report["before"] = figures()
    if not args.control:
        model.change_classes(ClassChange.from_doc(VEHICLE))
        report["right_after"] = figures()
    curve = []
    for i, (points, labels) in enumerate(strips(al_points, al_labels, args.tiles)):
        model.partial_fit(points, labels)
        curve.append({"strip": i + 1, "vehicle_labels": int((labels == 5).sum()), **figures()})
        print(f"al strip {i + 1}: {curve[-1]}", flush=True)
    report["al_curve"] = curve
    return finish(args, report)


def finish(args, report) -> int:
    last = report["al_curve"][-1]
    report["oa_five_moved"] = round(last["oa_five"] - report["before"]["oa_five"], 4)
    report["mode"] = ("in process" if args.in_process else "fleet") + (", control" if args.control else "")
    print(f"am OA over the five classes: {report['before']['oa_five']:.4f} before, {last['oa_five']:.4f} after al "
          f"({report['oa_five_moved']:+.4f}); am's vehicle points labelled vehicle: {last['am_vehicle_points_labelled_vehicle']:,} of "
          f"{report['am_vehicle_points']:,}" + (f"; scans: {report['scans']}; restarted: {report['restarted'] or 'none'}" if "scans" in report else ""))
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(f"figures written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
