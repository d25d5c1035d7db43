"""``stacklsh classify``: every point of a file of any size labelled, and written as the user asks."""

from __future__ import annotations

import gc
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

#: ``--out`` suffixes of ``classify`` and what each writes.
_CLASSIFY_OUTPUTS = {".npy": "npy", ".ply": "ply", ".las": "las", ".laz": "las", ".label": "label"}


def _classify_output(input_path: str, out_path: str) -> str:
    """The output kind of ``classify --out``; refuses a bad pair before any work is done."""
    kind = _CLASSIFY_OUTPUTS.get(Path(out_path).suffix.lower())
    if kind is None:
        raise ValueError(f"--out {out_path}: the suffix must be .npy (labels), .ply (points and labels), "
                         ".las or .laz (the input LAS with its classification set) or .label (SemanticKITTI: the codes the classes write)")
    if kind == "las" and Path(input_path).suffix.lower() not in (".las", ".laz"):
        raise ValueError(f"--out {out_path}: LAS/LAZ output copies the points and header of a LAS/LAZ input, "
                         f"and {Path(input_path).name} is not one; use --out with .ply or .npy")
    return kind


#: Allocations between two collections of the youngest generation while ``classify`` runs.
#: numba's imports and cache loads leave some 150k objects that live to the end, and at
#: Python's default (700) the collector walked them over 200 times: 60 to 90 ms of a 0.9 s
#: run here (docs/BENCHMARKS.md). Collections this rare still bound what a long tiled run
#: leaves in reference cycles.
CLASSIFY_GC_THRESHOLD = 500_000


@contextmanager
def _naming_the_input(path):
    """Labelling ``path``: a ValueError that does not name the file (a cloud the model cannot
    take: coordinates too far apart for its voxel grids) named, as a file's faults are."""
    name = Path(path).name
    try:
        yield
    except ValueError as exc:
        if str(exc).startswith(f"{name}: "):
            raise
        raise ValueError(f"{name}: cannot label it: {exc}") from None


def _is_survey(args) -> bool:
    """Whether ``classify`` was given a survey: several inputs, a folder, a folder to write to
    or a Dask scheduler."""
    return len(args.input) > 1 or any(Path(p).is_dir() for p in args.input) or Path(args.out).is_dir() or args.scheduler is not None


def classify(args) -> int:
    """``stacklsh classify``: label every point of ``args.input`` with ``args.model``, written to ``args.out``."""
    if _is_survey(args):
        return _classify_survey(args)
    args.input = args.input[0]
    if args.workers is not None:
        raise ValueError("--workers is for a survey (several tiles or a folder of them, --out a folder)")
    threshold = gc.get_threshold()
    gc.set_threshold(CLASSIFY_GC_THRESHOLD, *threshold[1:])
    try:
        return _classify(args)
    finally:
        gc.set_threshold(*threshold)


def _classify_survey(args) -> int:
    from trainer.survey import MANIFEST, classify_survey

    if Path(args.out).suffix.lower() in _CLASSIFY_OUTPUTS and not Path(args.out).is_dir():
        raise ValueError(f"--out {args.out}: a survey is written to a folder, one output a tile; give a folder")
    if args.point_format is not None or args.work_dir is not None:
        raise ValueError("--point-format and --work-dir are for one file; a survey's tiles keep their point formats")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    s = classify_survey(args.model, args.input, args.out, scheduler=args.scheduler, workers=args.workers, tile_points=args.tile_points, progress=not args.quiet)
    rate = f" ({s.points / s.seconds:,.0f} points/s)" if s.labelled else ""
    where = f" on {s.workers} Dask worker{'s' if s.workers != 1 else ''}" if s.labelled else ""
    # a task whose answer never came (its worker lost, or the last run interrupted) may have written its tile
    lost = f"; {s.written_before} found written by a task whose answer never came, not written again" if s.written_before else ""
    print(f"{s.tiles} tiles: {s.labelled} labelled ({s.points:,} points, {s.halo_points:,} read as halo{lost}), {s.skipped} done before, in "
          f"{s.seconds:.2f} s{rate}{where}; written to {args.out} (its manifest: {MANIFEST})")
    return 0


def _classify(args) -> int:
    from stacklsh.attributes import uniform_attributes, uniform_note
    from stacklsh.classes import OAKLAND_TABLE, UNLABELLED, WITHHELD
    from stacklsh.io import atomic_writer, write_kitti_labels, write_ply
    from stacklsh.io.lastiles import TILE_POINTS, classify_las
    from stacklsh.snapshot import load_model
    from stacklsh.tiles import LABEL_TILE_POINTS, tiled_labels
    from trainer.files import point_progress
    from trainer.oakland_files import read_cloud  # every format of stacklsh.io, and the Oakland files
    from worker.runtime import reuse_freed_memory

    kind = _classify_output(args.input, args.out)
    # each stage's arrays reuse the memory the last one freed, instead of faulting fresh pages in
    reuse_freed_memory()
    model = load_model(args.model, estimator=False)  # labels only: no scikit-learn to import
    t0 = time.perf_counter()
    if Path(args.input).suffix.lower() in (".las", ".laz") and kind in ("las", "npy"):
        # any size: read in chunks, labelled in tiles, written as it goes
        with _naming_the_input(args.input):
            summary = classify_las(model, args.input, args.out, tile_points=TILE_POINTS if args.tile_points is None else args.tile_points, point_format=args.point_format,
                                   work_dir=args.work_dir, progress=point_progress(not args.quiet))
        if summary.moved_from is not None:
            print(f"stacklsh classify: note: point format {summary.moved_from} keeps classes in 5 bits (0-31) and the model "
                  f"writes larger codes; {args.out} has point format {summary.point_format} (LAS 1.4) with the same fields",
                  file=sys.stderr)
        n, what = summary.points, ("labels" if kind == "npy" else f"LAS classification (codes of the model's class table, point format {summary.point_format})")
        detail = f" in {summary.tiles} tile{'s' if summary.tiles != 1 else ''}"
        if summary.withheld:
            detail += f" ({summary.withheld:,} flagged withheld: " + ("label 255)" if kind == "npy" else "their classification kept)")
        uniform = summary.uniform_attributes
    else:
        with _naming_the_input(args.input):
            cloud = read_cloud(args.input)
            uniform = uniform_attributes(model.attributes, cloud.fields, len(cloud.points))
            labels = tiled_labels(model, cloud.points, fields=cloud.fields, tile_points=LABEL_TILE_POINTS if args.tile_points is None else args.tile_points,
                                  progress=point_progress(not args.quiet))
        # a LAS point flagged withheld (its code WITHHELD): not to be processed, so no label (255, KITTI code 0)
        withheld = (cloud.labels == WITHHELD) if Path(args.input).suffix.lower() in (".las", ".laz") else np.zeros(len(labels), bool)
        labels[withheld] = UNLABELLED
        # a file's rows that are no point (NaN x, y, z in a PCD, PLY or npy: no return) keep their places, with
        # label 255 (KITTI code 0)
        if kind == "ply":
            write_ply(args.out, cloud.on_file_rows(cloud.points, np.nan), cloud.on_file_rows(labels, 255))
            what = "points and labels"
        elif kind == "label":
            # a model without a table has Oakland's classes, as the LAS outputs write them
            codes = (model.classes_table() or OAKLAND_TABLE).codes_of(labels)
            codes[withheld] = 0  # as a row without a return: SemanticKITTI's "unlabeled"
            write_kitti_labels(args.out, cloud.on_file_rows(codes, 0))
            what = "SemanticKITTI labels (codes of the model's class table)"
        else:
            with atomic_writer(args.out) as f:  # like the .ply and .las outputs: whole or not at all
                np.save(f, cloud.on_file_rows(labels, 255))
            what = "labels"
        n, detail = len(labels), (f" ({int(withheld.sum()):,} flagged withheld: label {0 if kind == 'label' else 255})" if withheld.any() else "")
        if cloud.rows is not None:
            skipped = cloud.file_rows - len(cloud.rows)
            detail = f" ({skipped:,} rows of the file without a return: label {0 if kind == 'label' else 255})"
    seconds = time.perf_counter() - t0
    if uniform:
        print(f"stacklsh classify: note: {uniform_note(Path(args.input).name, uniform)}", file=sys.stderr)
    print(f"{n:,} points labelled{detail} in {seconds:.2f} s ({n / seconds:,.0f} points/s, read to written); {what} written to {args.out}")
    return 0
