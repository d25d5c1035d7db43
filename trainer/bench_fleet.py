"""The fleet's benchmark: scan-to-labels latency over the bus, HTTP classify latency, and
training throughput, on a local fleet (`stacklsh up`) on loopback.

    python -m trainer.bench_fleet [--features extended] [--rate 10] [--points 100000]
                                  [--seconds 30] [--out bench_fleet.json]

1. A model is trained in batch on a synthetic street and the fleet is started with it
   (``stacklsh up --model``), so that scans are labelled from the first one.
2. Scans of ``--points`` points are published at ``--rate`` Hz for ``--seconds`` s; the
   latency of a scan is the time from its publication to its labels' arrival, both taken by
   this client. A scan whose labels have not come 5 s after the last publication is dropped.
3. ``POST /v1/classify`` of one such cloud, ``--http-repeat`` times, one after another.
4. Training throughput: ``--train-clouds`` fully labelled clouds published as fast as the
   bus takes them (BLOCK congestion control), timed until ``points_learned`` counts them all.

Before step 2, three scans, one HTTP request and one labelled cloud warm every process's
kernels (loaded from numba's cache, or compiled in a fresh checkout); the scans start once
that cloud is learned and the model has not changed for 2 s.

Every figure is printed and written as JSON, with the sensor-rate floors, met or not: every
scan labelled, p99 scan to labels at most 150 ms, HTTP p50 at most 80 ms, training at 250k
labelled points/s. The machine is shared: compare figures of one run, not of runs on
different days.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stacklsh.configs import FLEET, model_for
from stacklsh.features import FEATURE_SETS
from stacklsh.snapshot import save_model
from stacklsh.synthetic import street_scene
from trainer.localfleet import cpu_seconds_by_role, running_fleet
from worker.messages import encode_cloud


def _model_settled(client, quiet_s: float):
    """A predicate: true once the fleet's model version has not moved for ``quiet_s`` s."""
    last = {"version": None, "since": time.monotonic()}

    def settled() -> bool:
        version = client.model_info()["version"]
        if version != last["version"]:
            last.update(version=version, since=time.monotonic())
        return time.monotonic() - last["since"] >= quiet_s

    return settled


def percentiles(values) -> dict:
    if not len(values):
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    v = np.asarray(values) * 1000.0
    return {"p50_ms": float(np.percentile(v, 50)), "p95_ms": float(np.percentile(v, 95)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max()), "n": len(v)}


def cpu_delta(fleet_pid: int | None, before: dict) -> dict:
    """CPU seconds each role of the fleet spent since ``before`` (``cpu_seconds_by_role``)."""
    if not fleet_pid:
        return {}
    return {role: round(t - before.get(role, 0.0), 2) for role, t in cpu_seconds_by_role(fleet_pid).items()}


def scan_latency(client, clouds, rate: float, seconds: float, fleet_pid: int | None = None) -> dict:
    cpu_before = cpu_seconds_by_role(fleet_pid) if fleet_pid else {}
    n = int(rate * seconds)
    sent = {}
    period = 1.0 / rate
    start = time.perf_counter()
    for i in range(n):
        target = start + i * period
        delay = target - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        sent[i] = client.scan("bench", i, clouds[i % len(clouds)], sensor="bench")
    publish_seconds = time.perf_counter() - start
    latencies, versions = [], set()
    deadline = time.monotonic() + 5.0
    for i in range(n):
        got = client.labels("bench", i, timeout=max(0.0, deadline - time.monotonic()))
        if got is not None:
            doc, arrived = got
            latencies.append(arrived - sent[i])
            versions.add(doc["model_version"])
    return {"rate_hz": rate, "points": len(clouds[0]), "published": n, "labelled": len(latencies), "dropped": n - len(latencies),
            "publish_seconds": publish_seconds, "model_versions": sorted(versions), **percentiles(latencies),
            "cpu_seconds_by_role": cpu_delta(fleet_pid, cpu_before)}


def http_latency(client, cloud, repeat: int) -> dict:
    body = encode_cloud("bench-http", 0, cloud)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        status, _ = client.post("/v1/classify", body, "application/msgpack", accept="application/msgpack", timeout=120)
        if status == 200:
            times.append(time.perf_counter() - t0)
    return {"points": len(cloud), "requests": repeat, "ok": len(times), **percentiles(times)}


def training_throughput(client, clouds, repeat: int, fleet_pid: int | None = None) -> dict:
    cpu_before = cpu_seconds_by_role(fleet_pid) if fleet_pid else {}
    base = client.model_info()["points_learned"]
    total = 0
    start = time.perf_counter()
    for i in range(repeat):
        points, labels = clouds[i % len(clouds)]
        client.train(f"bench-train-{i % len(clouds)}", 10_000 + i, points, labels, sensor="bench")
        total += int((labels != 255).sum())
    published = time.perf_counter() - start
    client.wait_for(lambda: client.model_info()["points_learned"] >= base + total, 900, f"{total} points learned", poll_s=0.1)
    seconds = time.perf_counter() - start
    cpu = cpu_delta(fleet_pid, cpu_before)  # where the time went while the fleet learned
    return {"clouds": repeat, "points": total, "publish_seconds": published, "seconds": seconds, "points_per_second": total / seconds,
            "cpu_seconds_by_role": cpu}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m trainer.bench_fleet", description=__doc__.split("\n\n")[0])
    parser.add_argument("--features", default=FLEET.features, choices=FEATURE_SETS, help="default: the fleet's, %(default)s")
    parser.add_argument("--bits", type=int, default=FLEET.bits)
    parser.add_argument("--folds", type=int, default=FLEET.folds, help="stacking folds of the model (default: the fleet's, %(default)s)")
    parser.add_argument("--rate", type=float, default=10.0, help="scans per second (default: %(default)s)")
    parser.add_argument("--points", type=int, default=100_000, help="points per scan (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds of scans (default: %(default)s)")
    parser.add_argument("--http-repeat", type=int, default=10)
    parser.add_argument("--train-clouds", type=int, default=10)
    parser.add_argument("--hashers", type=int, default=1)
    parser.add_argument("--out", default="bench_fleet.json")
    args = parser.parse_args(argv)

    report = {"features": args.features, "bits": args.bits, "folds": args.folds}
    with tempfile.TemporaryDirectory() as tmp:
        print(f"training a {args.features} b={args.bits} model with {args.folds} folds on a synthetic street for the fleet to start from")
        model = model_for(FLEET.method, args.bits, args.features, folds=args.folds)
        model.fit(*street_scene(40_000, seed=1))
        model_path = Path(tmp) / "bench.slh"
        save_model(model, model_path)
        scans = [street_scene(args.points, seed=50 + i)[0] for i in range(4)]
        train = [street_scene(args.points, seed=80 + i) for i in range(4)]
        with running_fleet(Path(tmp), "bench", features=None, bits=None, model=str(model_path), timeout=120) as fleet:
            c = fleet.client
            c.wait_for(lambda: c.get("/readyz")[0] == 200, 120, "the fleet to be ready")
            for i in range(3):  # warm the kernels of every process
                c.scan("warm", i, scans[0], sensor="bench")
                c.labels("warm", i, timeout=60)
            c.post("/v1/classify", encode_cloud("warm", 0, scans[0]), "application/msgpack")
            # and the learn path's: a learner's first batch loads (or, in a fresh checkout,
            # compiles) its kernels, seconds that a steady fleet never pays again
            learned = c.model_info()["points_learned"] + int((train[0][1] != 255).sum())
            c.train("warm", 0, *train[0], sensor="bench")
            c.wait_for(lambda: c.model_info()["points_learned"] >= learned, 300, "the warm-up cloud to be learned", poll_s=0.2)
            # its context rows and snapshots land after its rows: time nothing until the model
            # has stopped changing, or the scans share the cores with the warm-up's learning
            settled = _model_settled(c, quiet_s=2.0)
            c.wait_for(settled, 120, "the model to settle after the warm-up", poll_s=0.2)
            print(f"scans: {args.points:,} points at {args.rate:g} Hz for {args.seconds:g} s")
            report["scan"] = scan_latency(c, scans, args.rate, args.seconds, fleet.process.pid)
            print(json.dumps(report["scan"]))
            print(f"HTTP classify of {args.points:,} points, {args.http_repeat} requests")
            report["http"] = http_latency(c, scans[1], args.http_repeat)
            print(json.dumps(report["http"]))
            print(f"training: {args.train_clouds} labelled clouds of {args.points:,} points")
            report["train"] = training_throughput(c, train, args.train_clouds, fleet.process.pid)
            print(json.dumps(report["train"]))
            report["fleet_model"] = c.model_info()
    # the sensor-rate floors: a Velodyne HDL-64E's scans labelled live, learning at 250k points/s
    floors = {"no_scan_dropped": report["scan"]["dropped"] == 0, "scan_p99_ms<=150": (report["scan"]["p99_ms"] or 1e9) <= 150,
              "http_p50_ms<=80": (report["http"]["p50_ms"] or 1e9) <= 80, "train>=250k/s": report["train"]["points_per_second"] >= 250_000}
    report["floors"] = floors
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"floors: {floors}\nreport written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
