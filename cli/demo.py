"""``make demo``: the fleet on this host (``stacklsh up``), taught over the bus, labelling scans.

It starts a Zenoh router and the whole fleet on loopback, streams labelled clouds to it as a
labelled sensor would (the Oakland training cloud when the data is found, else synthetic
streets), then publishes scans it has not seen and prints what came back: accuracy, latency,
and where the gateway's docs and metrics are. The fleet keeps serving until Ctrl-C, or stops
after the summary when ``DEMO_ONCE=1``.
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
from pathlib import Path

from stacklsh.classes import OAKLAND_CLASSES
from stacklsh.synthetic import street_scene
from trainer.metrics import scores
from worker.localfleet import running_fleet


def _port(preferred: int) -> int:
    """``preferred`` when it is free on loopback, else any free port."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", preferred))
            return preferred
        except OSError:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]


class _Cloud:
    def __init__(self, points, labels):
        self.points, self.labels = points, labels


def _data(data_dir):
    from trainer import oakland

    try:
        root = oakland.resolve_data_dir(data_dir)
        train, test = oakland.load_train(root), oakland.load_test(root)
        return "Oakland 3-D (part3_an -> part3_am)", train, [("am", test.points, test.labels)], 4
    except (FileNotFoundError, ValueError):
        points, labels = street_scene(80_000, seed=1)
        scans = [(f"street-{i}", *street_scene(40_000, seed=20 + i)) for i in range(3)]
        return "synthetic streets (Oakland 3-D not found: set STACKLSH_DATA)", _Cloud(points, labels), scans, 4


def _print_scores(title, result, latency_ms, n):
    print(f"\n{title}: overall accuracy {result['overall_accuracy']:.3f}, mean F1 {result['mean_f1']:.3f}, mean IoU {result['mean_iou']:.3f}, "
          f"{n:,} points, scan-to-labels {latency_ms:.0f} ms")
    for name, c in result["per_class"].items():
        print(f"  {name:<11} precision {c['precision']:.3f}  recall {c['recall']:.3f}  F1 {c['f1']:.3f}  IoU {c['iou']:.3f}  ({c['support']:,} points)")


def run(data_dir=None, once: bool | None = None) -> int:
    once = os.environ.get("DEMO_ONCE", "") not in ("", "0") if once is None else once
    title, train, scans, n_tiles = _data(data_dir)
    bus, http = _port(7447), _port(8000)
    with tempfile.TemporaryDirectory(prefix="stacklsh-demo-") as tmp:
        print(f"starting the fleet (router tcp/127.0.0.1:{bus}, gateway http://127.0.0.1:{http}) ...")
        with running_fleet(Path(tmp), "pcc", features=None, bits=None, timeout=120, ports=(bus, http)) as fleet:
            c = fleet.client
            print(f"teaching it over the bus: {title}, 3 passes of {n_tiles} labelled strips")
            s = fleet.teach(train.points, train.labels, passes=3, strips=n_tiles, frame="an-strip")
            print(f"learned {s['points_streamed']:,} labelled points in {s['seconds']:.0f} s (each strip waits for the last to be learned)")
            for i, (name, points, labels) in enumerate(scans):
                sent = c.scan(name, i, points, sensor="demo")
                got = c.labels(name, i, timeout=120)
                if got is None:
                    print(f"no labels came back for {name}")
                    continue
                doc, arrived = got
                keep = labels != 255
                _print_scores(f"scan {name} (model version {doc['model_version']})", scores(labels[keep], doc["labels"][keep], OAKLAND_CLASSES), (arrived - sent) * 1000, len(points))
            info = c.model_info()
            print(f"\nmodel: version {info['version']}, b={info['bits']}, h={info['hamming_radius']}, k={info['folds']}, "
                  f"{info['codes_populated']} codes populated, {info['points_learned']:,} points learned, stacked {info['stacked']}")
            print(f"API docs  http://127.0.0.1:{http}/docs\nmetrics   http://127.0.0.1:{http}/metrics\n"
                  f"bus       tcp/127.0.0.1:{bus} (prefix pcc: publish scans to pcc/scan/<sensor>, labels on pcc/labels/<sensor>)")
            if once:
                return 0
            print("\nserving; Ctrl-C stops the fleet")
            try:
                while fleet.process.poll() is None:
                    time.sleep(1)
            except KeyboardInterrupt:
                print("stopping")
    return 0

