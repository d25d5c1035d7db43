"""Inference speed: points/s of each stage and of the whole inference, on Oakland clouds.

    python -m bench.bench_inference --data DIR [--model model.slh] [--out bench.json] [--against REV]

Trains the best configuration (or loads ``--model``), then times, on the am cloud and on the
seven part3 clouds one after another (and the whole ``predict`` of each scan of the
SemanticKITTI sample, a spinning scanner's 125k points, when ``--kitti`` or
``$STACKLSH_DATA/semantickitti-sample`` has it: the same model, timed, not scored): features (spin images, eigen and column features),
hashing, local scores, context, the final classifier, and the whole ``predict`` call. JIT
warm-up (the first call in a fresh process, kernels compiled or loaded from numba's cache) and
peak memory are reported apart, and what two cores give here over one (two single-threaded
``predict`` calls at once against one alone: every figure of a 2-core host is read with it).
Then the command as a user runs it, each run a fresh process (start, imports, model load,
read, label, write): ``stacklsh classify`` of the am cloud and of the seven part3 clouds
concatenated, as binary PLY files, its wall time and peak memory.
Each figure is the best of ``--repeat`` runs: this machine is shared, and the best run is the
least disturbed one. The report ends with the floors, met or not: 2M points/s over the seven
clouds, and the command's 300 MiB peak, 0.8 s (am) and 1.0 s (part3).

A change is measured with ``--against REV``: the seven clouds' inference and the command are
then also timed by a checkout of ``REV`` (the commit before, say), in turns with this tree for
``--rounds`` rounds, and reported as medians and the median of the rounds' ratios
(:mod:`bench.against`). On a machine whose speed drifts, best-of figures of two runs rank
two trees at random; ratios of runs in turns do not.
"""

from __future__ import annotations

import argparse
import compileall
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from bench.against import ROOT, PredictWorker, paired_rounds, revision_tree
from stacklsh.features import (
    column_features,
    eigen_features,
    spin_images,
)
from stacklsh.featureset import FEATURE_SETS


def _best(fn, repeat):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def core_scaling(model, points, repeat=3) -> dict:
    """What two cores give here over one: a single-threaded ``predict`` of ``points`` alone, and
    two at once (two threads, one kernel thread each), best of ``repeat``. ``speedup`` is the
    points labelled a second by the two against the one: 2 where the cores are free and
    independent, less where they share a physical core or the host is busy."""
    import threading

    def single():
        numba.set_num_threads(1)  # this thread's kernels only
        model.predict(points)

    model.predict(points)  # kernels loaded and the arenas grown before any run is timed
    alone, together = float("inf"), float("inf")
    for _ in range(repeat):
        thread = threading.Thread(target=single)
        t0 = time.perf_counter()
        thread.start()
        thread.join()
        alone = min(alone, time.perf_counter() - t0)
        pair = [threading.Thread(target=single) for _ in range(2)]
        t0 = time.perf_counter()
        for t in pair:
            t.start()
        for t in pair:
            t.join()
        together = min(together, time.perf_counter() - t0)
    return {"one_alone_seconds": round(alone, 4), "two_together_seconds": round(together, 4), "speedup": round(2 * alone / together, 3)}


def stage_times(model, points, repeat=3) -> dict:
    """Seconds of each inference stage on one cloud (best of ``repeat``), and of ``predict``."""
    config = model.feature_config()
    pts = np.asarray(points, np.float64)
    pts = pts - pts.mean(axis=0)
    t = {}
    for spin in config.spins:
        t[f"spin_image_{spin.radius:g}m"], _ = _best(lambda: spin_images(pts, spin), repeat)
    if config.eigen_scales:
        t["eigen_features"], _ = _best(lambda: [eigen_features(pts, s) for s in config.eigen_scales], repeat)
    if config.column_cells:
        t["column_features"], _ = _best(lambda: [column_features(pts, c) for c in config.column_cells], repeat)
    t["features_total"], (F, _) = _best(lambda: model.compute_features(points), repeat)
    t["scale"], Xs = _best(lambda: model._scaled(F), repeat)
    t["hash"], codes = _best(lambda: model._codes(Xs), repeat)
    slots = model.slot_of_code_[codes]
    t["local"], scores = _best(lambda: model.table_.scores(Xs, slots), repeat)
    if hasattr(model.table_, "fused_scores"):  # what predict runs: scaling, hash and local in one pass
        inv = (1.0 / model.feature_scale_).astype(np.float32)
        t["fused_scale_hash_local"], _ = _best(
            lambda: model.table_.fused_scores(F, model.feature_mean_.astype(np.float32), inv, model.hyperplanes_, model.slot_of_code_), repeat)
    if model.stacked:
        t["context"], C = _best(lambda: model._context(pts, scores, Xs), repeat)
        Cs = ((C - model.context_mean_) / model.context_scale_).astype(np.float32)
        t["final"], _ = _best(lambda: (Cs @ model.final_coef_.T + model.final_intercept_).argmax(axis=1), repeat)
    t["whole_predict"], _ = _best(lambda: model.predict(points), repeat)
    return t


#: runs argv[1:], its output to /dev/null; prints [wall seconds, peak resident KiB]; exits with its code
_TIMED_RUN = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
child = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
_, status, usage = os.wait4(child.pid, 0)
print(json.dumps([time.perf_counter() - t0, usage.ru_maxrss]))
sys.exit(os.waitstatus_to_exitcode(status))
"""


def compile_tree(tree: Path = ROOT) -> None:
    """Compile the bytecode of ``tree``'s packages: an installed stacklsh has its bytecode (pip
    compiles it as it installs); a checkout run with PYTHONDONTWRITEBYTECODE set would compile
    the project's modules at every start of the command."""
    for package in ("cli", "stacklsh", "trainer", "worker"):
        if (tree / package).is_dir():
            compileall.compile_dir(tree / package, quiet=1)


def write_command_inputs(work: Path, clouds: dict) -> dict[str, Path]:
    """Each cloud of ``clouds`` (name -> points) as a binary PLY file in ``work``."""
    from stacklsh.io import write_ply

    paths = {}
    for name, points in clouds.items():
        paths[name] = Path(work) / f"{name}.ply"
        write_ply(paths[name], points, np.zeros(len(points), np.uint8))
    return paths


def timed_classify(source: Path, model_path, tree: Path = ROOT) -> tuple[float, float]:
    """One ``stacklsh classify`` of ``source`` by ``tree``'s code, a fresh process: its wall
    seconds and peak resident memory (MiB)."""
    labelled = source.with_name(f"{source.stem}-labelled.ply")
    argv = [sys.executable, "-m", "cli.main", "classify", str(source), "--model", str(model_path), "--out", str(labelled)]
    # the command is started by a small process that reports its wall time and peak (a
    # child's peak counts the memory of the process it was forked from); in the tree, whose
    # packages then come first on its path
    done = subprocess.run([sys.executable, "-c", _TIMED_RUN, *argv], cwd=tree, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"`stacklsh classify {source.name}` in {tree} failed: {done.stderr.strip()[-500:]}")
    seconds, peak_kib = json.loads(done.stdout)
    return seconds, peak_kib / 1024


def command_runs(model_path, inputs: dict[str, Path], points: dict[str, int], repeat: int) -> dict:
    """``stacklsh classify`` of each file of ``inputs`` (name -> binary PLY), each run a fresh
    process: the best wall time of ``repeat`` and the peak resident memory of that run."""
    compile_tree()
    out = {}
    for name, source in inputs.items():
        best = None
        for _ in range(repeat):
            seconds, peak = timed_classify(source, model_path)
            if best is None or seconds < best["seconds"]:
                best = {"points": points[name], "seconds": round(seconds, 3), "peak_memory_mib": round(peak, 1)}
        out[name] = best
    return out


def against_revision(revision: str, model_path, cloud_files: list[Path], inputs: dict[str, Path], rounds: int) -> dict:
    """The whole inference of the clouds of ``cloud_files`` (.npy) one after another, and
    ``stacklsh classify`` of each file of ``inputs``, by this tree and by a checkout of
    ``revision`` in turns: :func:`bench.against.paired_rounds` of each."""
    with revision_tree(revision) as (tree, commit):
        print(f"against {commit[:12]}: its kernels load from numba's cache, or compile in its fresh checkout first (minutes)", flush=True)
        compile_tree(tree)
        compile_tree()
        with PredictWorker(ROOT, model_path, cloud_files) as mine, PredictWorker(tree, model_path, cloud_files) as theirs:
            sequence = paired_rounds(mine, theirs, rounds)
        commands = {}
        for name, source in inputs.items():
            for where in (ROOT, tree):  # one untimed run each: the kernels in each tree's cache
                timed_classify(source, model_path, where)
            commands[name] = paired_rounds(lambda: timed_classify(source, model_path)[0],
                                           lambda: timed_classify(source, model_path, tree)[0], rounds)
    return {"revision": commit, "part3_sequence": sequence, "classify_command": commands}


def kitti_scans(folder=None) -> list[Path]:
    """The scans (``sequences/*/velodyne/*.bin``) of the SemanticKITTI sample in ``folder``,
    or in ``$STACKLSH_DATA/semantickitti-sample``; none where it is not there."""
    if folder is None:
        data = os.environ.get("STACKLSH_DATA")
        if not data:
            return []
        folder = Path(data) / "semantickitti-sample"
    return sorted(Path(folder).glob("sequences/*/velodyne/*.bin"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_inference", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=None, help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    parser.add_argument("--model", help="a model snapshot (default: train the best configuration)")
    parser.add_argument("--kitti", help="the SemanticKITTI sample's folder, whose scans are timed too (default: $STACKLSH_DATA/semantickitti-sample, when there)")
    parser.add_argument("--out", default="bench.json", help="JSON figures (default: %(default)s)")
    parser.add_argument("--features", choices=FEATURE_SETS, default="compact",
                        help="feature set of the trained model, when no --model (default: %(default)s)")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure, best kept (default: %(default)s)")
    parser.add_argument("--against", metavar="REV",
                        help="also time the seven clouds' inference and the classify command by a checkout of this git revision "
                             "(e.g. HEAD~1), in turns with this tree: medians and paired ratios (see bench.against)")
    parser.add_argument("--rounds", type=int, default=6, help="rounds of --against, each tree once a round (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    if args.kitti is not None and not kitti_scans(args.kitti):
        parser.error(f"--kitti {args.kitti}: no scans there (sequences/*/velodyne/*.bin)")

    from stacklsh.configs import BEST, model_for
    from stacklsh.snapshot import load_model
    from stacklsh.synthetic import street_scene
    from trainer import oakland

    # JIT warm-up: the first small fit and predict of this process compile the kernels (or load
    # them from numba's cache); the same work again shows what it costs once warm
    warm_points, warm_labels = street_scene(3000, seed=0)
    first_second = []
    for _ in range(2):
        t1 = time.perf_counter()
        model_for(BEST.method, 2, BEST.features, folds=2).fit(warm_points, warm_labels).predict(warm_points)
        first_second.append(time.perf_counter() - t1)
    warm_up = first_second[0] - first_second[1]

    t0 = time.perf_counter()
    root = oakland.resolve_data_dir(args.data)
    if args.model:
        model = load_model(args.model)
    else:
        train = oakland.load_train(root)
        model = model_for(BEST.method, BEST.bits, args.features).fit(train.points, train.labels)
    t1 = time.perf_counter()
    test = oakland.load_test(root)
    t2 = time.perf_counter()
    report = {
        "machine": {"cpus": os.cpu_count(), "numba_threads": numba.get_num_threads()},
        "model": {"bits": model.bits, "features": model.features, "local": model.local, "stacked": model.stacked},
        "setup_seconds": round(t1 - t0, 2),
        "test_load_seconds": round(t2 - t1, 2),  # the raw part and am.pcd, parsed and matched (about 0.1 s a file)
        "jit_warm_up_seconds": round(warm_up, 3),
        "clouds": {},
    }
    stages = stage_times(model, test.points, args.repeat)
    report["machine"]["two_cores"] = core_scaling(model, test.points, args.repeat)
    report["clouds"]["am"] = {"points": len(test.points), "seconds": stages,
                              "points_per_second": {k: round(len(test.points) / v) for k, v in stages.items()}}

    parts = ["aj", "ak", "al", "am", "an", "ao", "ap"]
    clouds = [oakland.load_raw_labelled(root, p) for p in parts]
    total_points = sum(len(c.points) for c in clouds)
    best = float("inf")
    for _ in range(args.repeat):
        t1 = time.perf_counter()
        for c in clouds:
            model.predict(c.points)
        best = min(best, time.perf_counter() - t1)
    report["clouds"]["part3_sequence"] = {"clouds": parts, "points": total_points, "seconds": round(best, 3),
                                          "points_per_second": round(total_points / best)}
    for scan in kitti_scans(args.kitti):
        from stacklsh.io import read_kitti

        points = read_kitti(scan).points
        seconds, _ = _best(lambda: model.predict(points), args.repeat)
        report["clouds"][f"kitti_{scan.stem}"] = {"points": len(points), "seconds": round(seconds, 4), "points_per_second": round(len(points) / seconds)}
    report["peak_memory_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    with tempfile.TemporaryDirectory(prefix="stacklsh-bench-") as work:
        # absolute: the command runs in a tree of its own, which --against may make elsewhere
        model_path = str(Path(args.model).resolve()) if args.model else str(Path(work) / "model.slh")
        if not args.model:
            from stacklsh.snapshot import save_model

            save_model(model, model_path)
        command_clouds = {"am": clouds[parts.index("am")].points, "part3": np.concatenate([c.points for c in clouds])}
        inputs = write_command_inputs(Path(work), command_clouds)
        report["classify_command"] = command_runs(model_path, inputs, {k: len(v) for k, v in command_clouds.items()}, args.repeat)
        if args.against:
            cloud_files = []
            for part, c in zip(parts, clouds, strict=True):
                cloud_files.append(Path(work) / f"{part}.npy")
                np.save(cloud_files[-1], np.asarray(c.points, np.float64))
            report["against"] = against_revision(args.against, model_path, cloud_files, inputs, args.rounds)

    command = report["classify_command"]
    report["floors"] = {"part3_sequence>=2M/s": report["clouds"]["part3_sequence"]["points_per_second"] >= 2_000_000,
                        "classify_am_peak_mib<=300": command["am"]["peak_memory_mib"] <= 300,
                        "classify_am_s<=0.8": command["am"]["seconds"] <= 0.8, "classify_part3_s<=1.0": command["part3"]["seconds"] <= 1.0}
    am = report["clouds"]["am"]
    print(f"model: {model.local} b={model.bits} features={model.features} stacked={model.stacked}")
    print(f"JIT warm-up: {report['jit_warm_up_seconds']:.2f} s    peak memory: {report['peak_memory_mib']:.0f} MiB    am loaded in {report['test_load_seconds']:.2f} s")
    cores = report["machine"]["two_cores"]
    print(f"two single-threaded predicts of am at once: {cores['two_together_seconds']:.3f} s against {cores['one_alone_seconds']:.3f} s for one alone, "
          f"{cores['speedup']:.2f} times one core's points/s (2 on two free cores)")
    print(f"am cloud, {am['points']:,} points (best of {args.repeat}):")
    for k, v in am["seconds"].items():
        print(f"  {k:<22}{v * 1e3:9.1f} ms {am['points_per_second'][k]:>12,} points/s")
    seq = report["clouds"]["part3_sequence"]
    print(f"seven part3 clouds one after another: {seq['points']:,} points in {seq['seconds']:.2f} s = {seq['points_per_second']:,} points/s")
    for name, run in report["clouds"].items():
        if name.startswith("kitti_"):
            print(f"SemanticKITTI scan {name[6:]}: {run['points']:,} points in {run['seconds'] * 1e3:.1f} ms = {run['points_per_second']:,} points/s (whole predict)")
    for name, run in report["classify_command"].items():
        print(f"`stacklsh classify` of {name} ({run['points']:,} points, binary PLY), a fresh process: {run['seconds']:.2f} s, peak memory {run['peak_memory_mib']:.0f} MiB")
    if "against" in report:
        against = report["against"]
        print(f"against {against['revision'][:12]}, {args.rounds} rounds in turns (ratio: this tree / the revision, median of the rounds'):")
        rows = [("seven part3 clouds one after another", against["part3_sequence"])]
        rows += [(f"`stacklsh classify` of {name}", run) for name, run in against["classify_command"].items()]
        for label, run in rows:
            print(f"  {label:<38}{run['median']:7.3f} s against {run['revision_median']:7.3f} s, ratio {run['ratio_median']:.3f}")
    print(f"floors: {report['floors']}")
    with open(args.out, "w") as fh:
        json.dump(report, fh, indent=2)
    print(f"figures written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
