"""The paper's Table 1 on Oakland 3-D: every method, paper features and ours, one report."""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.svm import SVC
from tqdm.auto import tqdm

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.configs import model_for
from stacklsh.features import FeatureConfig, compute_features
from trainer import oakland
from trainer.metrics import scores


@dataclass(frozen=True)
class Row:
    """One row of Table 1: a method, its bits, the paper's accuracy (None beyond the paper)."""

    method: str
    bits: int
    paper: float | None
    title: str
    features: str = "paper"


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

#: The compact set (the extended one without its 0.5 m image): the fleet's default.
COMPACT_ROWS = tuple(Row(r.method, r.bits, r.paper, r.title, "compact") for r in PAPER_ROWS if (r.method, r.bits) == ("stacked-lsh-svm", 8))

#: Our variant of the paper's features, the spin image about +z (feature set "paper-z"),
#: beside the paper's rows: the global linear SVM and the stacked LSH SVMs.
PAPER_Z_ROWS = tuple(
    Row(r.method, r.bits, r.paper, r.title, "paper-z") for r in PAPER_ROWS if r.method in ("linear-svm-global", "stacked-lsh-svm")
)

#: every row ``stacklsh eval oakland`` runs, in the order it prints them
ALL_ROWS = PAPER_ROWS + PAPER_Z_ROWS + EXTENDED_ROWS + COMPACT_ROWS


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


def evaluate_row(row: Row, train, test, wider, cache: FeatureCache, majority_train=None) -> dict:
    """Fit one row on the training cloud; score it on the test cloud and the wider test set."""
    F_train, feat_train_s, _ = cache.get(train, row.features)
    if row.method == "libsvm-global":
        model = LibsvmGlobal(row.features)
    else:
        model = model_for(row.method, row.bits, row.features)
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
    result = {
        "method": row.method,
        "bits": row.bits,
        "features": row.features,
        "title": row.title,
        "paper_overall_accuracy": row.paper,
        **scores(test.labels, predicted, OAKLAND_CLASSES),
        "fit_seconds": round(fit_s, 2),
        "predict_seconds": round(predict_s, 3),
        "points_predicted": int(len(test.points)),
    }
    if wider:
        truth, pred, seconds, n = [], [], 0.0, 0
        for cloud in wider:
            F, fs, _ = cache.get(cloud, row.features)
            t0 = time.perf_counter()
            pred.append(model.predict(cloud.points, point_features=F))
            seconds += time.perf_counter() - t0 + fs
            truth.append(cloud.labels)
            n += len(cloud.points)
        wide = scores(np.concatenate(truth), np.concatenate(pred), OAKLAND_CLASSES)
        wide.update(clouds=[c.name for c in wider], predict_seconds=round(seconds, 3), points_predicted=n)
        result["wider"] = wide
    return result


def run_oakland(data_dir, rows=ALL_ROWS, *, wider: bool = True, progress: bool = True) -> dict:
    """Every row of ``rows`` on the paper's protocol; the report as a dict (see README)."""
    train = oakland.load_train(data_dir)
    test = oakland.load_test(data_dir)
    majority_train = oakland.load_raw_labelled(data_dir, "an")
    wider_clouds = oakland.load_wider(data_dir) if wider else []
    cache = FeatureCache()
    results = []
    bar = tqdm(rows, desc="Table 1", unit="row", disable=not progress)
    for row in bar:
        bar.set_postfix_str(f"{row.method} b={row.bits} {row.features}")
        results.append(evaluate_row(row, train, test, wider_clouds, cache, majority_train))
    return {
        "dataset": "oakland3d",
        "protocol": "train: oakland_part3_an_rf.node_features within part3_an; test: am.pcd within part3_am",
        "classes": list(OAKLAND_CLASSES),
        "test_points_scored": int((test.labels != UNLABELLED).sum()),
        "wider_test": [c.name for c in wider_clouds],
        "rows": results,
    }


def _row_cells(r: dict) -> list[str]:
    """The printed cells of one report row, in table order."""
    return [
        r["method"], str(r["bits"]), r["features"],
        f"{r['paper_overall_accuracy']:.3f}" if r["paper_overall_accuracy"] is not None else "-",
        f"{r['overall_accuracy']:.3f}", f"{r['mean_f1']:.3f}",
        f"{r['per_class']['wire']['recall']:.3f}", f"{r['per_class']['pole']['recall']:.3f}",
        f"{r['wider']['overall_accuracy']:.3f}" if "wider" in r else "-",
        f"{r['fit_seconds']:.1f}", f"{r['predict_seconds']:.2f}",
    ]


_HEADS = ("method", "bits", "features", "paper", "ours", "mean F1", "wire R", "pole R", "wider", "fit s", "pred s")
_WIDTHS = (18, 5, 9, 7, 8, 9, 8, 8, 8, 8, 8)


def format_table(report: dict) -> str:
    """Table 1 as text: ours beside the paper's, with mean F1, wire recall and the wider test."""

    def line(cells):
        method, *rest = cells
        return f"{method:<{_WIDTHS[0]}}" + "".join(
            f" {cell:<{w}}" if head == "features" else f"{cell:>{w}}" for head, cell, w in zip(_HEADS[1:], rest, _WIDTHS[1:])
        )

    head = line(_HEADS)
    return "\n".join([head, "-" * len(head)] + [line(_row_cells(r)) for r in report["rows"]])


def write_plots(report: dict, out_dir) -> list[Path]:
    """A confusion-matrix PNG of the best row, and per-class recall gains over libsvm (Figure 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    classes = report["classes"]
    best = max(report["rows"], key=lambda r: r["overall_accuracy"])
    cm = np.array(best["confusion"], dtype=float)
    fig, ax = plt.subplots(figsize=(6, 5))
    norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(classes)):
        for j in range(len(classes)):
            ax.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black", fontsize=8)
    ax.set_xticks(range(len(classes)), classes, rotation=30)
    ax.set_yticks(range(len(classes)), classes)
    ax.set_xlabel("predicted")
    ax.set_ylabel("truth")
    ax.set_title(f"{best['method']} b={best['bits']} ({best['features']}): OA {best['overall_accuracy']:.3f}")
    fig.tight_layout()
    paths = [out_dir / "confusion.png"]
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    base = next((r for r in report["rows"] if r["method"] == "libsvm-global" and r["features"] == "paper"), None)
    if base is not None:
        fig, ax = plt.subplots(figsize=(10, 5))
        shown = [r for r in report["rows"] if r is not base and r["method"] != "majority"]
        width = 0.8 / max(len(shown), 1)
        for k, r in enumerate(shown):
            gains = [100 * (r["per_class"][c]["recall"] - base["per_class"][c]["recall"]) / max(base["per_class"][c]["recall"], 1e-3) for c in classes]
            ax.bar(np.arange(len(classes)) + k * width, gains, width, label=f"{r['method']} b={r['bits']} {r['features']}")
        ax.axhline(0, color="black", linewidth=0.8)
        ax.set_xticks(np.arange(len(classes)) + 0.4, classes)
        ax.set_ylabel("recall gain over libsvm (%)")
        ax.set_title("Per-class accuracy improvement over libsvm (the paper's Figure 8)")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        paths.append(out_dir / "per_class_gain.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def write_report(report: dict, path) -> None:
    Path(path).write_text(json.dumps(report, indent=2) + "\n")
