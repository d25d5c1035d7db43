"""Chaos: a fleet that is killed process by process while it labels scans and learns.

    python -m bench.chaos [--seconds 120] [--scan-hz 10] [--train-hz 1] [--kill-every 10]
                            [--data DIR] [--no-baseline] [--sensor-configs] [--out chaos.json]
    python -m bench.chaos --soak [--seconds 600] [--warmup-s 60] [--out soak.json]
    python -m bench.chaos --hang [--hang-s 20] [--scan-hz 4] [--out hang.json]
    python -m bench.chaos --restart-cost [--out restarts.json]

A local fleet (`stacklsh up`, the fleet's default model, two hashers) labels scans of
``--scan-points`` points published at ``--scan-hz`` Hz and learns labelled clouds sent at
``--train-hz`` Hz (``FleetClient.train``: acknowledged by the training log, retried with the
same frame and seq until it is), while every ``--kill-every`` s a random process of the
fleet (the router, a hasher, a code shard, the context learner, the training log or the
gateway, every role in turn in a shuffled order) is SIGKILLed; the supervisor brings it back. The scans are Oakland's test cloud
(part3_am) when the data is found, cut to ``--scan-points``, the labelled clouds tiles of its
training cloud; else synthetic streets.

At the end, with the kills stopped, the fleet is given time to catch up, then:

- labelled points acknowledged (the training log) against labelled points learned (the
  global learner counts each labelled row it learns): equal when nothing was lost or
  learned twice, and every learner's lag 0;
- each recovery: from a kill to the first scan sent after it that comes back labelled;
- scans answered (any status) and labelled, of those sent;
- the final model's overall accuracy on the test cloud, against a run without faults
  (``--no-baseline`` skips that run).

``--sensor-configs``: the scans are put by two sensors side by side, each its own Zenoh
session (:class:`SensorClient`): one on Zenoh's default client config, one on
``deploy/zenoh/sensor.json5`` (the README's), each at ``--scan-hz``; each sensor's figures
(answered, recoveries, those after a router kill) come under ``sensors``.

``--hang``: no kills and no baseline; a code shard, a hasher and the training log are each
stopped (SIGSTOP) for ``--hang-s`` s in turn, then continued (SIGCONT), ``--settle-s`` s
apart, while scans and labelled clouds come. For each stop: the scans sent in its first
second and in the rest of it, answered (any status) and how late; when ``GET /v1/model``'s
``workers`` first reported the stopped process (silent or gone); and, at the end, whether
every acknowledged point was learned and whether any process of the fleet was restarted.

``--restart-cost``: no load; a fleet started with its processes forked from the supervisor
(``stacklsh up``'s default, worker.supervisor.Preloaded) and one with each a fresh interpreter
(``--no-preload``), side by side: the seconds from ``stacklsh up`` to its gateway's
``/healthz``, and for each role one process SIGKILLed and the CPU seconds its successor uses in
its first ``--window-s`` s (what a restart takes from the others' cores).

``--no-preload``: the fleet of any run starts each process as a fresh interpreter.

``--soak``: no kills and no baseline; the resident memory of every process of the fleet
(VmRSS) is sampled every 5 s, and its growth from the end of ``--warmup-s`` to the end of
the run is reported.

Figures are printed and written as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.bench_inference import core_scaling
from bench.rigs import child_pids, cpu_seconds, role_of, rss_bytes, wait_until
from worker.client import FleetClient, NotSent, strips
from worker.localfleet import running_fleet
from worker.trainlog import NotAcknowledged

#: the processes a kill picks from, by role_of (a code shard is any "learner")
VICTIMS = ("router", "hasher", "learner", "learner-context", "trainlog", "gateway")
#: what --hang stops, in turn, by role_of: a code shard, a hasher, the training log
HUNG = ("learner", "hasher", "trainlog")


def workload(data_dir, scan_points: int, seed: int = 0):
    """``(scan points, labelled tiles [(points, labels)], test (points, labels) or None)``."""
    from trainer.oakland import load_test, load_train, resolve_data_dir

    try:
        found = resolve_data_dir(data_dir)
    except FileNotFoundError as exc:
        found = None
        # said, not silent: these figures are not the documented ones (docs/BENCHMARKS.md)
        print(f"{exc}: synthetic streets instead", file=sys.stderr, flush=True)
    if found is not None:
        train, test = load_train(found), load_test(found)
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(len(test.points), min(scan_points, len(test.points)), replace=False))
        scan = test.points[keep].astype(np.float32)
        clouds = [(p.astype(np.float32), lab) for p, lab in strips(train.points, train.labels, 24)]
        return scan, clouds, (test.points.astype(np.float32), test.labels)
    from stacklsh.synthetic import street_scene

    scan, _ = street_scene(scan_points, seed=seed + 1)
    clouds = [street_scene(20_000, seed=seed + 10 + i) for i in range(16)]
    test = street_scene(50_000, seed=seed + 99)
    return scan.astype(np.float32), clouds, test


class Run:
    """One run: scans, labelled clouds and (with ``kill_every``) kills, on one fleet."""

    def __init__(self, fleet, scan, clouds, *, seconds: float, scan_hz: float, train_hz: float, kill_every: float | None, seed: int, scanners=None,
                 hang_s: float | None = None, settle_s: float = 5.0):
        self.fleet, self.client = fleet, fleet.client
        self.scanners = scanners or {"chaos": fleet.client}  # who puts the scans, by the frame they put them as
        self.scan, self.clouds = scan, clouds
        self.seconds, self.scan_hz, self.train_hz, self.kill_every = seconds, scan_hz, train_hz, kill_every
        self.rng = random.Random(seed)
        self.sent: dict[str, dict[int, float]] = {name: {} for name in self.scanners}  # scanner -> scan seq -> when it left (perf_counter)
        self.retries = 0
        self.kills: list[dict] = []
        self.hang_s, self.settle_s = hang_s, settle_s
        self.stops: list[dict] = []
        self.stop = threading.Event()

    def _scans(self) -> None:
        period, seq, t0 = 1.0 / self.scan_hz, 0, time.monotonic()
        scanners = list(self.scanners.items())
        while not self.stop.is_set():
            # the sensors take turns going first: a scan put first reaches a busy hasher's queue first
            for name, scanner in scanners[seq % len(scanners):] + scanners[:seq % len(scanners)]:
                try:
                    self.sent[name][seq] = scanner.scan(name, seq, self.scan, sensor=name)
                except NotSent:  # the router is away: the sensor tried, the client said it could not send
                    self.sent[name][seq] = time.perf_counter()
                except Exception:  # noqa: BLE001 - a session cut by the router's death fails in Zenoh's own ways: not counted
                    pass
            seq += 1
            time.sleep(max(0.0, t0 + seq * period - time.monotonic()))

    def _trains(self) -> None:
        period, i, t0 = 1.0 / self.train_hz, 0, time.monotonic()
        while not self.stop.is_set():
            points, labels = self.clouds[i % len(self.clouds)]
            while not self.stop.is_set():  # until acknowledged: a retry of the same frame and seq is learned once
                try:
                    self.client.train("chaos-train", i, points, labels, timeout=5.0)
                    break
                except NotAcknowledged:  # the log is down, or the router: the same cloud again
                    self.retries += 1
                    time.sleep(0.5)
                except Exception:  # noqa: BLE001 - a session cut by the router's death fails in Zenoh's own ways
                    self.retries += 1
                    time.sleep(0.5)
            i += 1
            time.sleep(max(0.0, t0 + i * period - time.monotonic()))

    def _kills(self) -> None:
        # every role in turn, in a shuffled order each round: each is killed about as often
        order: list[str] = []
        while not self.stop.wait(self.kill_every):
            if not order:
                order = self.rng.sample(VICTIMS, len(VICTIMS))
            pids = {p: role_of(p) for p in child_pids(self.fleet.process.pid)}
            role = order.pop()
            chosen = [p for p, r in pids.items() if r == role]
            if not chosen:
                continue
            pid = self.rng.choice(chosen)
            at = time.perf_counter()
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            self.kills.append({"role": role, "pid": pid, "at": at})

    def _stops(self) -> None:
        """Each role of HUNG stopped for ``hang_s`` in turn, ``settle_s`` apart; while one is
        stopped, ``GET /v1/model`` is asked twice a second whether it reports it."""
        for role in HUNG:
            if self.stop.wait(self.settle_s):
                return
            chosen = sorted(p for p in child_pids(self.fleet.process.pid) if role_of(p) == role)
            if not chosen:
                continue
            pid = self.rng.choice(chosen)
            stopped = {"role": role, "pid": pid, "at": time.perf_counter(), "reported_s": None, "reported_as": None}
            os.kill(pid, signal.SIGSTOP)
            self.stops.append(stopped)
            try:
                while (left := stopped["at"] + self.hang_s - time.perf_counter()) > 0:
                    if stopped["reported_s"] is None:
                        with contextlib.suppress(RuntimeError, OSError):
                            worker = next((w for w in (self.client.model_info().get("workers") or {}).values() if w.get("pid") == pid), None)
                            if worker is not None and worker["state"] != "answering":
                                stopped["reported_s"], stopped["reported_as"] = time.perf_counter() - stopped["at"], worker["state"]
                    time.sleep(min(0.5, max(0.0, left)))
            finally:
                os.kill(pid, signal.SIGCONT)
                stopped["continued"] = time.perf_counter()

    def go(self) -> None:
        threads = [threading.Thread(target=self._scans, daemon=True), threading.Thread(target=self._trains, daemon=True)]
        if self.kill_every:
            threads.append(threading.Thread(target=self._kills, daemon=True))
        if self.hang_s:
            threads.append(threading.Thread(target=self._stops, daemon=True))
        for t in threads:
            t.start()
        time.sleep(self.seconds)
        self.stop.set()
        for t in threads:
            t.join(30)

    def answers(self, wait_s: float = 10.0) -> dict[str, dict[int, tuple[str, float, float]]]:
        """Every scan's answer, by scanner: seq -> (status, arrival perf_counter, seconds it
        spent at the hasher that answered it, from its arrival there)."""
        deadline = time.monotonic() + wait_s
        out = {name: {} for name in self.scanners}
        for name, scanner in self.scanners.items():
            for seq in sorted(self.sent[name]):
                got = scanner.labels(name, seq, timeout=max(0.0, deadline - time.monotonic()))
                if got is not None:
                    doc, arrived_perf = got
                    out[name][seq] = (doc.get("status", "labelled"), arrived_perf, doc.get("latency_ms", 0.0) / 1000.0)
        return out


def recoveries(kills, sent: dict[int, float], answered: dict[int, tuple[str, float, float]], run_of: int = 5) -> list[dict]:
    """From each kill, the time until labels flow again: to the first scan sent after it that
    starts a run of ``run_of`` scans all labelled (one of two hashers alone would answer
    only half of them)."""
    order = sorted((t, seq) for seq, t in sent.items())
    labelled = [answered.get(seq, ("", 0))[0] == "labelled" for _, seq in order]
    out = []
    for k in kills:
        start = next((i for i, (t, _) in enumerate(order) if t >= k["at"]), len(order))
        back = next((i for i in range(start, len(order) - run_of + 1) if all(labelled[i:i + run_of])), None)
        out.append({"role": k["role"], "recovery_s": None if back is None else order[back][0] - k["at"]})
    return out


def stop_figures(stops, sent: dict[int, float], answered: dict[int, tuple[str, float, float]], grace_s: float = 1.0) -> list[dict]:
    """For each stop: the scans sent in its first ``grace_s`` and in the rest of it (until
    the process was continued), how many of each were answered (any status) and how, and
    the latest answer of the rest (seconds from sending), with the part of it spent at the
    hasher (the rest is the bus's and the gateway's)."""
    out = []
    for s in stops:
        first = [seq for seq, t in sent.items() if s["at"] <= t < s["at"] + grace_s]
        rest = [seq for seq, t in sent.items() if s["at"] + grace_s <= t < s["continued"]]
        statuses: dict[str, int] = {}
        for seq in rest:
            status = answered[seq][0] if seq in answered else "unanswered"
            statuses[status] = statuses.get(status, 0) + 1
        waits = [(answered[seq][1] - sent[seq], answered[seq][2], answered[seq][0]) for seq in rest if seq in answered]
        latest = max(waits, default=None)
        out.append({
            "role": s["role"], "stopped_s": s["continued"] - s["at"], "reported_s": s["reported_s"], "reported_as": s["reported_as"],
            "first_second_sent": len(first), "first_second_answered": sum(seq in answered for seq in first),
            "sent": len(rest), "answered": len(waits), "answered_share": len(waits) / max(1, len(rest)), "statuses": statuses,
            "latest_answer_s": None if latest is None else latest[0],
            "latest_answer_at_hasher_s": None if latest is None else latest[1], "latest_answer_status": None if latest is None else latest[2],
        })
    return out


def accuracy(client, test) -> float | None:
    from stacklsh.codec import decode_array, unpack
    from worker.messages import encode_cloud

    if test is None:
        return None
    points, labels = test
    status, body = client.post("/v1/classify", encode_cloud("test", 1, points), "application/msgpack", accept="application/msgpack", timeout=300)
    if status != 200:
        return None
    got = decode_array(unpack(body)["labels"], "labels")
    known = labels != 255
    return float((got[known] == labels[known]).mean())


def caught_up(client, timeout: float) -> dict:
    """``/v1/model`` once every learner has learned every acknowledged point (or at the timeout)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            info = client.model_info()
            lag = info.get("learners") or {}
            if lag and all(v["points_behind"] == 0 and v["reported"] for v in lag.values()):
                return info
        except (RuntimeError, OSError):
            info = {}
        if time.monotonic() > deadline:
            return info
        time.sleep(1.0)


def scanner_figures(kills, sent: dict[int, float], answered: dict[int, tuple[str, float, float]]) -> dict:
    """One scanner's scans: sent, answered (any status) and how, and each kill's recovery."""
    statuses: dict[str, int] = {}
    for status, *_ in answered.values():
        statuses[status] = statuses.get(status, 0) + 1
    rec = recoveries(kills, sent, answered)
    return {
        # sent: those the client refused to send (NotSent: no router) too
        "scans_sent": len(sent), "scans_answered": len(answered), "scans_answered_share": len(answered) / max(1, len(sent)), "statuses": statuses,
        "kills": rec, "worst_recovery_s": max((r["recovery_s"] for r in rec if r["recovery_s"] is not None), default=None),
        "unrecovered": sum(1 for r in rec if r["recovery_s"] is None),
    }


class SensorClient(FleetClient):
    """A scan client whose Zenoh session is a sensor's own: opened from ``config_file`` as the
    file has it (None: Zenoh's defaults), only its mode, endpoint and multicast set, where
    :class:`FleetClient` adds the fleet's own retry."""

    def __init__(self, connect: str, prefix: str, config_file: str | None):
        super().__init__(connect, prefix)
        self.config_file = config_file

    def __enter__(self) -> SensorClient:
        import zenoh

        cfg = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        cfg.insert_json5("mode", json.dumps("client"))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/endpoints", json.dumps([self.connect]))
        self.session = zenoh.open(cfg)
        self._sub = self.session.declare_subscriber(self.keys.labels("**"), self._on_labels)
        return self


#: the sensors of ``--sensor-configs``: a scanner name and its Zenoh config file (None: Zenoh's defaults)
SENSOR_CONFIGS = {"zenoh-default": None, "documented": str(Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "sensor.json5")}


def host_probe_model(clouds):
    """The fleet's configuration fitted on the labelled clouds, for :func:`core_scaling`."""
    from stacklsh.configs import FLEET
    from stacklsh.stacked import StackedLSH

    points = np.concatenate([p for p, _ in clouds])
    labels = np.concatenate([lab for _, lab in clouds])
    return StackedLSH(**FLEET.params()).fit(points, labels)


def fleet_env(args) -> dict:
    """The environment of the fleet of a run: ``--no-preload`` starts each process afresh."""
    return {"STACKLSH_PRELOAD": "false"} if args.no_preload else {}


#: the roles ``--restart-cost`` kills, one process each
RESTARTED = ("router", "learner", "learner-context", "trainlog", "hasher", "gateway")


def restart_cost(window_s: float = 6.0) -> dict:
    """``--restart-cost``: a fleet of forked processes and one of fresh interpreters, side by side."""
    out = {}
    for preload in (True, False):
        with tempfile.TemporaryDirectory(prefix="stacklsh-restart-") as tmp:
            began = time.monotonic()
            env = {} if preload else {"STACKLSH_PRELOAD": "false"}
            with running_fleet(Path(tmp), "restart", features=None, bits=None, hashers=2, shards=2, timeout=120, env=env) as fleet:
                up_s = time.monotonic() - began
                roles = {}
                for role in RESTARTED:
                    before = child_pids(fleet.process.pid)
                    os.kill(min(p for p in before if role_of(p) == role), signal.SIGKILL)
                    killed = time.monotonic()
                    successor = wait_until(lambda: next((p for p in child_pids(fleet.process.pid) - before if role_of(p) == role), None),  # noqa: B023
                                           f"a new {role}", timeout=60, poll_s=0.01)
                    started_s = time.monotonic() - killed
                    time.sleep(max(0.0, killed + started_s + window_s - time.monotonic()))  # the measuring window
                    roles[role] = {"started_after_s": started_s, "cpu_s": cpu_seconds(successor)}
            out["preloaded" if preload else "programs"] = {"up_s": up_s, "roles": roles}
    out["window_s"] = window_s
    return out


def one_run(args, scan, clouds, test, *, faults: bool) -> dict:
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="stacklsh-chaos-"))
        fleet = stack.enter_context(running_fleet(Path(tmp), "chaos", features=None, bits=None, hashers=2, shards=2, timeout=120, env=fleet_env(args)))
        c = fleet.client
        scanners = None
        if args.sensor_configs:  # each sensor on its own session, the same scans side by side
            scanners = {name: stack.enter_context(SensorClient(c.connect, c.keys.prefix, path)) for name, path in SENSOR_CONFIGS.items()}
        # warm: a first labelled cloud learned and a scan labelled before the clock starts
        c.train("chaos-warm", 0, *clouds[0])
        c.wait_for(lambda: c.model_info()["points_learned"] > 0, 120, "the first cloud learned")
        run = Run(fleet, scan, clouds, seconds=args.seconds, scan_hz=args.scan_hz, train_hz=args.train_hz,
                  kill_every=args.kill_every if faults else None, seed=args.seed, scanners=scanners)
        run.go()
        answered = run.answers()
        info = caught_up(c, args.catch_up_s)
        acknowledged = info.get("points_acknowledged")
        learned = info.get("points_learned")
        by_scanner = {name: {**scanner_figures(run.kills, run.sent[name], answered[name]), "scans_not_sent": scanner.unsent}
                      for name, scanner in run.scanners.items()}
        doc = {
            "faults": faults, "seconds": args.seconds, **next(iter(by_scanner.values())),
            "points_acknowledged": acknowledged, "points_learned": learned,
            "learned_equals_acknowledged": acknowledged is not None and learned == acknowledged,
            "learners": info.get("learners"), "train_retries": run.retries,
            "accuracy": accuracy(c, test),
        }
        if scanners:
            doc["sensors"] = by_scanner
        return doc


def hang_run(scan, clouds, *, hang_s: float = 20.0, settle_s: float = 5.0, scan_hz: float = 4.0, train_hz: float = 1.0, catch_up_s: float = 120.0, seed: int = 0,
             env: dict | None = None) -> dict:
    """A fleet (two hashers, two code shards) whose processes of HUNG are stopped in turn
    while it labels scans and learns: :func:`stop_figures` of each stop, and what it learned."""
    with tempfile.TemporaryDirectory(prefix="stacklsh-hang-") as tmp, running_fleet(Path(tmp), "hang", features=None, bits=None, hashers=2, shards=2, timeout=120, env=env) as fleet:
        c = fleet.client
        c.train("hang-warm", 0, *clouds[0])
        c.wait_for(lambda: c.model_info()["points_learned"] > 0, 120, "the first cloud learned")
        processes = child_pids(fleet.process.pid)
        run = Run(fleet, scan, clouds, seconds=len(HUNG) * (settle_s + hang_s) + settle_s, scan_hz=scan_hz, train_hz=train_hz, kill_every=None,
                  seed=seed, hang_s=hang_s, settle_s=settle_s)
        run.go()
        answered = run.answers()
        info = caught_up(c, catch_up_s)
        restarts = fleet.log_path.read_text(errors="replace").count("; restarting in ")
        return {
            "hang_s": hang_s, "scan_hz": scan_hz, "train_hz": train_hz, "scan_points": len(scan),
            "stops": stop_figures(run.stops, run.sent["chaos"], answered["chaos"]),
            "scans_sent": len(run.sent["chaos"]), "scans_answered": len(answered["chaos"]),
            "points_acknowledged": info.get("points_acknowledged"), "points_learned": info.get("points_learned"),
            "learned_equals_acknowledged": info.get("points_acknowledged") is not None and info.get("points_learned") == info.get("points_acknowledged"),
            "learners": info.get("learners"), "train_retries": run.retries,
            "restarts": restarts, "same_processes": child_pids(fleet.process.pid) == processes,
        }


def soak(args, scan, clouds) -> dict:
    """Scans and labelled clouds with no faults, every process's memory sampled."""
    with tempfile.TemporaryDirectory(prefix="stacklsh-soak-") as tmp, running_fleet(Path(tmp), "soak", features=None, bits=None, hashers=2, shards=2, timeout=120, env=fleet_env(args)) as fleet:
        c = fleet.client
        c.train("soak-warm", 0, *clouds[0])
        c.wait_for(lambda: c.model_info()["points_learned"] > 0, 120, "the first cloud learned")
        run = Run(fleet, scan, clouds, seconds=args.seconds, scan_hz=args.scan_hz, train_hz=args.train_hz, kill_every=None, seed=args.seed)
        samples: list[tuple[float, dict[int, int]]] = []
        roles = {p: role_of(p) for p in child_pids(fleet.process.pid)}

        def sample():
            t0 = time.monotonic()
            while not run.stop.wait(5.0):
                samples.append((time.monotonic() - t0, {p: rss_bytes(p) for p in roles}))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        run.go()
        sampler.join(10)
        answered = run.answers()
        warm = next((s for t, s in samples if t >= args.warmup_s), samples[0][1] if samples else {})
        end = samples[-1][1] if samples else {}
        processes = []
        for pid, role in sorted(roles.items(), key=lambda kv: kv[1]):
            a, b = warm.get(pid, 0), end.get(pid, 0)
            peak = max((s.get(pid, 0) for _, s in samples), default=0)
            processes.append({"role": role, "pid": pid, "rss_after_warmup_bytes": a, "rss_end_bytes": b, "rss_peak_bytes": peak,
                              "growth": (b - a) / a if a else None})
        return {"seconds": args.seconds, "warmup_s": args.warmup_s, "scans_sent": len(run.sent["chaos"]), "scans_answered": len(answered["chaos"]),
                "processes": processes, "worst_growth": max((p["growth"] for p in processes if p["growth"] is not None), default=None),
                "samples": [{"t": t, "rss": {str(p): v for p, v in s.items()}} for t, s in samples]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.chaos", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--scan-hz", type=float, default=10.0)
    parser.add_argument("--scan-points", type=int, default=100_000)
    parser.add_argument("--train-hz", type=float, default=1.0)
    parser.add_argument("--kill-every", type=float, default=10.0)
    parser.add_argument("--catch-up-s", type=float, default=120.0, help="how long the fleet may take to learn what it lacks once the kills stop")
    parser.add_argument("--data", help="the folder holding oakland3d/ (default: STACKLSH_DATA, which make sets to ../shared/data); synthetic streets without it")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-baseline", action="store_true", help="skip the run without faults")
    parser.add_argument("--soak", action="store_true", help="no faults: every process's memory over the run (default --seconds 600)")
    parser.add_argument("--warmup-s", type=float, default=60.0, help="with --soak: memory growth is measured from here")
    parser.add_argument("--hang", action="store_true", help="no kills: a code shard, a hasher and the training log each stopped (SIGSTOP) for --hang-s in turn")
    parser.add_argument("--hang-s", type=float, default=20.0, help="with --hang: how long each stays stopped")
    parser.add_argument("--settle-s", type=float, default=5.0, help="with --hang: the time before each stop and after the last")
    parser.add_argument("--sensor-configs", action="store_true",
                        help="put the scans from two sensors side by side, one on Zenoh's default client config and one on deploy/zenoh/sensor.json5 (each at --scan-hz)")
    parser.add_argument("--restart-cost", action="store_true", help="no load: the start of a fleet and of each role's restarted process, forked and as programs, side by side")
    parser.add_argument("--window-s", type=float, default=6.0, help="with --restart-cost: the CPU of a restarted process is counted over its first WINDOW_S s")
    parser.add_argument("--no-preload", action="store_true", help="the fleet starts each process as a fresh interpreter (stacklsh up --no-preload)")
    parser.add_argument("--out", help="write the figures as JSON here")
    args = parser.parse_args(argv)
    if args.restart_cost:
        doc = restart_cost(args.window_s)
        for name in ("preloaded", "programs"):
            r = doc[name]
            print(f"{name}: up in {r['up_s']:.2f} s; restarted, CPU in its first {args.window_s:g} s: "
                  + ", ".join(f"{role} {v['cpu_s']:.2f} s" for role, v in r["roles"].items()))
        if args.out:
            Path(args.out).write_text(json.dumps(doc, indent=2))
        return 0
    scan, clouds, test = workload(args.data, args.scan_points, args.seed)
    if args.soak:
        if "--seconds" not in (argv if argv is not None else sys.argv[1:]):
            args.seconds = 600.0
        doc = soak(args, scan, clouds)
        print(f"soak: {doc['seconds']:.0f} s, {doc['scans_answered']}/{doc['scans_sent']} scans answered; memory from {doc['warmup_s']:.0f} s to the end:")
        for p in doc["processes"]:
            growth = "-" if p["growth"] is None else f"{p['growth']:+.1%}"
            print(f"  {p['role']:16s} {p['rss_after_warmup_bytes'] / 2**20:7.0f} MiB -> {p['rss_end_bytes'] / 2**20:7.0f} MiB ({growth}), peak {p['rss_peak_bytes'] / 2**20:.0f} MiB")
        if args.out:
            Path(args.out).write_text(json.dumps(doc, indent=2))
        return 0
    if args.hang:
        if "--scan-hz" not in (argv if argv is not None else sys.argv[1:]):
            args.scan_hz = 4.0
        doc = hang_run(scan, clouds, hang_s=args.hang_s, settle_s=args.settle_s, scan_hz=args.scan_hz, train_hz=args.train_hz, catch_up_s=args.catch_up_s, seed=args.seed,
                       env=fleet_env(args))
        print(f"hang: {doc['scan_points']:,}-point scans at {doc['scan_hz']:g} Hz, each process stopped {doc['hang_s']:g} s; "
              f"acknowledged {doc['points_acknowledged']} learned {doc['points_learned']} (equal: {doc['learned_equals_acknowledged']}), "
              f"restarts {doc['restarts']}, the same processes: {doc['same_processes']}")
        for s in doc["stops"]:
            late = "-" if s["latest_answer_s"] is None else f"{s['latest_answer_s']:.2f} s ({s['latest_answer_status']}, {s['latest_answer_at_hasher_s']:.2f} s of it at the hasher)"
            reported = "never" if s["reported_s"] is None else f"{s['reported_as']} after {s['reported_s']:.1f} s"
            print(f"  {s['role']:9s} stopped {s['stopped_s']:.1f} s: first second {s['first_second_answered']}/{s['first_second_sent']} answered; "
                  f"then {s['answered']}/{s['sent']} ({s['answered_share']:.1%}; {s['statuses']}), latest answer {late}; reported {reported}")
        if args.out:
            Path(args.out).write_text(json.dumps(doc, indent=2))
        return 0
    # what two cores gave over one before the runs and after them, as bench.bench_fleet
    # reports it: a run on a host whose other tenants took a core is no figure of the code
    model = host_probe_model(clouds)
    cores = {"before": core_scaling(model, scan)}
    runs = {"chaos": one_run(args, scan, clouds, test, faults=True)}
    if not args.no_baseline:
        runs["baseline"] = one_run(args, scan, clouds, test, faults=False)
    cores["after"] = core_scaling(model, scan)
    for name, r in runs.items():
        worst = "-" if r["worst_recovery_s"] is None else f"{r['worst_recovery_s']:.2f} s"
        print(f"{name}: {r['scans_answered']}/{r['scans_sent']} scans answered ({r['scans_answered_share']:.1%}; {r['statuses']}), "
              f"acknowledged {r['points_acknowledged']} learned {r['points_learned']} (equal: {r['learned_equals_acknowledged']}), "
              f"{len(r['kills'])} kills, worst recovery {worst}, {r['unrecovered']} unrecovered, retries {r['train_retries']}, "
              f"accuracy {r['accuracy']}")
        for k in r["kills"]:
            print(f"  killed {k['role']}: labels again after {k['recovery_s']}")
        for sensor, f in r.get("sensors", {}).items():
            worst = "-" if f["worst_recovery_s"] is None else f"{f['worst_recovery_s']:.2f} s"
            router = [k["recovery_s"] for k in f["kills"] if k["role"] == "router"]
            print(f"  sensor {sensor}: {f['scans_answered']}/{f['scans_sent']} answered ({f['scans_answered_share']:.1%}; {f['statuses']}; "
                  f"{f['scans_not_sent']} refused by the client, no router), "
                  f"worst recovery {worst}, after router kills {router}, {f['unrecovered']} unrecovered")
    if "baseline" in runs and runs["chaos"]["accuracy"] is not None and runs["baseline"]["accuracy"] is not None:
        runs["accuracy_gap"] = runs["baseline"]["accuracy"] - runs["chaos"]["accuracy"]
        print(f"accuracy: {runs['chaos']['accuracy']:.4f} with faults, {runs['baseline']['accuracy']:.4f} without ({runs['accuracy_gap']:+.4f})")
    runs["two_cores"] = cores
    print(f"two cores against one (2 on two free cores): {cores['before']['speedup']:.2f} before the runs, {cores['after']['speedup']:.2f} after; "
          f"one single-threaded labelling of the scan alone {cores['before']['one_alone_seconds']:.3f} s, then {cores['after']['one_alone_seconds']:.3f} s")
    if args.out:
        Path(args.out).write_text(json.dumps(runs, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
