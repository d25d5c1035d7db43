"""Compile the package's kernels into numba's cache before they are needed.

Every kernel is compiled on its first call in a process with no cache of it (about a minute
for them all on one core here) and loaded from numba's cache (``cache=True``: beside the
sources, or in ``NUMBA_CACHE_DIR``) by every process after. :func:`warm_kernels` runs each
inference, fitting and online-learning path of a model of one feature set once, on a small
synthetic street, so that a fleet's processes, a command or a test run that start together
load their kernels instead of each compiling them at once (``stacklsh warm``).
"""

from __future__ import annotations

import time

import numpy as np

from stacklsh.arrays import PARALLEL_FROM, all_finite
from stacklsh.features import FEATURE_SETS
from stacklsh.model import StackedLSHClassifier
from stacklsh.synthetic import street_scene
from stacklsh.tiles import tiled_scores

#: points of the street each path runs on: enough for every code and class, seconds to run
WARM_POINTS = 3000


def warm_kernels(features: str) -> float:
    """Run, once each, the paths of a stacked LSH SVM over feature set ``features``: a batch
    fit, inference on the lattice, in tiles and from given features, a hasher's training and
    context rows, and online learning; with the paper's features also the k-NN and majority
    tables. Returns the seconds it took (near nothing once every kernel is cached)."""
    if features not in FEATURE_SETS:
        raise ValueError(f"unknown feature set {features!r}: expected one of {', '.join(FEATURE_SETS)}")
    started = time.perf_counter()
    points, labels = street_scene(WARM_POINTS, seed=1)
    model = StackedLSHClassifier(bits=2, folds=2, features=features).fit(points, labels)
    model.decision_function(points)
    tiled_scores(model, points, tile_points=WARM_POINTS // 2)
    F = model.compute_features(points)[0]
    model.decision_function(points, point_features=F)
    rows = model.training_rows(points, labels, point_features=F)
    model.context_rows(points, rows)
    model.partial_fit(points, labels)
    if features == "paper":
        for local in ("knn", "majority"):
            StackedLSHClassifier(bits=2, folds=2, features=features, local=local).fit(points, labels).predict(points)
    all_finite(np.zeros(PARALLEL_FROM, np.float32))  # a message's arrays, checked in parallel when large
    all_finite(np.zeros(8, np.float64))
    return time.perf_counter() - started

