"""Reports of accuracy: the paper's Table 1 on Oakland 3-D (every method, paper features and
ours, :func:`run_oakland`; the wider test set per cloud and pooled; leave-one-cloud-out rows,
:func:`leave_one_out`), and a trained model scored on labelled files of your own
(:func:`evaluate_files`); their text tables, JSON and plots."""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.svm import SVC
from tqdm import tqdm

from stacklsh.attributes import missing_message, uniform_note
from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED, WITHHELD
from stacklsh.configs import BEST, Config, model_for
from stacklsh.display import UNLABELLED_COLOUR, class_colours, rgb_bytes, thinned
from stacklsh.features import compute_features
from stacklsh.featureset import FeatureConfig
from trainer import oakland
from trainer.defaults import DEFAULT_LOCO_MAX_POINTS
from trainer.files import LabelledFiles, check_read, expand_inputs, label_codes, note, unread_note
from trainer.metrics import scores
from trainer.train import Steps, fit_model, fit_step_count

#: the part3 clouds the leave-one-cloud-out models learn from (each fully labelled)
LOCO_TRAIN_PARTS = ("aj", "ak", "al", "am", "an", "ao", "ap")

#: the clouds each scored by a model of the others: am (at the protocol's test points) and the wider set
LOCO_SCORED_PARTS = ("am", *oakland.WIDER_PARTS)

#: the most points a top-down picture draws of a scored cloud (more are thinned, evenly)
TOPDOWN_POINTS = 400_000


@dataclass(frozen=True)
class ScoredCloud:
    """A scored cloud, for its top-down picture: points, truth (255: not scored) and predictions."""

    name: str
    points: np.ndarray
    truth: np.ndarray
    predicted: np.ndarray

    @classmethod
    def of(cls, name: str, points, truth, predicted) -> ScoredCloud:
        """The cloud kept to :data:`TOPDOWN_POINTS` of its points (what its picture draws)."""
        keep = thinned(len(points), TOPDOWN_POINTS)
        if keep is not None:
            points, truth, predicted = points[keep], truth[keep], predicted[keep]
        return cls(name, np.asarray(points[:, :3], np.float64), np.asarray(truth, np.uint8), np.asarray(predicted, np.uint8))


@dataclass(frozen=True)
class Row:
    """One row of Table 1: a method, its bits (or ``"auto"``: the estimator picks them and
    the radius by information gain), the paper's accuracy (None beyond the paper), its
    feature set and its Hamming radius."""

    method: str
    bits: int | str
    paper: float | None
    title: str
    features: str = "paper"
    hamming_radius: int = 1


#: The paper's Table 1, in its order.
PAPER_ROWS = (
    Row("majority", 0, 0.748, "Majority Classifier"),
    Row("libsvm-global", 0, 0.893, "Linear SVM (libsvm)"),
    Row("linear-svm-global", 0, 0.897, "Linear SVM (liblinear)"),
    Row("lsh-majority", 10, 0.827, "Locally Hashed Majority (LSH-10bit)"),
    Row("lsh-knn", 9, 0.870, "Locally Hashed 5-NN (LSH-9bit)"),
    Row("lsh-svm", 8, 0.891, "Locally Hashed SVM (LSH-8bit+liblinear)"),
    Row("lsh-svm", 4, 0.903, "Locally Hashed SVM (LSH-4bit+liblinear)"),
    Row("stacked-lsh-knn", 9, 0.912, "Stacked Locally Hashed 5-NN (LSH-9bit)"),
    Row("stacked-lsh-svm", 4, 0.928, "Stacked Locally Hashed SVM (LSH-4bit)"),
    Row("stacked-lsh-svm", 8, 0.929, "Stacked Locally Hashed SVM (LSH-8bit)"),
)

#: Our configuration beyond the paper: same structure, extended features.
EXTENDED_ROWS = tuple(
    Row(r.method, r.bits, r.paper, r.title, "extended")
    for r in PAPER_ROWS
    if r.method in ("majority", "linear-svm-global", "lsh-svm", "stacked-lsh-knn", "stacked-lsh-svm")
)

#: The compact set (the extended one without its 0.5 m image): the fleet's, and BEST's at
#: BEST's Hamming radius.
COMPACT_ROWS = tuple(
    Row(r.method, r.bits, r.paper, r.title, "compact", hamming_radius=h) for r in PAPER_ROWS if (r.method, r.bits) == ("stacked-lsh-svm", 8)
    for h in sorted({1, BEST.hamming_radius})
)

#: Our variant of the paper's features, the spin image about +z (feature set "paper-z"),
#: beside the paper's rows: the global linear SVM and the stacked LSH SVMs.
PAPER_Z_ROWS = tuple(
    Row(r.method, r.bits, r.paper, r.title, "paper-z") for r in PAPER_ROWS if r.method in ("linear-svm-global", "stacked-lsh-svm")
)

#: every row ``stacklsh eval oakland`` runs, in the order it prints them
#: The paper's future work: the best row with b and h chosen by held-out information gain
#: on the training cloud (``bits="auto"``, ``hamming_radius="auto"``).
AUTO_ROWS = (Row("stacked-lsh-svm", "auto", None, "Stacked LSH SVM (b and h by information gain)", "compact"),)

ALL_ROWS = PAPER_ROWS + PAPER_Z_ROWS + EXTENDED_ROWS + COMPACT_ROWS + AUTO_ROWS


class LibsvmGlobal:
    """A global linear SVM from libsvm (sklearn's SVC), the paper's second row.

    libsvm's kernel solver grows with the square of the training set; ``max_train`` rows
    (a seeded sample, every class kept in proportion) keep it to minutes.
    """

    def __init__(self, features="paper", C=0.1, max_train=12_000, random_state=0):
        self.features, self.C, self.max_train, self.random_state = features, C, max_train, random_state

    def fit(self, points, labels, *, point_features):
        train = np.flatnonzero(labels != UNLABELLED)
        if len(train) > self.max_train:
            train = np.sort(np.random.default_rng(self.random_state).choice(train, self.max_train, replace=False))
        F = point_features
        self.mean_, self.scale_ = F.mean(axis=0), np.where(F.std(axis=0) > 1e-9, F.std(axis=0), 1.0)
        self.svc_ = SVC(kernel="linear", C=self.C, cache_size=2000, decision_function_shape="ovr")
        self.svc_.fit((F[train] - self.mean_) / self.scale_, labels[train])
        return self

    def predict(self, points, *, point_features):
        return self.svc_.predict((point_features - self.mean_) / self.scale_).astype(np.uint8)


class FeatureCache:
    """Features of each cloud, computed once per feature set, with the time they took."""

    def __init__(self):
        self._store = {}

    def get(self, cloud: oakland.LabelledCloud, features: str):
        key = (cloud.name, features)
        if key not in self._store:
            t0 = time.perf_counter()
            F, report = compute_features(cloud.points, FeatureConfig.named(features))
            self._store[key] = (F, time.perf_counter() - t0, report)
        return self._store[key]


def part_name(cloud: oakland.LabelledCloud) -> str:
    """The part of a part3 cloud (``"aj"`` for ``oakland_part3_aj``); any other name as it is."""
    return cloud.name.removeprefix("oakland_part3_")


def _plain(value):
    """A numpy scalar as the Python number JSON writes; a list or dict of them, element-wise."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value.item() if isinstance(value, np.generic) else value


def information_gain(model) -> dict | None:
    """What an estimator fitted with ``bits="auto"`` (or ``hamming_radius="auto"``) chose: the
    candidates it weighed (``information_gains_``: bits, hamming_radius, gain_bits) and the
    bits and radius it kept; None for a model without ``information_gains_``."""
    gains = getattr(model, "information_gains_", None)
    if gains is None:
        return None
    return {"candidates": _plain(list(gains)),
            "chosen": {"bits": _plain(getattr(model, "bits_", None)), "hamming_radius": _plain(getattr(model, "hamming_radius_", None))}}


def evaluate_row(row: Row, train, test, wider, cache: FeatureCache, majority_train=None, predictions: list | None = None) -> dict:
    """Fit one row on the training cloud; score it on the test cloud and the wider test set
    (``result["wider"]``: pooled, and per cloud under ``per_cloud``, keyed by part). The
    test cloud's predictions are appended to ``predictions`` when given."""
    F_train, feat_train_s, _ = cache.get(train, row.features)
    if row.method == "libsvm-global":
        model = LibsvmGlobal(row.features)
    else:
        # "auto": b and h both chosen, by held-out information gain
        model = model_for(row.method, row.bits, row.features, hamming_radius="auto" if row.bits == "auto" else row.hamming_radius)
    fit_labels = train.labels
    if row.method == "majority" and majority_train is not None:
        # the node_features subset was thinned per class (vegetation outnumbers ground in it
        # by 50 points); the scene's majority, as in the paper, counts the whole labelled cloud
        fit_labels = majority_train.labels
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(train.points, fit_labels, point_features=F_train)
    fit_s = time.perf_counter() - t0 + feat_train_s
    F_test, feat_test_s, _ = cache.get(test, row.features)
    t0 = time.perf_counter()
    predicted = model.predict(test.points, point_features=F_test)
    predict_s = time.perf_counter() - t0 + feat_test_s
    if predictions is not None:
        predictions.append(predicted)
    result = {
        "method": row.method,
        "bits": row.bits,
        "features": row.features,
        "hamming_radius": "auto" if row.bits == "auto" else row.hamming_radius,
        "title": row.title,
        "paper_overall_accuracy": row.paper,
        **scores(test.labels, predicted, OAKLAND_CLASSES),
        "fit_seconds": round(fit_s, 2),
        "predict_seconds": round(predict_s, 3),
        "points_predicted": int(len(test.points)),
    }
    gain = information_gain(model)
    if gain is not None:
        result["information_gain"] = gain
    if wider:
        truth, pred, per_cloud, seconds, n = [], [], {}, 0.0, 0
        for cloud in wider:
            F, fs, _ = cache.get(cloud, row.features)
            t0 = time.perf_counter()
            pred.append(model.predict(cloud.points, point_features=F))
            seconds += time.perf_counter() - t0 + fs
            truth.append(cloud.labels)
            n += len(cloud.points)
            per_cloud[part_name(cloud)] = scores(truth[-1], pred[-1], OAKLAND_CLASSES)
        wide = scores(np.concatenate(truth), np.concatenate(pred), OAKLAND_CLASSES)
        wide.update(clouds=[c.name for c in wider], predict_seconds=round(seconds, 3), points_predicted=n, per_cloud=per_cloud)
        result["wider"] = wide
    return result


def _config_of(config: Config) -> dict:
    return {"method": config.method, "bits": config.bits, "features": config.features, "hamming_radius": config.hamming_radius}


def leave_one_out(clouds, scored, cache: FeatureCache, *, config: Config = BEST, max_points: int | None = DEFAULT_LOCO_MAX_POINTS,
                  pooled=oakland.WIDER_PARTS, progress: bool = True) -> dict:
    """Leave-one-cloud-out rows: for each cloud X of ``scored``, ``config``'s estimator fitted
    (``fit_clouds``, at most ``max_points`` labelled points) on every cloud of ``clouds`` but X,
    then scored on ``scored[X]``.

    Parameters
    ----------
    clouds : dict of str to LabelledCloud
        The training clouds by part, in order, each as labelled as it may be learned from.
    scored : dict of str to LabelledCloud
        The cloud scored for each part left out, by part: the same points as ``clouds[part]``
        where both hold it (their features are shared through ``cache``, by cloud name), its
        labels the points scored.
    cache : FeatureCache
        Each cloud's features, computed once for every fit (and the Table 1 rows).
    pooled : sequence of str
        The parts whose predictions are also scored together (``pooled_wider``).

    Returns
    -------
    dict
        ``configuration``, ``max_points``, ``clouds`` (part left out: the scores of
        :func:`trainer.metrics.scores`, with ``trained_on``, ``points_learned``,
        ``fit_seconds``, ``predict_seconds``) and ``pooled_wider`` (the parts of ``pooled``
        that were scored, their predictions pooled; None when none was).
    """
    features = config.features
    names = list(clouds)
    for part in tqdm(names, desc="features", unit="cloud", disable=not progress):
        cache.get(clouds[part], features)
    results, truth, pred = {}, [], []
    for held in scored:
        trained_on = [p for p in names if p != held]
        model = config.estimator()
        with tqdm(total=fit_step_count(model, len(trained_on)) + 1, desc=f"leave out {held}", unit="step", disable=not progress) as bar:
            steps = Steps(bar)
            fit_clouds = [(clouds[p].points, clouds[p].labels, cache.get(clouds[p], features)[0]) for p in trained_on]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit_s = fit_model(model, fit_clouds, trained_on, steps, max_points=max_points)
            steps.start(f"scoring {held}")
            cloud = scored[held]
            t0 = time.perf_counter()
            predicted = model.predict(cloud.points, point_features=cache.get(cloud, features)[0])
            predict_s = time.perf_counter() - t0
            steps.finish()
        results[held] = {**scores(cloud.labels, predicted, OAKLAND_CLASSES), "trained_on": trained_on,
                         "points_learned": int(model.points_learned_), "fit_seconds": round(fit_s, 2),
                         "predict_seconds": round(predict_s, 3)}
        if held in pooled:
            truth.append(cloud.labels)
            pred.append(predicted)
    wide = None
    if truth:
        wide = scores(np.concatenate(truth), np.concatenate(pred), OAKLAND_CLASSES)
        wide["clouds"] = [p for p in scored if p in pooled]
    return {"configuration": _config_of(config), "max_points": max_points, "clouds": results, "pooled_wider": wide}


def run_oakland(data_dir, rows=ALL_ROWS, *, wider: bool = True, loco: bool = False,
                loco_max_points: int | None = DEFAULT_LOCO_MAX_POINTS, best: Config = BEST, progress: bool = True,
                scored_clouds: list | None = None) -> dict:
    """Every row of ``rows`` on the paper's protocol; the report as a dict (see README).

    ``wider``: score each row on the wider test set too (per cloud and pooled). ``loco``: add
    the leave-one-cloud-out rows of ``best`` (:func:`leave_one_out` over the part3 clouds,
    ``loco_max_points`` a fit; ``stacklsh eval oakland`` turns them on unless ``--no-loco``).
    ``best``: the configuration of the per-cloud table and of those rows, :data:`BEST` (what
    ``stacklsh train oakland`` trains). ``scored_clouds``: a list to which the test cloud, scored by
    the most accurate row, is appended (a :class:`ScoredCloud`, for :func:`write_plots`)."""
    train = oakland.load_train(data_dir)
    test = oakland.load_test(data_dir)
    majority_train = oakland.load_raw_labelled(data_dir, "an")
    wider_clouds = oakland.load_wider(data_dir) if wider else []
    cache = FeatureCache()
    results, predictions = [], []
    bar = tqdm(rows, desc="Table 1", unit="row", disable=not progress)
    for row in bar:
        bar.set_postfix_str(f"{row.method} b={row.bits} h={row.hamming_radius} {row.features}")
        results.append(evaluate_row(row, train, test, wider_clouds, cache, majority_train, predictions))
    if scored_clouds is not None and results:
        top = results.index(most_accurate(results))  # the row of the confusion matrix write_plots draws
        scored_clouds.append(ScoredCloud.of(test.name, test.points, test.labels, predictions[top]))
    report = {
        "dataset": "oakland3d",
        "protocol": "train: oakland_part3_an_rf.node_features within part3_an; test: am.pcd within part3_am",
        "classes": list(OAKLAND_CLASSES),
        "test_points_scored": int((test.labels != UNLABELLED).sum()),
        "wider_test": [c.name for c in wider_clouds],
        "best": _config_of(best),
        "rows": results,
    }
    if loco:
        known = {part_name(c): c for c in [majority_train, *wider_clouds]}
        clouds = {p: known[p] if p in known else oakland.load_raw_labelled(data_dir, p) for p in LOCO_TRAIN_PARTS}
        scored = {p: test if p == "am" else clouds[p] for p in LOCO_SCORED_PARTS}
        report["leave_one_out"] = leave_one_out(clouds, scored, cache, config=best, max_points=loco_max_points, progress=progress)
    return report


def evaluate_files(model_path, inputs, *, progress: bool = True, scored_clouds: list | None = None) -> dict:
    """Score the model of ``model_path`` on labelled files (the inputs of
    :func:`trainer.files.expand_inputs`): per file and pooled, the scores of
    :func:`trainer.metrics.scores`. File codes go through the model's class table; points of
    a code it does not read are not scored, and stderr says how many. ValueError
    naming the file for a file without a point to score, before any is labelled.
    ``scored_clouds``: a list to which each file, scored, is appended (a :class:`ScoredCloud`, for
    :func:`write_plots`)."""
    from stacklsh.snapshot import load_model

    model = load_model(model_path, estimator=False)  # it only labels
    table = model.classes_table()
    names = model.class_names()
    paths, notes = expand_inputs(inputs)
    for line in notes:
        note(line)
    files = LabelledFiles(paths)
    with tqdm(total=2 * len(paths), desc="eval", unit="step", disable=not progress) as bar:

        def reading(i):
            if i:
                bar.update()
            bar.set_postfix_str(f"reading {paths[i].name}")

        scans = files.scan(reading)  # every file checked before any is labelled
        bar.update()
        check_read(scans, table, "score", len(names))
        per_file, truth, predicted, seconds = [], [], [], 0.0
        for i, path in enumerate(paths):
            bar.set_postfix_str(f"labelling {path.name}")
            points, codes, fields = files.read(i)
            # the scan found which attributes the file carries; one it holds but does not carry is uniform
            uniform = () if missing_message(model.attributes, fields, len(points)) else tuple(a for a in model.attributes if a not in scans[i].attributes)
            if uniform:
                note(uniform_note(path.name, uniform))
            labels = label_codes(table, codes, len(names))
            t0 = time.perf_counter()
            try:
                pred = model.predict(points, fields=fields)
            except ValueError as exc:
                raise ValueError(f"{path.name}: {exc}") from None
            took = time.perf_counter() - t0
            seconds += took
            if scored_clouds is not None:
                scored_clouds.append(ScoredCloud.of(path.name, points, labels, pred))
            kept = labels != UNLABELLED
            truth.append(labels[kept])
            predicted.append(pred[kept])
            read = scans[i].read_by(table, len(names))
            unread = {str(c): n for c, n in sorted(scans[i].codes.items()) if c not in read and c != WITHHELD}
            per_file.append({"file": path.name, "path": str(path), "points": len(points), **scores(labels, pred, names),
                             "codes_not_scored": unread, "withheld_points": scans[i].codes.get(WITHHELD, 0),
                             "predict_seconds": round(took, 3)})
            bar.update()
    message = unread_note(scans, table, "not scored", len(names))
    if message:
        note(message)
    pooled = scores(np.concatenate(truth), np.concatenate(predicted), names)
    pooled.update(files=len(paths), points=sum(f["points"] for f in per_file), withheld_points=sum(f["withheld_points"] for f in per_file),
                  predict_seconds=round(seconds, 3))
    return {
        "model": str(model_path),
        "configuration": {k: v for k, v in model.describe().items() if k != "classes"},
        "classes": names,
        "class_table": table.to_doc() if table is not None else None,
        "files": per_file,
        "pooled": pooled,
    }


def format_files_table(report: dict) -> str:
    """A files report as text: each file and the pooled scores, then per-class scores pooled and
    the classes the mean IoU is over."""
    width = max([len("pooled")] + [len(f["file"]) for f in report["files"]])
    head = f"{'file':<{width}} {'points':>11} {'scored':>11} {'accuracy':>9} {'mean F1':>8} {'mean IoU':>9} {'pred s':>8}"
    lines = [head, "-" * len(head)]
    for f in [*report["files"], {**report["pooled"], "file": "pooled"}]:
        lines.append(f"{f['file']:<{width}} {f['points']:>11,} {f['points_scored']:>11,} {f['overall_accuracy']:>9.4f} "
                     f"{f['mean_f1']:>8.4f} {f['mean_iou']:>9.4f} {f['predict_seconds']:>8.2f}")
    name_width = max(len("class"), *(len(c) for c in report["classes"]))
    head = f"{'class':<{name_width}} {'precision':>9} {'recall':>7} {'F1':>7} {'IoU':>7} {'support':>11}"
    lines += ["", head, "-" * len(head)]
    for name in report["classes"]:
        c = report["pooled"]["per_class"][name]
        lines.append(f"{name:<{name_width}} {c['precision']:>9.4f} {c['recall']:>7.4f} {c['f1']:>7.4f} {c['iou']:>7.4f} {c['support']:>11,}")
    lines.append(f"mean IoU over the {report['pooled']['iou_classes']} of {len(report['classes'])} classes in the scored truth or predicted; "
                 "mean F1 over every class")
    return "\n".join(lines)


def _row_cells(r: dict) -> list[str]:
    """The printed cells of one report row, in table order."""
    return [
        r["method"], _bits_cell(r), r["features"],
        f"{r['paper_overall_accuracy']:.3f}" if r["paper_overall_accuracy"] is not None else "-",
        f"{r['overall_accuracy']:.3f}", f"{r['mean_f1']:.3f}", f"{r['mean_iou']:.3f}",
        f"{r['per_class']['wire']['recall']:.3f}", f"{r['per_class']['pole']['recall']:.3f}",
        f"{r['wider']['overall_accuracy']:.3f}" if "wider" in r else "-",
        f"{r['fit_seconds']:.1f}", f"{r['predict_seconds']:.2f}",
    ]


def _bits_cell(r: dict) -> str:
    """A row's bits, with its Hamming radius when it is not 1 ("8 h2")."""
    h = r.get("hamming_radius", 1)
    return str(r["bits"]) if h in (1, "auto") else f"{r['bits']} h{h}"


_HEADS = ("method", "bits", "features", "paper", "ours", "mean F1", "mean IoU", "wire R", "pole R", "wider", "fit s", "pred s")
_WIDTHS = (18, 5, 9, 7, 8, 9, 9, 8, 8, 8, 8, 8)


def format_table(report: dict) -> str:
    """Table 1 as text: ours beside the paper's, with mean F1, mean IoU, wire recall and the wider test."""

    def line(cells):
        method, *rest = cells
        return f"{method:<{_WIDTHS[0]}}" + "".join(
            f" {cell:<{w}}" if head == "features" else f"{cell:>{w}}" for head, cell, w in zip(_HEADS[1:], rest, _WIDTHS[1:])
        )

    head = line(_HEADS)
    return "\n".join([head, "-" * len(head)] + [line(_row_cells(r)) for r in report["rows"]])


def most_accurate(rows: list[dict]) -> dict:
    """The row of Table 1 of the highest overall accuracy on the test cloud (the first of equals)."""
    return max(rows, key=lambda r: r["overall_accuracy"])


def best_row(report: dict) -> dict | None:
    """The row of a Table 1 report whose method, bits, features and Hamming radius are the
    report's ``best`` (:data:`BEST` for a report without it; a report or a row without a
    radius has radius 1); None when it was not run."""
    best = report.get("best") or _config_of(BEST)
    return next((r for r in report["rows"] if all(r[k] == best[k] for k in ("method", "bits", "features"))
                 and r.get("hamming_radius", 1) == best.get("hamming_radius", 1)), None)


def _an_only_scores(row: dict | None, part: str) -> dict | None:
    """The scores of the best row (trained on an alone) for a part a leave-one-out row left
    out: am's are the row's own, "pooled" its wider scores, a wider part its ``per_cloud``
    entry; None where the report lacks them."""
    if row is None:
        return None
    if part == "am":
        return row
    wide = row.get("wider")
    if wide is None:
        return None
    return wide if part == "pooled" else wide.get("per_cloud", {}).get(part)


def _class_heads(classes) -> list[str]:
    return [f"{c} {m}" for c in classes for m in ("R", "P")]


def format_wider_table(report: dict) -> str:
    """The best row on the wider test set as text: a line per cloud and one pooled, overall
    accuracy, mean F1, mean IoU and each class's recall (R) and precision (P); "" when the best row or
    its wider scores are not in the report."""
    row = best_row(report)
    if row is None or "wider" not in row:
        return ""
    wide, classes = row["wider"], report["classes"]
    heads = ["cloud", "points", "OA", "mean F1", "mean IoU", *_class_heads(classes)]
    widths = [max(6, *(len(k) for k in wide.get("per_cloud", {}))), 9, 6, 7, 8, *(max(len(h), 5) for h in heads[5:])]

    def line(cells):
        return " ".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}" for i, (c, w) in enumerate(zip(cells, widths)))

    def cells(name, s):
        return [name, f"{s['points_scored']:,}", f"{s['overall_accuracy']:.3f}", f"{s['mean_f1']:.3f}", f"{s['mean_iou']:.3f}",
                *(f"{s['per_class'][c][k]:.3f}" for c in classes for k in ("recall", "precision"))]

    title = f"wider test set, {row['method']} b={_bits_cell(row)} {row['features']} (trained on an, the protocol's points):"
    head = line(heads)
    lines = [title, head, "-" * len(head)]
    lines += [line(cells(name, s)) for name, s in wide.get("per_cloud", {}).items()]
    lines.append(line(cells("pooled", wide)))
    return "\n".join(lines)


def format_loco_table(report: dict) -> str:
    """The leave-one-cloud-out rows as text, beside the best row trained on an alone: per
    cloud left out (and the wider clouds pooled) overall accuracy, mean F1 and mean IoU of each, the
    clouds trained on and the fit time; "" without them."""
    loco = report.get("leave_one_out")
    if not loco:
        return ""
    row = best_row(report)

    def num(s, key):
        return f"{s[key]:.3f}" if s is not None else "-"

    config = loco["configuration"]
    cap = f"{loco['max_points']:,}" if loco["max_points"] is not None else "every"
    lines = [f"leave one cloud out, {config['method']} b={_bits_cell(config)} {config['features']} "
             f"(each fit on every other part3 cloud, at most {cap} labelled points; an: trained on an alone, at the protocol's "
             f"points; pooled: the wider clouds, each scored by its own fit):"]
    width = max(len("left out"), *(len(k) for k in loco["clouds"]))
    head = (f"{'left out':<{width}} {'an OA':>7} {'LOO OA':>7} {'an F1':>7} {'LOO F1':>7} {'an IoU':>7} {'LOO IoU':>7} "
            f"{'learned':>9} {'fit s':>8}  trained on")
    lines += [head, "-" * len(head)]
    entries = list(loco["clouds"].items())
    if loco.get("pooled_wider") is not None:
        entries.append(("pooled", loco["pooled_wider"]))
    for part, s in entries:
        base = _an_only_scores(row, part)
        learned = f"{s['points_learned']:,}" if "points_learned" in s else ""
        fit = f"{s['fit_seconds']:.1f}" if "fit_seconds" in s else ""
        lines.append(f"{part:<{width}} {num(base, 'overall_accuracy'):>7} {num(s, 'overall_accuracy'):>7} "
                     f"{num(base, 'mean_f1'):>7} {num(s, 'mean_f1'):>7} {num(base, 'mean_iou'):>7} {num(s, 'mean_iou'):>7} {learned:>9} {fit:>8}  {' '.join(s.get('trained_on', s.get('clouds', [])))}")
    return "\n".join(lines)


def format_information_gain(report: dict) -> str:
    """For each row whose model chose its bits or radius by information gain: the candidates
    weighed (bits, Hamming radius, gain in bits) and the choice; "" when no row did."""
    blocks = []
    for r in report["rows"]:
        gain = r.get("information_gain")
        if gain is None:
            continue
        chosen = gain["chosen"]
        lines = [f"information gain, {r['method']} b={r['bits']} {r['features']}: chose bits {chosen['bits']}, "
                 f"Hamming radius {chosen['hamming_radius']}",
                 f"{'bits':>5} {'radius':>7} {'gain (bits)':>12}", "-" * 26]
        for c in gain["candidates"]:
            mark = "  <- chosen" if (c.get("bits"), c.get("hamming_radius")) == (chosen["bits"], chosen["hamming_radius"]) else ""
            g = c.get("gain_bits")
            lines.append(f"{c.get('bits')!s:>5} {c.get('hamming_radius')!s:>7} {(f'{g:.4f}' if g is not None else '-'):>12}{mark}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def format_oakland(report: dict) -> str:
    """Everything ``stacklsh eval oakland`` prints: Table 1, then (where the report has them)
    the best row per wider cloud, the leave-one-cloud-out rows and the information gains."""
    return "\n\n".join(t for t in (format_table(report), format_wider_table(report), format_loco_table(report),
                                     format_information_gain(report)) if t)


def _confusion_figure(cm, classes, title, path) -> Path:
    """A confusion matrix as a PNG: counts in the cells, shaded by the share of each truth row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cm = np.array(cm, dtype=float)
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(classes) + 2), max(5, 0.7 * len(classes) + 1.5)))
    norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(classes)):
        for j in range(len(classes)):
            ax.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black", fontsize=8)
    ax.set_xticks(range(len(classes)), classes, rotation=30, ha="right")
    ax.set_yticks(range(len(classes)), classes)
    ax.set_xlabel("predicted")
    ax.set_ylabel("truth")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


#: the colour of a point predicted wrong, on the prediction of a top-down picture (magenta: no class has it)
ERROR_COLOUR = "#ff00ff"


def _topdown_figure(cloud: ScoredCloud, classes, title: str, path) -> Path:
    """A scored cloud seen from above, its truth beside its prediction, coloured by class as
    the viewer colours them; on the prediction each point predicted wrong is marked (magenta,
    drawn over the rest). Points not scored (truth 255) are grey on the truth and never marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    colours = class_colours(classes)
    palette = np.repeat(rgb_bytes([UNLABELLED_COLOUR]), 256, axis=0)
    palette[:len(classes)] = rgb_bytes(colours)
    order = np.argsort(cloud.points[:, 2], kind="stable")  # the highest point of a column drawn last, as seen from above
    x, y = cloud.points[order, 0], cloud.points[order, 1]
    truth, predicted = cloud.truth[order], cloud.predicted[order]
    wrong = (truth != UNLABELLED) & (truth != predicted)
    scored = int((truth != UNLABELLED).sum())
    extent = max(float(np.ptp(x)), float(np.ptp(y)), 1.0)
    size = float(np.clip(6e4 / max(len(x), 1), 1.0, 12.0))  # marker area (pt^2): denser clouds, finer points
    fig, axes = plt.subplots(1, 2, figsize=(14, max(4.0, 7 * float(np.ptp(y)) / extent + 1.5)), sharex=True, sharey=True)
    for ax, labels, name in ((axes[0], truth, "truth"), (axes[1], predicted, "predicted")):
        ax.scatter(x, y, c=palette[labels] / 255.0, s=size, marker=".", linewidths=0, rasterized=True)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("x (m)")
    axes[1].scatter(x[wrong], y[wrong], c=ERROR_COLOUR, s=size * 2, marker=".", linewidths=0, rasterized=True)
    axes[0].set_ylabel("y (m)")
    share = wrong.sum() / max(scored, 1)
    axes[1].set_title(f"predicted: {int(wrong.sum()):,} of {scored:,} scored points wrong ({100 * share:.1f} %, magenta)")
    handles = [Patch(color=c, label=n) for n, c in zip(classes, colours)]
    handles += [Patch(color=UNLABELLED_COLOUR, label="not scored"), Patch(color=ERROR_COLOUR, label="predicted wrong")]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_plots(report: dict, out_dir, clouds=()) -> list[Path]:
    """The report's plots as PNGs in ``out_dir``. Table 1 (:func:`run_oakland`): a confusion
    matrix of the most accurate row, per-class recall gains over libsvm (Figure 8) and, with the
    leave-one-cloud-out rows, each cloud's accuracy and mean F1 trained on an alone and on
    every other cloud (``leave_one_out.png``). Files
    (:func:`evaluate_files`): the pooled confusion matrix, and one per file when there are several.
    For each of ``clouds`` (the :class:`ScoredCloud` of those functions' ``scored_clouds``), a
    top-down picture, truth beside prediction, errors marked (``topdown_<name>.png``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    classes = report["classes"]
    paths = []
    if "rows" not in report:
        pooled = report["pooled"]
        paths.append(_confusion_figure(pooled["confusion"], classes, f"{len(report['files'])} file(s): OA {pooled['overall_accuracy']:.3f}, "
                                       f"mean F1 {pooled['mean_f1']:.3f}, mean IoU {pooled['mean_iou']:.3f}", out_dir / "confusion.png"))
        if len(report["files"]) > 1:
            for f in report["files"]:
                paths.append(_confusion_figure(f["confusion"], classes, f"{f['file']}: OA {f['overall_accuracy']:.3f}, mean IoU {f['mean_iou']:.3f}",
                                               out_dir / f"confusion_{Path(f['file']).name}.png"))
        scored_by = {f["file"]: f for f in report["files"]}
    else:
        paths += _table_plots(report, out_dir)
        scored_by = {c.name: most_accurate(report["rows"]) for c in clouds}
    for cloud in clouds:
        s = scored_by[cloud.name]
        what = f"{s['method']} b={s['bits']} ({s['features']})" if "method" in s else "the model"
        paths.append(_topdown_figure(cloud, classes, f"{cloud.name}, seen from above: {what}, OA {s['overall_accuracy']:.3f}, mean IoU {s['mean_iou']:.3f}",
                                     out_dir / f"topdown_{Path(cloud.name).name}.png"))
    return paths


def _table_plots(report: dict, out_dir: Path) -> list[Path]:
    """The plots of Table 1 (:func:`write_plots`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    classes = report["classes"]
    best = most_accurate(report["rows"])
    paths = [_confusion_figure(best["confusion"], classes, f"{best['method']} b={_bits_cell(best)} ({best['features']}): OA {best['overall_accuracy']:.3f}, "
                               f"mean IoU {best['mean_iou']:.3f}", out_dir / "confusion.png")]

    base = next((r for r in report["rows"] if r["method"] == "libsvm-global" and r["features"] == "paper"), None)
    if base is not None:
        fig, ax = plt.subplots(figsize=(10, 5))
        shown = [r for r in report["rows"] if r is not base and r["method"] != "majority"]
        width = 0.8 / max(len(shown), 1)
        for k, r in enumerate(shown):
            gains = [100 * (r["per_class"][c]["recall"] - base["per_class"][c]["recall"]) / max(base["per_class"][c]["recall"], 1e-3) for c in classes]
            ax.bar(np.arange(len(classes)) + k * width, gains, width, label=f"{r['method']} b={_bits_cell(r)} {r['features']}")
        ax.axhline(0, color="black", linewidth=0.8)
        ax.set_xticks(np.arange(len(classes)) + 0.4, classes)
        ax.set_ylabel("recall gain over libsvm (%)")
        ax.set_title("Per-class accuracy improvement over libsvm (the paper's Figure 8)")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        paths.append(out_dir / "per_class_gain.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)

    loco = report.get("leave_one_out")
    if loco:
        row = best_row(report)
        parts = list(loco["clouds"]) + (["pooled"] if loco.get("pooled_wider") is not None else [])
        mine = [loco["pooled_wider"] if p == "pooled" else loco["clouds"][p] for p in parts]
        base = [_an_only_scores(row, p) for p in parts]
        fig, axes = plt.subplots(1, 3, figsize=(16, 4))
        x = np.arange(len(parts))
        for ax, key, name in zip(axes, ("overall_accuracy", "mean_f1", "mean_iou"), ("overall accuracy", "mean F1", "mean IoU")):
            ax.bar(x - 0.2, [b[key] if b is not None else 0 for b in base], 0.4, label="trained on an (the protocol)")
            ax.bar(x + 0.2, [m[key] for m in mine], 0.4, label="trained on every other cloud")
            ax.set_xticks(x, ["pooled wider" if p == "pooled" else p for p in parts])
            ax.set_ylim(0, 1)
            ax.set_ylabel(name)
        axes[0].legend(fontsize=7, loc="lower left")
        config = loco["configuration"]
        fig.suptitle(f"Leave one cloud out: {config['method']} b={_bits_cell(config)} {config['features']}, each cloud scored")
        fig.tight_layout()
        paths.append(out_dir / "leave_one_out.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def write_report(report: dict, path) -> None:
    Path(path).write_text(json.dumps(report, indent=2) + "\n")
