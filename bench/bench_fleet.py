"""The fleet's benchmark: scan-to-labels latency over the bus, HTTP classify latency, and
training throughput, on a local fleet (`stacklsh up`) on loopback.

    python -m bench.bench_fleet [--data SHARED] [--features extended] [--rate 10] [--points 100000]
                                  [--seconds 30] [--out bench_fleet.json] [--against REV]

1. A model is trained in batch and the fleet is started with it (``stacklsh up --model``),
   so that scans are labelled from the first one. With the data (``--data``, the folder
   holding ``oakland3d/`` and ``semantickitti-sample/``; default ``STACKLSH_DATA``), the
   model is trained on Oakland's training cloud and two sensors put real scans: ``am``,
   Oakland's test cloud, and ``kitti``, the KITTI sample's scans, each cut to ``--points``
   by an even sample. Without it, one sensor puts synthetic streets and the model is
   trained on one.
2. Every sensor publishes a scan of ``--points`` points at ``--rate`` Hz for ``--seconds``
   s, the sensors taking turns to go first; the latency of a scan is the time from its
   publication to its labels' arrival, both taken by this client. A scan whose labels have
   not come 5 s after the last publication, or whose answer carries no labels (the hasher
   found it too old, or had no model: ``unlabelled``, by status), is dropped. Each sensor's
   figures come apart too, with the answers that came before an earlier scan's of the same
   sensor (``out_of_order``).
3. ``POST /v1/classify`` of one such cloud, ``--http-repeat`` times, one after another.
4. Training throughput: ``--train-clouds`` fully labelled clouds published as fast as the
   bus takes them (BLOCK congestion control), timed until ``points_learned`` counts them all.

Before step 2, three scans, one HTTP request and one labelled cloud warm every process's
kernels (loaded from numba's cache, or compiled in a fresh checkout); the scans start once
that cloud is learned and the model has not changed for 2 s.

Before the fleets and after them, what two cores give here over one (two single-threaded
labellings of a scan at once against one alone, :func:`bench.bench_inference.core_scaling`): the
host's share of the figures. Every figure is printed and written as JSON, with the
sensor-rate floors, met or not: every scan labelled, scan to labels p99 at most 150 ms and
p50 at most 60 ms, HTTP p50 of a 100k-point cloud at most 50 ms, training at 250k labelled
points/s. The machine is shared: compare
figures of one run, not of runs on different days. ``--against REV`` then runs the same
fleet of this tree and of a checkout of ``REV`` in turns, ``--rounds`` times each, and
reports the latencies and training as medians and paired ratios (:mod:`bench.against`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.against import ROOT, in_turns, paired_figures, revision_tree
from bench.bench_inference import core_scaling
from bench.rigs import cpu_seconds_by_role
from stacklsh.configs import FLEET, model_for
from stacklsh.featureset import FEATURE_SETS
from stacklsh.snapshot import save_model
from stacklsh.synthetic import street_scene
from worker.localfleet import running_fleet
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


def out_of_order(arrivals) -> int:
    """How many answers came before the answer of a scan sent earlier by the same sensor
    (``arrivals``: the answers' arrival times, in the order their scans were sent)."""
    if len(arrivals) < 2:
        return 0
    latest = np.maximum.accumulate(np.asarray(arrivals, dtype=np.float64))
    return int((np.asarray(arrivals[1:]) < latest[:-1]).sum())


def scan_latency(client, sensors: dict[str, list], rate: float, seconds: float, fleet_pid: int | None = None) -> dict:
    """Each sensor's scans (``{sensor: [scan, ...]}``, cycled) published at ``rate`` Hz for
    ``seconds``, the sensors taking turns to go first: the latencies of all of them, and of
    each sensor (with its ``out_of_order`` answers) under ``sensors``."""
    cpu_before = cpu_seconds_by_role(fleet_pid) if fleet_pid else {}
    n = int(rate * seconds)
    names = list(sensors)
    sent: dict[str, dict[int, float]] = {name: {} for name in names}
    period = 1.0 / rate
    start = time.perf_counter()
    for i in range(n):
        target = start + i * period
        delay = target - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        for name in names[i % len(names):] + names[:i % len(names)]:
            scans = sensors[name]
            sent[name][i] = client.scan(name, i, scans[i % len(scans)], sensor=name)
    publish_seconds = time.perf_counter() - start
    deadline = time.monotonic() + 5.0
    figures, everything = {}, {"latencies": [], "versions": set(), "unlabelled": {}}
    for name in names:
        latencies, unlabelled, arrivals = [], {}, []
        for i in range(n):
            got = client.labels(name, i, timeout=max(0.0, deadline - time.monotonic()))
            if got is None:
                unlabelled["unanswered"] = unlabelled.get("unanswered", 0) + 1
                continue
            doc, arrived = got
            arrivals.append(arrived)
            if doc["status"] != "labelled":  # answered without labels (too old, no model): no latency of a labelling
                unlabelled[doc["status"]] = unlabelled.get(doc["status"], 0) + 1
                continue
            latencies.append(arrived - sent[name][i])
            everything["versions"].add(doc["model_version"])
        figures[name] = {"points": len(sensors[name][0]), "published": n, "labelled": len(latencies), "dropped": n - len(latencies),
                         "unlabelled": unlabelled, "out_of_order": out_of_order(arrivals), **percentiles(latencies)}
        everything["latencies"] += latencies
        for status, k in unlabelled.items():
            everything["unlabelled"][status] = everything["unlabelled"].get(status, 0) + k
    published = n * len(names)
    labelled = len(everything["latencies"])
    return {"rate_hz": rate, "sensors_count": len(names), "points": len(sensors[names[0]][0]), "published": published, "labelled": labelled,
            "dropped": published - labelled, "unlabelled": everything["unlabelled"], "publish_seconds": publish_seconds,
            "model_versions": sorted(everything["versions"]), **percentiles(everything["latencies"]), "sensors": figures,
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


def fleet_run(tmp: Path, model_path: Path, sensors: dict[str, list], train, args, *, tree: Path | None = None, prefix: str = "bench") -> dict:
    """One fleet (``stacklsh up --model``, by ``tree``'s code) warmed, then timed: every
    sensor's scans at ``args.rate`` Hz, HTTP classify (of the first sensor's second scan, or
    its first), training. Its ``scan``, ``http`` and ``train`` figures."""
    report = {}
    first = next(iter(sensors.values()))
    with running_fleet(tmp, prefix, features=None, bits=None, model=str(model_path), timeout=120, tree=tree, hashers=args.hashers) as fleet:
        c = fleet.client
        c.wait_for(lambda: c.get("/readyz")[0] == 200, 120, "the fleet to be ready")
        for i in range(3 * args.hashers):  # warm the kernels of every process (in a fresh checkout, compiled: minutes)
            c.scan("warm", i, first[0], sensor="warm")
            if c.labels("warm", i, timeout=600) is None:
                raise RuntimeError(f"the fleet did not label a warm-up scan in 600 s:\n{fleet.log()}")
        c.post("/v1/classify", encode_cloud("warm", 0, first[0]), "application/msgpack", timeout=600)
        # and the learn path's: a learner's first batch loads (or, in a fresh checkout,
        # compiles) its kernels, seconds that a steady fleet never pays again
        learned = c.model_info()["points_learned"] + int((train[0][1] != 255).sum())
        c.train("warm", 0, *train[0], sensor="bench")
        c.wait_for(lambda: c.model_info()["points_learned"] >= learned, 600, "the warm-up cloud to be learned", poll_s=0.2)
        # its context rows and snapshots land after its rows: time nothing until the model
        # has stopped changing, or the scans share the cores with the warm-up's learning
        settled = _model_settled(c, quiet_s=2.0)
        c.wait_for(settled, 120, "the model to settle after the warm-up", poll_s=0.2)
        print(f"scans: {', '.join(sensors)}, {args.points:,} points at {args.rate:g} Hz each for {args.seconds:g} s", flush=True)
        report["scan"] = scan_latency(c, sensors, args.rate, args.seconds, fleet.process.pid)
        print(json.dumps(report["scan"]), flush=True)
        print(f"HTTP classify of {args.points:,} points, {args.http_repeat} requests", flush=True)
        report["http"] = http_latency(c, first[1 % len(first)], args.http_repeat)
        print(json.dumps(report["http"]), flush=True)
        print(f"training: {args.train_clouds} labelled clouds of {args.points:,} points", flush=True)
        report["train"] = training_throughput(c, train, args.train_clouds, fleet.process.pid)
        print(json.dumps(report["train"]), flush=True)
        report["fleet_model"] = c.model_info()
    return report


#: what ``--against`` compares, run by run: (name, figure of a run's report), each lower the
#: better (training as seconds per million points, so that its ratio reads as the others')
AGAINST_FIGURES = (
    ("scan_p50_ms", lambda r: r["scan"]["p50_ms"]),
    ("scan_p99_ms", lambda r: r["scan"]["p99_ms"]),
    ("http_p50_ms", lambda r: r["http"]["p50_ms"]),
    ("train_seconds_per_million_points", lambda r: 1e6 / r["train"]["points_per_second"]),
)


def real_scans(data, points: int, seed: int = 0):
    """``(sensors, train cloud)`` of the data under ``data`` (the folder holding ``oakland3d/``
    and ``semantickitti-sample/``): ``{"am": [Oakland's am], "kitti": [the KITTI sample's
    scans]}``, each cut to ``points`` by an even sample, and Oakland's training cloud
    ``(points, labels)``; None where the data is not there."""
    import os

    from stacklsh.io import read_kitti
    from trainer.oakland import load_test, load_train, resolve_data_dir

    root = data or os.environ.get("STACKLSH_DATA")
    if not root:
        return None
    try:
        oakland = resolve_data_dir(root)
    except FileNotFoundError:
        return None
    kitti = sorted((Path(root) / "semantickitti-sample" / "sequences").glob("*/velodyne/*.bin"))
    rng = np.random.default_rng(seed)

    def cut(cloud):
        keep = np.sort(rng.choice(len(cloud), min(points, len(cloud)), replace=False))
        return np.ascontiguousarray(cloud[keep], dtype=np.float32)

    sensors = {"am": [cut(load_test(oakland).points)]}
    if kitti:
        sensors["kitti"] = [cut(read_kitti(p).points) for p in kitti]
    train = load_train(oakland)
    return sensors, (train.points, train.labels)


def against_revision(revision: str, tmp: Path, model_path: Path, scans, train, args) -> dict:
    """Whole fleet runs (:func:`fleet_run`) of this tree and of a checkout of ``revision``
    :func:`~bench.against.in_turns`, ``args.rounds`` rounds: each figure of
    :data:`AGAINST_FIGURES` as :func:`~bench.against.paired_figures`, every run's labelled
    scans, and every run's report."""
    runs = {"this": [], "revision": []}
    with revision_tree(revision) as (tree, commit):
        print(f"against {commit[:12]}: its fleet's kernels load from numba's cache, or compile in its fresh checkout first (minutes)", flush=True)
        for order in in_turns(args.rounds):
            for name in order:
                print(f"--- {name if name == 'this' else commit[:12]}, run {len(runs[name]) + 1} of {args.rounds}", flush=True)
                runs[name].append(fleet_run(tmp, model_path, scans, train, args, tree=tree if name == "revision" else ROOT,
                                            prefix=f"{name}{len(runs[name])}"))
    figures = {name: paired_figures([figure(r) for r in runs["this"]], [figure(r) for r in runs["revision"]], digits=2)
               for name, figure in AGAINST_FIGURES}
    labelled = {name: [f"{r['scan']['labelled']} of {r['scan']['published']}" for r in rs] for name, rs in runs.items()}
    # and every run's whole report (CPU by role, the model learned), in the order run
    return {"revision": commit, "rounds": args.rounds, "figures": figures, "labelled": labelled, "runs": runs}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_fleet", description=__doc__.split("\n\n")[0])
    parser.add_argument("--features", default=FLEET.features, choices=FEATURE_SETS, help="default: the fleet's, %(default)s")
    parser.add_argument("--bits", type=int, default=FLEET.bits)
    parser.add_argument("--folds", type=int, default=FLEET.folds, help="stacking folds of the model (default: the fleet's, %(default)s)")
    parser.add_argument("--online-replay", type=float, default=FLEET.params()["online_replay"],
                        help="the model's online_replay: the share of each labelled batch its code learners learn again from their past (default: %(default)s; "
                             "0 gives a model that a revision from before the replay reads)")
    parser.add_argument("--rate", type=float, default=10.0, help="scans per second (default: %(default)s)")
    parser.add_argument("--points", type=int, default=100_000, help="points per scan (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds of scans (default: %(default)s)")
    parser.add_argument("--http-repeat", type=int, default=10)
    parser.add_argument("--train-clouds", type=int, default=10)
    parser.add_argument("--hashers", type=int, default=2, help="hashers of the fleet (default: %(default)s)")
    parser.add_argument("--data", help="the folder holding oakland3d/ and semantickitti-sample/ (default: STACKLSH_DATA, which make sets); synthetic streets without it")
    parser.add_argument("--against", metavar="REV",
                        help="then run the fleet of this tree and of a checkout of this git revision (e.g. HEAD~1) in turns, "
                             "--rounds rounds: medians and paired ratios of the latencies and of training (see bench.against)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of --against, each tree's fleet once a round (default: %(default)s)")
    parser.add_argument("--out", default="bench_fleet.json")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")

    report = {"features": args.features, "bits": args.bits, "folds": args.folds, "online_replay": args.online_replay, "hashers": args.hashers}
    real = real_scans(args.data, args.points)
    with tempfile.TemporaryDirectory() as tmp:
        model = model_for(FLEET.method, args.bits, args.features, folds=args.folds, online_replay=args.online_replay)
        if real is not None:
            sensors, oakland_train = real
            print(f"training a {args.features} b={args.bits} model with {args.folds} folds on Oakland's training cloud for the fleet to start from; "
                  f"sensors {', '.join(f'{k} ({len(v)} scans)' for k, v in sensors.items())}", flush=True)
            model.fit(*oakland_train)
        else:
            print(f"no data: training a {args.features} b={args.bits} model with {args.folds} folds on a synthetic street; one sensor of synthetic streets", flush=True)
            model.fit(*street_scene(40_000, seed=1))
            sensors = {"street": [street_scene(args.points, seed=50 + i)[0] for i in range(4)]}
        report["scans"] = "real" if real is not None else "synthetic"
        model_path = Path(tmp) / "bench.slh"
        save_model(model, model_path)
        # the labelled clouds learned for the training figure: fully labelled synthetic streets
        # (the scans' sensors have no labels of the model's classes)
        train = [street_scene(args.points, seed=80 + i) for i in range(4)]
        probe = next(iter(sensors.values()))[0]
        # what two cores give over one, before the fleets and after them: the host's share of
        # the figures (2 where the cores are free)
        report["two_cores"] = {"before": core_scaling(model, probe)}
        report.update(fleet_run(Path(tmp), model_path, sensors, train, args))
        if args.against:
            report["against"] = against_revision(args.against, Path(tmp), model_path, sensors, train, args)
    report["two_cores"]["after"] = core_scaling(model, probe)
    # the sensor-rate floors: two sensors' scans labelled live, learning at 250k points/s
    floors = {"no_scan_dropped": report["scan"]["dropped"] == 0, "scan_p99_ms<=150": (report["scan"]["p99_ms"] or 1e9) <= 150,
              "scan_p50_ms<=60": (report["scan"]["p50_ms"] or 1e9) <= 60,
              "http_p50_ms<=50": (report["http"]["p50_ms"] or 1e9) <= 50, "train>=250k/s": report["train"]["points_per_second"] >= 250_000}
    report["floors"] = floors
    Path(args.out).write_text(json.dumps(report, indent=2))
    if "against" in report:
        against = report["against"]
        print(f"against {against['revision'][:12]}, {against['rounds']} rounds in turns (ratio: this tree / the revision, median of the rounds'):")
        for name, f in against["figures"].items():
            print(f"  {name:<34}{f['median']:9.2f} against {f['revision_median']:9.2f}, ratio {f['ratio_median']:.3f}")
        print(f"  scans labelled: {against['labelled']}")
    for name, f in report["scan"]["sensors"].items():
        print(f"sensor {name}: {f['labelled']} of {f['published']} labelled, p50 {f['p50_ms']} ms, p99 {f['p99_ms']} ms, {f['out_of_order']} out of order")
    cores = report["two_cores"]
    print(f"two cores against one (2 on two free cores): {cores['before']['speedup']:.2f} before the fleets, {cores['after']['speedup']:.2f} after")
    print(f"floors: {floors}\nreport written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
