"""Any size: a 20M-point LAZ classified read to written, tiles against whole clouds.

    python -m bench.bench_tiled --data DIR --model model.slh [--points 20000000] [--out bench_tiled.json]

``--model`` is a snapshot from ``stacklsh train oakland``. The benchmark

1. builds LAZ files of the seven Oakland part3 clouds side by side, copy after copy, each copy
   moved by whole kilometres (``--points`` points, and a quarter of that), in a scratch folder;
2. runs ``stacklsh classify`` on each in a child process and reports points/s (read to
   written) and the child's peak memory;
3. classifies the am cloud alone (as a LAZ with the same scale and offset) and compares its
   labels with those of its first copy inside the big file;
4. labels each of the seven clouds whole (``model.predict``) and in small tiles
   (:func:`stacklsh.tiles.tiled_labels`) and counts the labels that differ.

It prints the figures and writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stacklsh.snapshot import load_model
from stacklsh.tiles import plan_points, tiled_labels
from trainer.oakland import load_raw_labelled

PARTS = ("aj", "ak", "al", "am", "an", "ao", "ap")
#: the frame of the files: a UTM-like offset, 1 cm scale, as survey tiles have
OFFSET = np.array([589_000.0, 4_477_000.0, 0.0])


def _clouds(data) -> dict[str, np.ndarray]:
    # on the 1 cm grid of the LAS files
    return {p: np.round(load_raw_labelled(data, p).points.astype(np.float64) * 100.0) / 100.0 for p in PARTS}


def _header():
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = [0.01, 0.01, 0.01], OFFSET.tolist()
    return header


def _copies(clouds: dict, points: int):
    """(part, shift) of every copy, in file order, until ``points`` points: copy k of the set
    sits k km east of the original, cloud c of it c km north."""
    total, k = 0, 0
    while total < points:
        for c, part in enumerate(PARTS):
            if total >= points:
                break
            yield part, np.array([1000.0 * k, 1000.0 * c, 0.0])
            total += len(clouds[part])
        k += 1


def write_laz(path: Path, clouds: dict, points: int) -> list[tuple[str, int, int]]:
    """A LAZ of copies of ``clouds`` (:func:`_copies`); returns (part, first row, rows) a copy."""
    import laspy

    layout, start = [], 0
    with laspy.open(path, mode="w", header=_header(), do_compress=True) as writer:
        for part, shift in _copies(clouds, points):
            xyz = clouds[part] + shift + OFFSET
            rec = laspy.ScaleAwarePointRecord.zeros(len(xyz), header=writer.header)
            rec.x, rec.y, rec.z = xyz.T
            rec.classification = np.ones(len(xyz), np.uint8)
            writer.write_points(rec)
            layout.append((part, start, len(xyz)))
            start += len(xyz)
    return layout


def run_classify(model: Path, src: Path, out: Path, extra=()) -> dict:
    """``stacklsh classify`` in a child process: wall seconds and the child's peak memory."""
    t0 = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-m", "cli.main", "classify", str(src), "--model", str(model), "--out", str(out), "--quiet", *extra],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - t0
    stdout, stderr = child.stdout.read(), child.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"stacklsh classify {src.name} failed: {stderr.strip()}")
    return {"seconds": seconds, "peak_mib": usage.ru_maxrss / 1024.0, "stdout": stdout.strip(), "stderr": stderr.strip()}


def main(argv=None) -> int:
    import laspy

    parser = argparse.ArgumentParser(prog="python -m bench.bench_tiled", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA)")
    parser.add_argument("--model", required=True, help="a snapshot from `stacklsh train oakland`")
    parser.add_argument("--points", type=int, default=20_000_000, help="points of the big file (default: %(default)s)")
    parser.add_argument("--tile-points", type=int, default=10_000, help="tile size of the tiles-against-whole check (default: %(default)s)")
    parser.add_argument("--work-dir", help="where the LAZ files go (default: a temporary folder)")
    parser.add_argument("--out", default="bench_tiled.json")
    args = parser.parse_args(argv)

    clouds = _clouds(args.data)
    model = load_model(args.model)
    report = {"model": str(args.model), "features": model.features, "reach_m": float(model.reach), "files": {}}
    with tempfile.TemporaryDirectory(prefix="stacklsh-bench-", dir=args.work_dir) as tmp:
        tmp = Path(tmp)
        layouts = {}
        for name, n in (("small", args.points // 4), ("big", args.points)):
            t0 = time.perf_counter()
            layouts[name] = write_laz(tmp / f"{name}.laz", clouds, n)
            count = sum(rows for _, _, rows in layouts[name])
            run = run_classify(Path(args.model), tmp / f"{name}.laz", tmp / f"{name}-out.laz")
            report["files"][name] = {"points": count, "build_seconds": time.perf_counter() - t0 - run["seconds"], "classify_seconds": run["seconds"],
                                     "points_per_second": count / run["seconds"], "peak_mib": run["peak_mib"], "stdout": run["stdout"]}
            print(f"{name}: {count:,} points classified read to written in {run['seconds']:.1f} s "
                  f"({count / run['seconds']:,.0f} points/s), peak memory {run['peak_mib']:,.0f} MiB", flush=True)
        small, big = report["files"]["small"]["peak_mib"], report["files"]["big"]["peak_mib"]
        report["peak_ratio_big_to_small"] = big / small
        # the am cloud alone against its first copy in the big file
        layout = {part: (start, rows) for part, start, rows in reversed(layouts["big"])}
        with laspy.open(tmp / "am.laz", mode="w", header=_header(), do_compress=True) as writer:
            rec = laspy.ScaleAwarePointRecord.zeros(len(clouds["am"]), header=writer.header)
            rec.x, rec.y, rec.z = (clouds["am"] + OFFSET).T
            writer.write_points(rec)
        run_classify(Path(args.model), tmp / "am.laz", tmp / "am-out.laz")
        alone = np.asarray(laspy.read(tmp / "am-out.laz").classification)
        start, rows = layout["am"]
        with laspy.open(tmp / "big-out.laz") as reader:
            reader.seek(start)
            inside = np.asarray(reader.read_points(rows).classification)
        report["am_alone_vs_in_big_file"] = {"points": int(rows), "differ": int((alone != inside).sum())}
        print(f"am alone and am inside the big file: {int((alone != inside).sum())} of {rows:,} labels differ", flush=True)
    # tiles against the whole cloud, cloud by cloud
    report["tiled_vs_whole"] = {}
    for part, pts in clouds.items():
        whole = model.predict(pts + OFFSET)
        tiled = tiled_labels(model, pts + OFFSET, tile_points=args.tile_points)
        plan = plan_points(pts + OFFSET, tile_points=args.tile_points, halo=model.reach)
        report["tiled_vs_whole"][part] = {"points": len(pts), "tiles": len(plan), "differ": int((whole != tiled).sum())}
        print(f"{part}: {len(pts):,} points in {len(plan)} tiles: {int((whole != tiled).sum())} labels differ from the whole cloud's", flush=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"report written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
