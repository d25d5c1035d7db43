"""Scores of a labelling: overall accuracy, per-class precision, recall, F1 and IoU, confusion.

Mean IoU is as the street benchmarks score it (SemanticKITTI's ``README``: "mean IoU over the
classes present"): the mean over the classes present in the scored truth or in the predictions
of the scored points, so a class of the table that neither holds is not counted as 0. Mean
recall and mean F1 are over every class of the table.
"""

from __future__ import annotations

import numpy as np

from stacklsh.classes import UNLABELLED


def confusion(truth: np.ndarray, predicted: np.ndarray, n_classes: int) -> np.ndarray:
    """Confusion matrix over scored points (truth != 255): rows truth, columns predicted.

    Examples
    --------
    >>> confusion(np.array([0, 0, 1, 255]), np.array([0, 1, 1, 0]), 2).tolist()
    [[1, 1], [0, 1]]
    """
    scored = truth != UNLABELLED
    t = truth[scored].astype(np.int64)
    p = np.minimum(predicted[scored].astype(np.int64), n_classes)
    full = np.bincount(t * (n_classes + 1) + p, minlength=n_classes * (n_classes + 1))
    return full.reshape(n_classes, n_classes + 1)[:, :n_classes]


def scores(truth: np.ndarray, predicted: np.ndarray, classes) -> dict:
    """Overall accuracy, mean recall, mean F1, mean IoU, per-class metrics and the confusion matrix.

    ``mean_iou`` is over the ``iou_classes`` classes present in the scored truth or predicted
    for a scored point (see the module's docstring); an absent class's ``iou`` is 0.

    Examples
    --------
    >>> s = scores(np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1]), ["a", "b", "c"])
    >>> s["overall_accuracy"], s["per_class"]["b"]["precision"], s["mean_iou"], s["iou_classes"]
    (0.75, 0.6667, 0.5833, 2)
    """
    cm = confusion(truth, predicted, len(classes))
    tp = np.diag(cm).astype(float)
    support = cm.sum(axis=1)
    predicted_n = cm.sum(axis=0)
    precision = np.divide(tp, predicted_n, out=np.zeros_like(tp), where=predicted_n > 0)
    recall = np.divide(tp, support, out=np.zeros_like(tp), where=support > 0)
    denom = precision + recall
    f1 = np.divide(2 * precision * recall, denom, out=np.zeros_like(tp), where=denom > 0)
    union = support + predicted_n - tp
    iou = np.divide(tp, union, out=np.zeros_like(tp), where=union > 0)
    present = union > 0
    per_class = {
        name: {"precision": round(float(precision[i]), 4), "recall": round(float(recall[i]), 4),
               "f1": round(float(f1[i]), 4), "iou": round(float(iou[i]), 4), "support": int(support[i])}
        for i, name in enumerate(classes)
    }
    return {
        "overall_accuracy": round(float(tp.sum() / max(cm.sum(), 1)), 4),
        "mean_recall": round(float(recall.mean()), 4),
        "mean_f1": round(float(f1.mean()), 4),
        "mean_iou": round(float(iou[present].mean()) if present.any() else 0.0, 4),
        "iou_classes": int(present.sum()),
        "per_class": per_class,
        "confusion": cm.tolist(),
        "points_scored": int(cm.sum()),
    }


def mean_iou_truth_classes(s: dict) -> float:
    """The mean IoU of a :func:`scores` result (or a report's ``pooled`` part) over the classes
    of its scored truth alone: a class only predicted is left out, as on a test set that holds
    every class, where no class is absent to count at 0. 0.0 without a scored point.

    >>> s = scores(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 2]), ["a", "b", "c"])  # c only predicted
    >>> mean_iou_truth_classes(s), s["mean_iou"]
    (0.75, 0.5)
    """
    ious = [c["iou"] for c in s["per_class"].values() if c["support"] > 0]
    return round(float(np.mean(ious)), 4) if ious else 0.0
