"""A survey of adjacent tiles labelled on a Dask cluster of separate processes: labels against
one process labelling the merged cloud, one worker against two, the engine's cost, a worker lost.

    python -m bench.bench_survey --data ../shared/data [--grid 8] [--out bench_survey.json] [--work DIR]

Two surveys, each a cloud cut into ``--grid`` x ``--grid`` LAS tiles along x and y (64 by
default), every point in one tile, its neighbours' points really in other files:

- ``airborne``: IGN LiDAR HD's ``st_barth_west.laz`` (intensity, returns), with a model that
  ``stacklsh train`` fits on the whole tile (ground, vegetation, building), so the survey's
  intensity is ranked against the survey's own sample;
- ``oakland``: Oakland's test cloud (part3_am) on a LAS grid of 1 mm, with the model of
  ``stacklsh train oakland``.

For each: the labels of ``stacklsh classify DIR --out DIR --scheduler ADDRESS`` (a ``dask
scheduler`` and ``dask worker --nthreads 1 --no-nanny`` processes started here, each worker's numba on one
thread) against one ``stacklsh classify`` of the merged cloud, tile by tile; its seconds with one
worker and with two; the merged cloud's ``stacklsh classify`` (one process, both cores) on the
same points; and a run with two workers where one is SIGKILLed once a tile is written: the
tiles written, and their labels against the merged cloud's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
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


def _oakland_las(data: Path, path: Path) -> None:
    import laspy

    from trainer.oakland import load_test

    test = load_test(data)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.001, 0.001, 0.001], np.floor(test.points.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.asarray(test.points, np.float64).T
    las.write(path)


@contextlib.contextmanager
def dask_cluster(workers: int):
    """A ``dask scheduler`` and ``workers`` ``dask worker --nthreads 1 --no-nanny`` processes on loopback
    (each worker's numba on one thread); yields the scheduler's address and the workers'
    processes."""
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


def _classes(folder: Path) -> dict[str, np.ndarray]:
    import laspy

    return {p.name: np.asarray(laspy.read(p).classification) for p in sorted(folder.glob("*.las"))}


def _survey_seconds(tiles: Path, model: Path, out: Path, address: str, log: list) -> float:
    shutil.rmtree(out, ignore_errors=True)
    _, seconds, _ = run_stacklsh(["classify", str(tiles), "--model", str(model), "--out", str(out), "--scheduler", address, "--quiet"], log)
    return seconds


def one_survey(name: str, source: Path, model: Path, work: Path, grid: int, log: list) -> dict:
    import laspy

    from stacklsh.snapshot import load_model
    from stacklsh.tiles import tiled_labels

    tiles = work / f"{name}_tiles"
    n_tiles = cut_into_tiles(laspy.read(source), tiles, grid)
    # the merged cloud: the tiles in survey order, labelled in one process
    parts = [laspy.read(p) for p in sorted(tiles.glob("*.las"))]
    m = load_model(model, estimator=False)
    xyz = np.concatenate([p.xyz for p in parts])
    from stacklsh.attributes import fields_read

    fields = {f: np.concatenate([np.asarray(p[f], np.float64) for p in parts]) for f in fields_read(m.attributes)}
    merged_codes = (m.classes_table()).codes_of(tiled_labels(m, xyz, fields=fields))
    sizes = [len(p.points) for p in parts]
    want = dict(zip([p.name for p in sorted(tiles.glob("*.las"))], np.split(merged_codes, np.cumsum(sizes)[:-1]), strict=True))
    # one process, both cores, on the same points as one file
    merged_file = work / f"{name}_merged.las"
    merged = laspy.LasData(parts[0].header)
    merged.points = laspy.ScaleAwarePointRecord(np.concatenate([p.points.array for p in parts]), parts[0].header.point_format, parts[0].header.scales, parts[0].header.offsets)
    merged.update_header()
    merged.write(merged_file)
    _, single_s, _ = run_stacklsh(["classify", str(merged_file), "--model", str(model), "--out", str(work / f"{name}_merged_out.las"), "--quiet"], log)
    figures = {"tiles": n_tiles, "points": int(sum(sizes)), "single_process_s": single_s}
    for workers in (1, 2):
        with dask_cluster(workers) as (address, _):
            out = work / f"{name}_out_{workers}"
            figures[f"survey_{workers}_workers_s"] = _survey_seconds(tiles, model, out, address, log)
            got = _classes(out)
            figures[f"labels_identical_{workers}_workers"] = got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
    # a worker SIGKILLed once the first tile is written: the run completes on the other
    with dask_cluster(2) as (address, workers):
        out = work / f"{name}_out_killed"
        shutil.rmtree(out, ignore_errors=True)
        child = subprocess.Popen([sys.executable, "-m", "cli.main", "classify", str(tiles), "--model", str(model), "--out", str(out), "--scheduler", address, "--quiet"],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_until(lambda: out.is_dir() and any(out.glob("tile_*.las")), "a first tile written", timeout=300)
        workers[0].send_signal(signal.SIGKILL)
        stdout, stderr = child.communicate(timeout=600)
        got = _classes(out)
        figures["killed_worker"] = {"rc": child.returncode, "tiles_written": len(got), "labels_identical": got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want),
                                    "said": stdout.strip().splitlines()[-1:] + stderr.strip().splitlines()[-2:]}
    figures["two_over_one_workers"] = figures["survey_1_workers_s"] / figures["survey_2_workers_s"]
    figures["survey_points_per_s_2_workers"] = figures["points"] / figures["survey_2_workers_s"]
    figures["single_process_points_per_s"] = figures["points"] / single_s
    figures["survey_share_of_single_process"] = single_s / figures["survey_2_workers_s"]
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="../shared/data", help="the folder holding oakland3d/ and ign-lidarhd-sample/ (default: %(default)s)")
    parser.add_argument("--grid", type=int, default=8, help="tiles a side (default: %(default)s: 64 tiles)")
    parser.add_argument("--out", default="bench_survey.json")
    parser.add_argument("--work", help="where the tiles, models and outputs go (default: a new folder under /tmp)")
    parser.add_argument("--only", nargs="+", choices=("airborne", "oakland"), default=["airborne", "oakland"])
    args = parser.parse_args(argv)
    data = Path(args.data)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="stacklsh-survey-"))
    work.mkdir(parents=True, exist_ok=True)
    log: list = []
    report = {"grid": args.grid, "cores": os.cpu_count(), "surveys": {}}
    if "airborne" in args.only:
        source = data / "ign-lidarhd-sample" / "st_barth_west.laz"
        classes = work / "airborne_classes.json"
        classes.write_text(json.dumps(AIRBORNE_CLASSES))
        run_stacklsh(["train", str(source), "--classes", str(classes), "--out", str(work / "airborne.slh"), "--quiet"], log)
        report["surveys"]["airborne"] = one_survey("airborne", source, work / "airborne.slh", work, args.grid, log)
    if "oakland" in args.only:
        _oakland_las(data, work / "part3_am.las")
        run_stacklsh(["train", "oakland", "--data", str(data), "--out", str(work / "oakland.slh"), "--quiet"], log)
        report["surveys"]["oakland"] = one_survey("oakland", work / "part3_am.las", work / "oakland.slh", work, args.grid, log)
    for name, f in report["surveys"].items():
        print(f"{name}: {f['tiles']} tiles, {f['points']:,} points; labels as the merged cloud's: 1 worker {f['labels_identical_1_workers']}, "
              f"2 workers {f['labels_identical_2_workers']}; 1 worker {f['survey_1_workers_s']:.1f} s, 2 workers {f['survey_2_workers_s']:.1f} s "
              f"({f['two_over_one_workers']:.2f}x); one process on the merged file {f['single_process_s']:.1f} s (survey at "
              f"{f['survey_share_of_single_process']:.0%} of its points/s); a worker killed: rc {f['killed_worker']['rc']}, "
              f"{f['killed_worker']['tiles_written']} tiles written, labels identical {f['killed_worker']['labels_identical']}")
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"figures written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
