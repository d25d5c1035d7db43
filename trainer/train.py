"""``stacklsh train``: the best configuration (:data:`stacklsh.configs.BEST`) fitted on
labelled files of your own (:func:`train_files`) or on Oakland's training set
(:func:`train_oakland`, the benchmark's shortcut), both through :func:`fit_model`:
:meth:`~stacklsh.stacked.StackedLSH.fit_clouds` under a progress bar."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stacklsh.attributes import ATTRIBUTES
from stacklsh.classes import OAKLAND_TABLE, UNLABELLED, ClassTable
from stacklsh.configs import BEST
from stacklsh.io.lastiles import TILE_POINTS
from stacklsh.snapshot import save_model
from stacklsh.spacing import SpacingSample
from stacklsh.stacked import StackedLSH
from trainer import oakland
from trainer.defaults import DEFAULT_MAX_POINTS
from trainer.files import FileCodes, LabelledFiles, class_counts, expand_inputs, note, training_table, unread_note
from trainer.metrics import scores


def best_estimator(table: ClassTable, *, features: str | None = None, bits: int | None = None, scale="auto",
                   attributes: tuple[str, ...] = (), online_replay: float | None = None) -> StackedLSH:
    """BEST's model for the classes of ``table`` (``features``, ``bits``, ``online_replay``:
    overrides; the last is what a fleet started from the model replays), its
    lengths scaled by ``scale``: "auto" (from the training clouds' point spacing) or a power
    of two; ``attributes``: the per-point attributes it learns from, none by default. The
    core model, not scikit-learn's estimator: it fits and saves the same, and a training run
    is spared scikit-learn's import (some 2 s of a command's start)."""
    config = replace(BEST, bits=BEST.bits if bits is None else bits, features=features or BEST.features)
    overrides = {} if online_replay is None else {"online_replay": online_replay}
    model = StackedLSH(**config.params(class_table=table.to_doc(), scale=scale, attributes=tuple(attributes), **overrides))
    model.validate_params()  # a bad --bits or --scale is refused before any file is read
    return model


class Steps:
    """A tqdm bar that shows the step going on; each step started completes the one before."""

    def __init__(self, bar):
        self.bar, self.started = bar, False

    def start(self, text: str) -> None:
        if self.started:
            self.bar.update()
        self.bar.set_postfix_str(text, refresh=True)
        self.started = True

    def finish(self) -> None:
        if self.started:
            self.bar.update()
        self.started = False


def _step_names(names, steps: Steps):
    """The ``on_step`` of a fit that shows its steps in the bar, ``names`` naming the clouds."""

    def on_step(step, index):
        where = f" of {names[index]} ({index + 1}/{len(names)})" if index is not None else ""
        steps.start({"spacing": "point spacing", "features": "features", "choose": "choosing b and h by information gain", "local": "fitting the local learners", "context": "context",
                     "final": "fitting the final classifier"}[step] + where)

    return on_step


def fit_model(model: StackedLSH, clouds, names, steps: Steps, *, max_points: int | None = DEFAULT_MAX_POINTS, point_spacing: float | None = None) -> float:
    """Fit ``model`` on ``clouds`` (see ``fit_clouds``; ``names`` name them in the bar); the
    seconds it took."""
    t0 = time.perf_counter()
    model.fit_clouds(clouds, max_points=max_points, point_spacing=point_spacing, on_step=_step_names(names, steps))
    return time.perf_counter() - t0


def fit_step_count(model: StackedLSH, n_clouds: int, *, measured: bool = False) -> int:
    """The steps :func:`fit_model` shows for ``n_clouds`` clouds: for an "auto" scale not
    ``measured`` by the caller, a pass that measures the spacing; a pass over each cloud (two
    when stacked), the choice of an "auto" bits or radius, then the local learners (and the
    final classifier)."""
    passes = 2 if model.stacked else 1
    spacing = n_clouds if model.scale == "auto" and not measured else 0
    return spacing + n_clouds * passes + passes + (1 if "auto" in (model.bits, model.hamming_radius) else 0)


def _summary(model, out, fit_seconds, names, n_points, labelled) -> dict:
    table = model.classes_table()
    learned = model.class_counts_
    return {
        "model": str(out), "bytes": Path(out).stat().st_size, "method": BEST.method, "bits": model.bits_,
        "features": model.features, "attributes": list(model.attributes), "scale": model.scale_, "point_spacing_m": getattr(model, "point_spacing_", None),
        "fit_seconds": round(fit_seconds, 2), "files": list(names), "points": int(n_points),
        "classes": [
            {"index": i, "name": spec.name, "reads": list(spec.reads), "writes": spec.writes,
             "labelled": int(labelled[i]), "learned": int(learned[i])}
            for i, spec in enumerate(table.classes)
        ],
        "points_learned": int(model.points_learned_),
    }


def training_attributes(scans: list[FileCodes], attributes: tuple[str, ...] | None) -> tuple[str, ...]:
    """The per-point attributes a training run learns from: ``attributes`` when given
    (ValueError naming the first file that does not carry one of them), else every attribute
    that all the files carry."""
    if attributes is None:
        return tuple(a for a in ATTRIBUTES if all(a in s.attributes for s in scans))
    for s in scans:
        lacking = [a for a in attributes if a not in s.attributes]
        if lacking:
            raise ValueError(f"{s.path.name}: --attributes asks for {', '.join(lacking)}, and this file does not carry "
                             f"{', '.join(f for a in lacking for f in ATTRIBUTES[a])} (it carries {', '.join(s.attributes) or 'no attribute'})")
    return tuple(attributes)


def train_files(inputs, out, *, classes=None, features=None, bits=None, scale="auto", attributes=None, max_points=DEFAULT_MAX_POINTS,
                tile_points=TILE_POINTS, progress=True, scheduler: str | None = None, workers: int | None = None,
                online_replay: float | None = None) -> dict:
    """Train BEST on the labelled files and folders ``inputs`` (see :mod:`trainer.files`) and
    write the model to ``out``; a summary of what was learned.

    ``scale``: "auto" scales the model's lengths by the files' point spacing, measured as
    they are first read; a power of two fixes it.

    ``classes``: a class table file, else the table of the codes present. ``attributes``:
    the per-point attributes learned from (:data:`stacklsh.attributes.ATTRIBUTES`; ``()``:
    geometry alone), else those every file carries (:func:`training_attributes`; stderr
    says which). A LAS/LAZ file of
    more than ``tile_points`` points is read in chunks and learned tile by tile. Notes for the
    user (files skipped, codes not read, classes without a point) go to stderr. ValueError
    naming the file for bad input, before any training.

    ``scheduler`` (a Dask scheduler's address) or ``workers`` (a local Dask cluster's): the
    inputs are the LAS/LAZ tiles of one survey, learned as one merged cloud, each tile's
    features computed on the cluster with a halo from the tiles beside
    (:func:`trainer.survey.fit_survey`).
    """
    paths, notes = expand_inputs(inputs)
    for line in notes:
        note(line)
    files = LabelledFiles(paths, tile_points=tile_points)
    names = [p.name for p in paths]
    spacing = SpacingSample() if scale == "auto" else None
    with tqdm(total=len(paths), desc="reading", unit="file", disable=not progress) as bar:
        steps = Steps(bar)
        scans = files.scan(lambda i: steps.start(names[i]), spacing)
        steps.finish()
    table = training_table(scans, classes)
    chosen = training_attributes(scans, attributes)
    model = best_estimator(table, features=features, bits=bits, scale=scale, attributes=chosen, online_replay=online_replay)
    if attributes is None:
        note(f"per-point attributes learned from: {', '.join(chosen)}, which every training file carries (--attributes to choose)" if chosen
             else "per-point attributes learned from: none (no attribute is carried by every training file)")
    point_spacing = spacing.spacing() if spacing is not None else None
    model.choose_scale(point_spacing)  # the reach, and so the tiles' halo, follows the scale
    labelled = class_counts(scans, table, len(table))
    message = unread_note(scans, table, "geometry only (not trained on)")
    if message:
        note(message)
    for spec, n in zip(table.classes, labelled, strict=True):
        if n == 0:
            note(f"class {spec.name!r} (reads {', '.join(map(str, spec.reads))}): no labelled point in the training files; the model will not predict it")
    files.table, files.attributes = table, model.attributes
    if scheduler is not None or workers is not None:
        from trainer.survey import fit_survey

        fit_seconds = _fit_and_write(model, out, len(paths), progress, lambda steps: fit_survey(
            model, inputs, table, scheduler=scheduler, workers=workers, max_points=max_points, point_spacing=point_spacing, tile_points=tile_points,
            on_step=_step_names(names, steps)))
        return _summary(model, out, fit_seconds, names, sum(s.points for s in scans), labelled)
    with files:
        files.split(model.reach, progress=progress)  # large LAS/LAZ files: tiles with the model's halo
        clouds = [files.name(j) for j in range(len(files))]
        fit_seconds = _fit_and_write(model, out, len(clouds), progress, lambda steps: fit_model(
            model, files, clouds, steps, max_points=max_points, point_spacing=point_spacing))
    return _summary(model, out, fit_seconds, names, sum(s.points for s in scans), labelled)


def _fit_and_write(model, out, n_clouds: int, progress: bool, fit) -> float:
    """``fit(steps)`` under a bar of its steps, then the model written to ``out``; the fit's seconds."""
    with tqdm(total=fit_step_count(model, n_clouds, measured=True) + 1, desc="train", unit="step", disable=not progress) as bar:
        steps = Steps(bar)
        t0 = time.perf_counter()
        fit(steps)
        fit_seconds = time.perf_counter() - t0
        steps.start(f"writing {Path(out).name}")
        save_model(model, out)
        steps.finish()
    return fit_seconds


def train_oakland(data_dir, out, *, features=None, bits=None, scale="auto", max_points=DEFAULT_MAX_POINTS, progress=True,
                  online_replay: float | None = None) -> dict:
    """Train BEST on Oakland's training set (part3_an, labelled at the protocol's 36,397
    points), write it to ``out`` and score it on the test cloud (part3_am); the summary of
    :func:`train_files` with ``test``, the test cloud's scores. An "auto" ``scale`` is 1 on
    part3_an: its spacing is the reference (:data:`~stacklsh.featureset.REFERENCE_SPACING`)."""
    model = best_estimator(OAKLAND_TABLE, features=features, bits=bits, scale=scale, online_replay=online_replay)
    total = 1 + fit_step_count(model, 1) + 1 + 2
    with tqdm(total=total, desc="train", unit="step", disable=not progress) as bar:
        steps = Steps(bar)
        steps.start("reading the training cloud")
        train = oakland.load_train(data_dir)
        fit_seconds = fit_model(model, [(train.points, train.labels)], [train.name], steps, max_points=max_points)
        steps.start(f"writing {Path(out).name}")
        save_model(model, out)
        steps.start("reading the test cloud")
        test = oakland.load_test(data_dir)
        steps.start("scoring the test cloud")
        result = scores(test.labels, model.predict(test.points), OAKLAND_TABLE.names)
        steps.finish()
    labelled = np.bincount(train.labels[train.labels != UNLABELLED], minlength=len(OAKLAND_TABLE))
    summary = _summary(model, out, fit_seconds, [train.name], len(train), labelled)
    summary["test"] = {"cloud": test.name, **result}
    return summary


def _scale_text(summary: dict) -> str:
    """The scale of a summary, with the point spacing it was chosen by."""
    spacing = summary.get("point_spacing_m")
    return f"{summary['scale']:g}" + (f" (point spacing {spacing:.3f} m)" if spacing is not None else "")


def format_summary(summary: dict) -> str:
    """What ``stacklsh train`` prints: the model written, its classes and their point counts,
    the fit time (and, for Oakland, the test accuracy)."""
    n_files = len(summary["files"])
    reads = [" ".join(map(str, c["reads"])) for c in summary["classes"]]
    name_width, reads_width = max([26] + [len(c["name"]) for c in summary["classes"]]), max([12] + [len(r) for r in reads])  # a column as wide as its longest entry
    lines = [
        f"fitted {summary['method']} b={summary['bits']} ({summary['features']} features) at scale {_scale_text(summary)} in {summary['fit_seconds']:.1f} s "
        f"on {n_files} {'cloud' if n_files == 1 else 'clouds'} ({summary['points']:,} points, {summary['points_learned']:,} labelled points learned); "
        f"model written to {summary['model']} ({summary['bytes'] / 1e6:.1f} MB)",
        f"per-point attributes: {', '.join(summary['attributes']) or 'none (geometry alone)'}",
        f"{'class':<5} {'name':<{name_width}} {'reads':<{reads_width}} {'writes':>6} {'labelled':>11} {'learned':>11}",
    ]
    for c, read in zip(summary["classes"], reads, strict=True):
        lines.append(f"{c['index']:<5} {c['name']:<{name_width}} {read:<{reads_width}} {c['writes']:>6} {c['labelled']:>11,} {c['learned']:>11,}")
    if "test" in summary:
        t = summary["test"]
        lines.append(f"test ({t['cloud'].rsplit('_', 1)[-1]}): overall accuracy {t['overall_accuracy']:.4f}, mean F1 {t['mean_f1']:.4f}, "
                     f"mean IoU {t['mean_iou']:.4f}")
    return "\n".join(lines)
