"""A survey of adjacent tiles labelled on a Dask cluster of separate processes: labels against
one process labelling the merged cloud, one worker against two, the engine's cost, a worker lost,
an interrupted run resumed.

    python -m bench.bench_survey --data ../shared/data [--grid 8] [--copies 5] [--out bench_survey.json] [--work DIR]

Two surveys, each a cloud cut into ``--grid`` x ``--grid`` LAS tiles of equal x-y extent (64 by
default), every point in one tile, its neighbours' points really in other files:

- ``airborne``: IGN LiDAR HD's ``st_barth_west.laz`` (50 x 100 m; intensity, returns), with a
  model that ``stacklsh train`` fits on the whole tile (ground, vegetation, building), so the
  survey's intensity is ranked against the survey's own sample. Its tiles (6 x 12 m) are far
  narrower than the model's reach (30 m): each point is read and labelled again in the halo of
  some 30 tiles, which is what its seconds measure;
- ``oakland``: Oakland's part3 drive (its seven clouds, 615k points over 300 x 360 m) laid
  ``--copies`` x ``--copies`` times side by side, each copy moved by whole lattice units and
  touching the next, as one LAS survey (1 cm grid, a UTM-like offset) cut into tiles of some
  190 x 225 m (about 240k points), with the model of ``stacklsh train oakland`` (reach 15 m):
  tiles as wide against the reach as a survey's.

For each: the labels of ``stacklsh classify DIR --out DIR --scheduler ADDRESS`` (a ``dask
scheduler`` and ``dask worker --nthreads 1 --no-nanny`` processes started here, each worker's
numba on one thread) against ``stacklsh classify`` of the merged cloud as one LAS file (one
process, both cores), tile by tile; its seconds with one worker and with two, and the workers'
peak memory; a run with two workers where one is SIGKILLed once a tile is written: the tiles
written, and their labels; and a run interrupted (SIGINT, as Ctrl-C) once a quarter of the tiles
are written, then run again: the tiles the manifest held as done, skipped, and the labels.
Each survey is also trained on (Oakland's points coded as its table writes them):
``stacklsh train DIR --classes C --scheduler ADDRESS`` (two workers) against ``stacklsh train``
of the merged file in one process, and how the two models' labels agree.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.bench_sensors import AIRBORNE_CLASSES
from bench.rigs import run_stacklsh, wait_until
from stacklsh.classes import OAKLAND_TABLE

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cut_into_tiles(las, out: Path, grid: int) -> int:
    """Write the points of ``las`` (a laspy.LasData) as ``grid`` x ``grid`` LAS tiles of equal
    x-y extent under ``out``, every record and the header kept; the tiles written."""
    import laspy

    out.mkdir(parents=True, exist_ok=True)
    xy = np.column_stack([np.asarray(las.x), np.asarray(las.y)])
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    cell = np.minimum(((xy - lo) / (hi - lo) * grid).astype(int), grid - 1)
    written = 0
    for i in range(grid):
        for j in range(grid):
            inside = (cell[:, 0] == i) & (cell[:, 1] == j)
            if not inside.any():
                continue
            tile = laspy.LasData(las.header)
            tile.points = las.points[inside].copy()
            tile.update_header()
            tile.write(out / f"tile_{i:02d}_{j:02d}.las")
            written += 1
    return written


def _oakland_drive_las(data: Path, path: Path, copies: int) -> None:
    """Oakland's part3 drive (its seven clouds) laid ``copies`` x ``copies`` times side by side
    as one LAS file (point format 6: its codes need 8 bits), each copy moved by whole lattice
    units (8 m) and touching the next, every point's class coded as Oakland's table writes it
    (1 for the points the protocol does not label)."""
    import laspy

    from bench.bench_tiled import OFFSET, PARTS, _clouds
    from stacklsh.classes import OAKLAND_TABLE, UNLABELLED
    from trainer.oakland import load_raw_labelled

    clouds = _clouds(data)
    drive = np.concatenate([clouds[p] for p in PARTS])
    labels = np.concatenate([load_raw_labelled(data, p).labels for p in PARTS])
    codes = np.ones(len(labels), np.uint8)
    codes[labels != UNLABELLED] = OAKLAND_TABLE.codes_of(labels[labels != UNLABELLED])
    step = np.ceil((drive.max(axis=0) - drive.min(axis=0))[:2] / 8.0) * 8.0
    xyz = np.concatenate([drive + np.array([step[0] * i, step[1] * j, 0.0]) for i in range(copies) for j in range(copies)]) + OFFSET
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.01, 0.01, 0.01], OFFSET.tolist()
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.classification = np.tile(codes, copies * copies)
    las.write(path)


def _peak_mib(pid: int) -> float:
    """A live process's peak resident memory (MiB; the kernel's VmHWM)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


@contextlib.contextmanager
def dask_cluster(workers: int, peaks: list | None = None):
    """A ``dask scheduler`` and ``workers`` ``dask worker --nthreads 1 --no-nanny`` processes on loopback
    (each worker's numba on one thread); yields the scheduler's address and the workers'
    processes. ``peaks`` receives the peak memory (MiB) of each worker still running at the end."""
    peaks = [] if peaks is None else peaks
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        from dask.distributed import Client

        wait_until(lambda: _connects(port), "the Dask scheduler", timeout=60)
        for _ in range(workers):
            procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=ROOT))
        with Client(address, timeout=30) as client:
            client.wait_for_workers(workers, timeout=60)
        yield address, procs[1:]
    finally:
        peaks.extend(_peak_mib(p.pid) for p in procs[1:] if p.poll() is None)
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _connects(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _classification(path: Path) -> np.ndarray:
    """The classification of a LAS file, read chunk by chunk (the points are not held)."""
    import laspy

    with laspy.open(path) as f:
        return np.concatenate([np.asarray(c.classification) for c in f.chunk_iterator(1_000_000)] or [np.empty(0, np.uint8)])


def _classes(folder: Path) -> dict[str, np.ndarray]:
    return {p.name: _classification(p) for p in sorted(folder.glob("*.las"))}


def _prepare(name: str, source: str, data: str, work: str, grid: int, copies: int) -> None:
    """The survey's tiles and the merged file of them (its sizes in ``NAME_sizes.json``), made
    in a process of its own: the children this script times then start from a small parent
    (a child's peak memory counts the parent's pages it forked from)."""
    import laspy

    work_dir = Path(work)
    if name == "oakland":
        _oakland_drive_las(Path(data), Path(source), copies)
    tiles = work_dir / f"{name}_tiles"
    shutil.rmtree(tiles, ignore_errors=True)
    n_tiles = cut_into_tiles(laspy.read(source), tiles, grid)
    names = sorted(p.name for p in tiles.glob("*.las"))
    sizes = []
    with laspy.open(tiles / names[0]) as first:
        header = first.header
    with laspy.open(work_dir / f"{name}_merged.las", mode="w", header=laspy.LasHeader(point_format=header.point_format, version=header.version)) as out:
        out.header.scales, out.header.offsets = header.scales, header.offsets
        out.header.vlrs = header.vlrs
        for n in names:
            points = laspy.read(tiles / n).points
            out.write_points(points)
            sizes.append(len(points))
    (work_dir / f"{name}_sizes.json").write_text(json.dumps({"tiles": n_tiles, "names": names, "sizes": sizes}))


def prepare(name: str, source: Path, data: Path, work: Path, grid: int, copies: int) -> dict:
    import multiprocessing

    child = multiprocessing.get_context("spawn").Process(target=_prepare, args=(name, str(source), str(data), str(work), grid, copies))
    child.start()
    child.join()
    if child.exitcode != 0:
        raise RuntimeError(f"preparing the {name} survey failed ({child.exitcode})")
    return json.loads((work / f"{name}_sizes.json").read_text())


def _survey_seconds(tiles: Path, model: Path, out: Path, address: str, log: list) -> float:
    shutil.rmtree(out, ignore_errors=True)
    _, seconds, _ = run_stacklsh(["classify", str(tiles), "--model", str(model), "--out", str(out), "--scheduler", address, "--quiet"], log)
    return seconds


def _identical(got: dict, want: dict) -> bool:
    return got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)


def _written(out: Path) -> int:
    from trainer.survey import MANIFEST

    try:
        return len(json.loads((out / MANIFEST).read_text())["tiles"])
    except (OSError, ValueError, KeyError):
        return 0


def _classify_child(tiles: Path, model: Path, out: Path, address: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cli.main", "classify", str(tiles), "--model", str(model), "--out", str(out), "--scheduler", address, "--quiet"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def one_survey(name: str, source: Path, model: Path, work: Path, grid: int, copies: int, data: Path, log: list) -> dict:
    made = prepare(name, source, data, work, grid, copies)
    tiles, n_tiles, names, sizes = work / f"{name}_tiles", made["tiles"], made["names"], made["sizes"]
    # the merged cloud: the tiles in survey order as one file, labelled by one process on both cores
    merged_out = work / f"{name}_merged_out.las"
    _, single_s, single_peak = run_stacklsh(["classify", str(work / f"{name}_merged.las"), "--model", str(model), "--out", str(merged_out), "--quiet"], log)
    want = dict(zip(names, np.split(_classification(merged_out), np.cumsum(sizes)[:-1]), strict=True))
    figures = {"tiles": n_tiles, "points": int(sum(sizes)), "single_process_s": single_s, "single_process_peak_mib": single_peak / 2**20}
    for workers in (1, 2):
        peaks: list = []
        with dask_cluster(workers, peaks) as (address, _):
            out = work / f"{name}_out_{workers}"
            figures[f"survey_{workers}_workers_s"] = _survey_seconds(tiles, model, out, address, log)
            figures[f"client_peak_mib_{workers}_workers"] = log[-1]["peak_rss_bytes"] / 2**20
            figures[f"labels_identical_{workers}_workers"] = _identical(_classes(out), want)
        figures[f"worker_peak_mib_{workers}_workers"] = max(peaks, default=float("nan"))
    # a worker SIGKILLed once the first tile is written: the run completes on the other
    with dask_cluster(2) as (address, workers):
        out = work / f"{name}_out_killed"
        shutil.rmtree(out, ignore_errors=True)
        child = _classify_child(tiles, model, out, address)
        wait_until(lambda: out.is_dir() and any(out.glob("tile_*.las")), "a first tile written", timeout=300)
        workers[0].send_signal(signal.SIGKILL)
        stdout, stderr = child.communicate(timeout=600)
        got = _classes(out)
        figures["killed_worker"] = {"rc": child.returncode, "tiles_written": len(got), "labels_identical": _identical(got, want),
                                    "said": stdout.strip().splitlines()[-1:] + stderr.strip().splitlines()[-2:]}
    # Ctrl-C once a quarter of the tiles are done, then the same command again
    with dask_cluster(2) as (address, _):
        out = work / f"{name}_out_interrupted"
        shutil.rmtree(out, ignore_errors=True)
        child = _classify_child(tiles, model, out, address)
        wait_until(lambda: _written(out) >= n_tiles // 4, "a quarter of the tiles written", timeout=300)
        child.send_signal(signal.SIGINT)
        child.communicate(timeout=120)
        done_before = _written(out)
        rerun, _, _ = run_stacklsh(["classify", str(tiles), "--model", str(model), "--out", str(out), "--scheduler", address, "--quiet"], log)
        figures["interrupted"] = {"rc": child.returncode, "manifest_tiles_after_interrupt": done_before, "rerun_said": rerun.strip(),
                                  "rerun_skipped": int(re.search(r"(\d+) done before", rerun).group(1)),
                                  "labels_identical": _identical(_classes(out), want)}
    figures["two_over_one_workers"] = figures["survey_1_workers_s"] / figures["survey_2_workers_s"]
    figures["survey_points_per_s_2_workers"] = figures["points"] / figures["survey_2_workers_s"]
    figures["single_process_points_per_s"] = figures["points"] / single_s
    figures["survey_share_of_single_process"] = single_s / figures["survey_2_workers_s"]
    return figures


def survey_training(name: str, model: Path, classes: Path, work: Path, log: list) -> dict:
    """``stacklsh train DIR --scheduler ADDRESS`` on the survey's labelled tiles (two workers)
    against ``stacklsh train`` of the merged file in one process: seconds, the points learned,
    and how the two models' labels of the merged cloud agree, and agree with its own labels."""
    import laspy

    from stacklsh.attributes import fields_read
    from stacklsh.snapshot import load_model
    from stacklsh.tiles import tiled_labels

    tiles, merged = work / f"{name}_tiles", work / f"{name}_merged.las"
    on_dask, whole = work / f"{name}_trained_on_dask.slh", work / f"{name}_trained_whole.slh"
    with dask_cluster(2) as (address, _):
        _, dask_s, _ = run_stacklsh(["train", str(tiles), "--classes", str(classes), "--scheduler", address, "--out", str(on_dask), "--quiet"], log)
    _, whole_s, _ = run_stacklsh(["train", str(merged), "--classes", str(classes), "--out", str(whole), "--quiet"], log)
    cloud = laspy.read(merged)
    a, b = load_model(on_dask, estimator=False), load_model(whole, estimator=False)
    fields = {f: np.asarray(cloud[f], np.float64) for f in fields_read(a.attributes)}
    xyz = np.asarray(cloud.xyz)
    la, lb = tiled_labels(a, xyz, fields=fields), tiled_labels(b, xyz, fields=fields)  # in tiles: a cloud of millions
    table = a.classes_table()
    truth = table.labels_of(np.asarray(cloud.classification))
    figures = {"dask_2_workers_s": dask_s, "one_process_s": whole_s, "points_learned": [int(a.points_learned_), int(b.points_learned_)],
               "labels_agree": float((la == lb).mean())}
    scored = truth != 255
    if scored.any():
        figures["accuracy_on_its_labels"] = [float((la[scored] == truth[scored]).mean()), float((lb[scored] == truth[scored]).mean())]
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="../shared/data", help="the folder holding oakland3d/ and ign-lidarhd-sample/ (default: %(default)s)")
    parser.add_argument("--grid", type=int, default=8, help="tiles a side (default: %(default)s: 64 tiles)")
    parser.add_argument("--copies", type=int, default=5, help="copies a side of Oakland's part3 drive in its survey (default: %(default)s: 15.4M points)")
    parser.add_argument("--out", default="bench_survey.json")
    parser.add_argument("--work", help="where the tiles, models and outputs go, kept (default: a new folder under /tmp, removed at the end)")
    parser.add_argument("--only", nargs="+", choices=("airborne", "oakland"), default=["airborne", "oakland"])
    args = parser.parse_args(argv)
    data = Path(args.data)
    if args.work:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
        return _run(args, data, work)
    work = Path(tempfile.mkdtemp(prefix="stacklsh-survey-"))
    try:
        return _run(args, data, work)
    finally:  # Oakland's files alone are 3.5 GB: a folder of its own making goes with the run
        shutil.rmtree(work, ignore_errors=True)


def _run(args, data: Path, work: Path) -> int:
    log: list = []
    report = {"grid": args.grid, "copies": args.copies, "cores": os.cpu_count(), "surveys": {}}
    if "airborne" in args.only:
        source = data / "ign-lidarhd-sample" / "st_barth_west.laz"
        classes = work / "airborne_classes.json"
        classes.write_text(json.dumps(AIRBORNE_CLASSES))
        run_stacklsh(["train", str(source), "--classes", str(classes), "--out", str(work / "airborne.slh"), "--quiet"], log)
        report["surveys"]["airborne"] = one_survey("airborne", source, work / "airborne.slh", work, args.grid, args.copies, data, log)
        report["surveys"]["airborne"]["training"] = survey_training("airborne", work / "airborne.slh", classes, work, log)
    if "oakland" in args.only:
        run_stacklsh(["train", "oakland", "--data", str(data), "--out", str(work / "oakland.slh"), "--quiet"], log)
        report["surveys"]["oakland"] = one_survey("oakland", work / "oakland_drive.las", work / "oakland.slh", work, args.grid, args.copies, data, log)
        classes = work / "oakland_classes.json"
        classes.write_text(json.dumps(OAKLAND_TABLE.to_doc()))
        report["surveys"]["oakland"]["training"] = survey_training("oakland", work / "oakland.slh", classes, work, log)
    for name, f in report["surveys"].items():
        print(f"{name}: {f['tiles']} tiles, {f['points']:,} points; labels as the merged cloud's: 1 worker {f['labels_identical_1_workers']}, "
              f"2 workers {f['labels_identical_2_workers']}; 1 worker {f['survey_1_workers_s']:.1f} s, 2 workers {f['survey_2_workers_s']:.1f} s "
              f"({f['two_over_one_workers']:.2f}x); one process on the merged file {f['single_process_s']:.1f} s (survey at "
              f"{f['survey_share_of_single_process']:.0%} of its points/s); a worker killed: rc {f['killed_worker']['rc']}, "
              f"{f['killed_worker']['tiles_written']} tiles written, labels identical {f['killed_worker']['labels_identical']}; interrupted with "
              f"{f['interrupted']['manifest_tiles_after_interrupt']} tiles in the manifest (rc {f['interrupted']['rc']}), the rerun skipped "
              f"{f['interrupted']['rerun_skipped']}, labels identical {f['interrupted']['labels_identical']}; peak memory: a worker "
              f"{f['worker_peak_mib_2_workers']:.0f} MiB, the client {f['client_peak_mib_2_workers']:.0f} MiB, one process {f['single_process_peak_mib']:.0f} MiB")
    for name in [n for n in report["surveys"] if "training" in report["surveys"][n]]:
        t = report["surveys"][name]["training"]
        print(f"{name}, trained: on Dask (2 workers) {t['dask_2_workers_s']:.1f} s, one process on the merged file {t['one_process_s']:.1f} s; points learned "
              f"{t['points_learned'][0]:,} and {t['points_learned'][1]:,}; their labels of the merged cloud agree on {t['labels_agree']:.2%}"
              + (f"; accuracy on its own labels {t['accuracy_on_its_labels'][0]:.3f} and {t['accuracy_on_its_labels'][1]:.3f}" if "accuracy_on_its_labels" in t else ""))
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"figures written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
