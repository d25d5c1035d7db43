"""How a :class:`~stacklsh.stacked.StackedLSH` learns: in batch, on a sequence of clouds
(:func:`fit_clouds`, in the steps of :class:`CloudsFit`), and online, one cloud at a time
(:func:`partial_fit`); and the first step of both, the fixing of the feature scaling and code
shape (:func:`init_encoding`).

The estimator's public methods of the same names call these. They set the model's fitted
attributes (trailing underscores) and use its own helpers (scaling, hashing, its table),
which stay on the estimator since inference uses them too. The linear SVMs are
:mod:`stacklsh.batchsvm`'s; scikit-learn is imported only by the fit of a logistic final
classifier.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stacklsh.batchsvm import batch_passes, fit_svms, thin_groups
from stacklsh.checks import check_cloud, check_count
from stacklsh.classes import UNLABELLED
from stacklsh.local import assign_slots, ball_counts
from stacklsh.online import TrainingRows, point_folds
from stacklsh.sampling import ENCODING_POINTS, SAMPLE_SALT, THIN_SALT, EncodingSample, LabelledRows, point_keys, sample_candidates, thinning_candidates
from stacklsh.sgd import fold_moments, moments_scaling
from stacklsh.spacing import SpacingSample


def _which(index, n_clouds):
    """"cloud i: " before a message about one of several clouds, nothing for a single one."""
    return f"cloud {index}: " if n_clouds > 1 else ""


def init_encoding(model, point_features) -> None:
    """Fix what turns features into codes, from a first cloud's ``point_features``: the
    feature scaling, the hyperplanes and the Hamming ball (see
    :meth:`StackedLSH.init_encoding <stacklsh.stacked.StackedLSH.init_encoding>`)."""
    F = np.asarray(point_features, np.float32)
    std = F.std(axis=0)
    for name in ("bits_", "hamming_radius_", "information_gains_", "hyperplanes_", "masks_"):
        model.__dict__.pop(name, None)
    model.n_features_in_ = 3
    model.n_point_features_ = F.shape[1]
    model.feature_mean_ = F.mean(axis=0)
    model.feature_scale_ = np.where(std > 1e-9, std, 1.0).astype(np.float32)
    if not model._auto():
        model._set_code_shape(model.bits, model.hamming_radius)


# -- in batch ---------------------------------------------------------------------------------
def fit_clouds(model, clouds, *, max_points=None, encoding_points=ENCODING_POINTS, point_spacing=None, on_step=None) -> None:
    """Fit ``model`` on ``clouds`` afresh (:meth:`StackedLSH.fit_clouds
    <stacklsh.stacked.StackedLSH.fit_clouds>`, which documents the arguments): the
    parameters and arguments checked, then the steps of :class:`CloudsFit`."""
    if not (hasattr(clouds, "__len__") and hasattr(clouds, "__getitem__")):
        raise TypeError(f"clouds must be a sequence (len and indexing, read in two passes), got {type(clouds).__name__}: make it a list, or a lazy sequence")
    if len(clouds) == 0:
        raise ValueError("no cloud to fit on")
    start_fit(model, max_points, encoding_points)
    fit = CloudsFit(model, clouds, max_points, encoding_points, on_step)
    fit.fix_scale(point_spacing)
    fit.run()


def start_fit(model, max_points, encoding_points) -> None:
    """Before a batch fit: the parameters and counts checked, and what an earlier fit
    learned forgotten (a fit starts afresh)."""
    model.validate_params()
    check_count("max_points", max_points, or_none=True)
    check_count("encoding_points", encoding_points)
    for name in [k for k in vars(model) if k.endswith("_") and not k.startswith("__")]:
        delattr(model, name)


@dataclass
class CloudPart:
    """What the first pass of a fit keeps of one cloud (:func:`cloud_part`): its size, the
    labelled points the fit may learn from (``index``, ascending: the
    :func:`~stacklsh.sampling.thinning_candidates`), their raw features, labels and folds,
    its labelled points per class (``seen``), and the points it may give the encoding sample
    (``sample_index``, with their features; None where the cloud is the fit's only one)."""

    size: int
    index: np.ndarray
    F: np.ndarray
    labels: np.ndarray
    folds: np.ndarray
    seen: np.ndarray
    sample_index: np.ndarray | None = None
    sample_F: np.ndarray | None = None


def cloud_part(model, cloud: int, points, labels, F, *, cap: int | None, sample_size: int, rows=None, sample_from=None, limits=None,
               sample_below=None) -> CloudPart:
    """The :class:`CloudPart` of cloud number ``cloud`` of a fit of ``model``: its float64
    ``points``, class ``labels`` (255: not learned), raw features ``F``; ``cap``: the fit's
    ``max_points``; ``sample_size``: its encoding sample's (0: none). ``rows``: the point's
    number in the cloud, by default its position (a part of a cloud, a tile of a file,
    numbers its points as the whole does); ``sample_from``: a mask of the points that may be
    sampled (by default every one). ``limits`` (:func:`~stacklsh.sampling.thinning_limits`)
    and ``sample_below`` (:func:`~stacklsh.sampling.sample_limit`, or the cut of the sample
    so far): keys the whole fit keeps under, when known, so that only the rows it may keep
    are sent. A worker computes it where the cloud is; the fit gets the same rows as from
    the cloud whole."""
    rows = np.arange(len(points)) if rows is None else np.asarray(rows, np.int64)
    train = np.flatnonzero(labels != UNLABELLED)
    seen = np.bincount(labels[train], minlength=UNLABELLED + 1).astype(np.int64)
    if limits is None:
        keep = train[thinning_candidates(cloud, rows[train], labels[train], cap, model.random_state)]
    else:  # the whole fit's limits: the rows it keeps, fewer than the candidates
        keep = train[point_keys(cloud, rows[train], THIN_SALT, model.random_state) <= np.asarray(limits)[labels[train]]]
    part = CloudPart(len(points), rows[keep], F[keep], labels[keep], point_folds(points[keep], model.folds, model.random_state), seen)
    if sample_size:
        pool = np.arange(len(points)) if sample_from is None else np.flatnonzero(sample_from)
        if sample_below is not None:
            pool = pool[point_keys(cloud, rows[pool], SAMPLE_SALT, model.random_state) <= sample_below]
        pick = pool[sample_candidates(cloud, rows[pool], sample_size, model.random_state)]
        part.sample_index, part.sample_F = rows[pick], np.asarray(F[pick], np.float32)  # F[pick] is a copy already
    return part


def merge_parts(model, cloud: int, parts: list[CloudPart], size: int, *, cap: int | None, sample_size: int) -> CloudPart:
    """The :class:`CloudPart` of a cloud of ``size`` points from those of its pieces (each
    numbering its points as the cloud does, each point learned in one piece)."""
    names = ("index", "F", "labels", "folds")
    cat = {name: np.concatenate([getattr(p, name) for p in parts]) for name in names}
    order = np.argsort(cat["index"], kind="stable")
    keep = order[thinning_candidates(cloud, cat["index"][order], cat["labels"][order], cap, model.random_state)]
    merged = CloudPart(size, *(cat[name][keep] for name in names), np.sum([p.seen for p in parts], axis=0).astype(np.int64))
    if sample_size:
        s_index = np.concatenate([p.sample_index for p in parts])
        s_F = np.concatenate([p.sample_F for p in parts])
        pick = sample_candidates(cloud, s_index, sample_size, model.random_state)
        by_row = pick[np.argsort(s_index[pick], kind="stable")]
        merged.sample_index, merged.sample_F = s_index[by_row], s_F[by_row]
    return merged


def context_part(rows: np.ndarray, solved=None):
    """A cloud's share of the second pass, from the context rows of its kept rows: their
    moments (count, sum and sum of squares of each column, :func:`~stacklsh.sgd.fold_moments`)
    and the rows at the positions ``solved`` (every one for None), those the final classifier
    solves on. A worker that makes a cloud's rows sends this, not every row."""
    moments = np.zeros((3, rows.shape[1]))
    fold_moments(moments, rows)
    return moments, rows if solved is None else rows[solved]


def context_rows_of(model, points, F, chosen, *, inplace: bool = False) -> np.ndarray:
    """The context rows of the points ``chosen`` (ascending positions) of a cloud, from its
    raw features ``F`` (overwritten when ``inplace``), scored out of fold: the second pass of
    a fit of ``model``, once its encoding and local learners are fitted."""
    X = model._scaled(F, inplace=inplace)
    mask = np.zeros(len(points), dtype=bool)
    mask[chosen] = True
    return model.context_rows(points, TrainingRows(X, model._codes(X), point_folds(points, model.folds, model.random_state), mask))


class CloudsFit:
    """One batch fit of ``model`` on a sequence of ``clouds`` (checked by :func:`fit_clouds`),
    step by step (:meth:`run`, after :meth:`fix_scale`); ``on_step(step, index)`` is called
    before each.

    0. :meth:`fix_scale`: the scale (an "auto" one from the clouds' point spacing, measured
       by a pass of its own, ``"spacing"``, unless the caller measured it).

    1. :meth:`first_pass` (``"features"``, each cloud): its features; the raw rows of its
       labelled points kept, thinned per class over ``max_points``
       (:class:`~stacklsh.sampling.LabelledRows`); with several clouds, its share of the
       sample the encoding comes from (:class:`~stacklsh.sampling.EncodingSample`).
    2. :meth:`fix_encoding`: the classes, the feature scaling and hyperplanes, from that sample
       (from the whole cloud when there is one); an "auto" code shape chosen on the kept
       rows (``"choose"``); those rows standardised.
    3. :meth:`local_learners` (``"local"``): the Hamming balls of the rows' codes, a slot
       for each code whose ball holds ``min_code_points`` rows, and the table of local
       learners.
    4. :meth:`second_pass` (``"context"``, each cloud; stacked models only): each cloud
       with rows kept, its features again, and the out-of-fold context rows of those rows:
       their moments from every row, and only the rows the final classifier solves on kept.
    5. :meth:`final_classifier` (``"final"``; stacked models only): the classifier of the
       standardised context rows.
    """

    def __init__(self, model, clouds, max_points: int | None, encoding_points: int, on_step=None):
        self.model, self.clouds, self.n_clouds = model, clouds, len(clouds)
        self.step = on_step or (lambda name, index: None)
        self.n_table = None if model.class_table is None else len(model.class_table["classes"])
        self.kept = LabelledRows(max_points, model.random_state)
        self.sample = EncodingSample(encoding_points, model.random_state)
        self.single = None  # one cloud: its points and features, kept for the second pass

    def fix_scale(self, point_spacing: float | None) -> None:
        """Step 0: the model's scale (:meth:`StackedLSH.choose_scale
        <stacklsh.stacked.StackedLSH.choose_scale>`); for an "auto" scale, from
        ``point_spacing`` when given, else from the clouds' own, every cloud read once more
        (``on_step("spacing", i)``)."""
        if isinstance(self.model.scale, str) and point_spacing is None:
            sample = SpacingSample(seed=self.model.random_state)
            for i in range(self.n_clouds):
                self.step("spacing", i)
                sample.add(self.checked(i)[0])
            point_spacing = sample.spacing()
        self.model.choose_scale(point_spacing)

    def run(self) -> None:
        """Every step, in order."""
        self.first_pass()
        X, y, folds = self.fix_encoding()
        self.local_learners(X, y, folds)
        del X, folds  # the second pass needs the labels alone
        if self.model.stacked:
            solved, thinned = final_rows(self.model, y)
            self.final_classifier(self.second_pass(solved), y if solved is None else y[solved], thinned)

    def checked(self, index: int):
        """Cloud ``index``, checked: its float64 points, labels, and its point features, fields
        and reference (each None where the cloud does not give it)."""
        which = _which(index, self.n_clouds)
        shape = "a cloud is (points, labels[, point_features[, fields[, reference]]])"
        try:
            points, labels, *rest = self.clouds[index]
        except (TypeError, ValueError):
            raise ValueError(f"{which}{shape}") from None
        if len(rest) > 3:
            raise ValueError(f"{which}{shape}")
        try:
            points, labels = check_cloud(points, labels)
        except ValueError as exc:
            if self.n_clouds == 1:
                raise
            raise ValueError(f"{which}{exc}") from None
        return points, labels, (*rest, None, None, None)[:3]

    def cloud(self, index: int):
        """Cloud ``index``, checked: its float64 points, labels, float32 features and whether
        those are ours (computed here, so they may be overwritten)."""
        which = _which(index, self.n_clouds)
        points, labels, (point_features, fields, reference) = self.checked(index)
        if point_features is not None:
            F = np.asarray(point_features, np.float32)
            if F.ndim != 2 or len(F) != len(points):
                raise ValueError(f"{which}point_features must have one row per point ({len(points)}), got shape {F.shape}")
            return points, labels, F, False
        try:
            return points, labels, self.model.compute_features(points, fields=fields, reference=reference)[0], True
        except ValueError as exc:
            if self.n_clouds == 1:
                raise
            raise ValueError(f"{which}{exc}") from None

    def first_pass(self) -> None:
        """Step 1: every cloud's features; its labelled rows kept and its encoding sample drawn."""
        for i, part in self.first_parts():
            self.take(i, part)
        if self.kept.total == 0:
            raise ValueError("no labelled point to train on (every label is 255)")

    def first_parts(self):
        """``(cloud, CloudPart)`` of every cloud, in order: here, each cloud's features computed
        in turn (a fit elsewhere computes them where the clouds are)."""
        for i in range(self.n_clouds):
            self.step("features", i)
            points, labels, F, own = self.cloud(i)
            if self.n_clouds == 1:
                self.single = (points, F, own)
            # sample_below: only the points that can still enter the sample are drawn (and copied)
            yield i, cloud_part(self.model, i, points, labels, F, cap=self.kept.cap, sample_size=0 if self.n_clouds == 1 else self.sample.size,
                                sample_below=self.sample.below)
            del points, labels, F

    def take(self, i: int, part: CloudPart) -> None:
        """The rows of cloud ``i``'s part kept, and its share of the encoding sample."""
        kept, which = self.kept, _which(i, self.n_clouds)
        if part.seen.any() and self.n_table is not None and np.flatnonzero(part.seen).max() >= self.n_table:
            raise ValueError(f"{which}label {int(np.flatnonzero(part.seen).max())} is not one of the {self.n_table} classes of the class table")
        if kept.width is not None and part.F.shape[1] != kept.width:
            raise ValueError(f"{which}{part.F.shape[1]} features per point, the clouds before had {kept.width}")
        kept.width = part.F.shape[1]
        if part.sample_index is not None:
            self.sample.add(i, part.sample_F, index=part.sample_index)
        if part.seen.any():
            kept.add(i, part.size, part.index, part.F, part.labels, part.folds, seen=part.seen)

    def fix_encoding(self):
        """Step 2: the classes and the encoding; the kept rows, standardised, with their
        labels and folds."""
        model = self.model
        model.classes_ = np.arange(self.kept.max_label + 1) if self.n_table is None else np.arange(self.n_table)
        model.init_encoding(self.single[1] if self.single is not None else self.sample.rows())
        self.sample = None  # let go: the encoding is fixed
        X, y, folds = self.kept.rows()
        X = model._scaled(X, inplace=True)
        if model._auto():
            self.step("choose", None)
            model.choose_code_shape(X, y, folds)
        return X, y, folds

    def local_learners(self, X, y, folds) -> None:
        """Step 3: the slots of the codes and the local learners, from the standardised rows
        ``X``, their labels ``y`` and folds."""
        model = self.model
        train_codes = model._codes(X)
        self.step("local", None)
        model.code_counts_ = ball_counts(train_codes, model.masks_, 1 << model.bits_)
        model.slot_of_code_, populated = assign_slots(model.code_counts_, model.min_code_points)
        model.n_slots_ = len(populated) + 1
        model.table_ = model._make_table().fit(X, y, folds, train_codes, model.masks_, model.slot_of_code_, model.n_slots_)
        model.points_learned_ = len(y)
        model.class_counts_ = np.bincount(y, minlength=len(model.classes_)).astype(np.int64)

    def second_pass(self, solved=None) -> np.ndarray:
        """Step 4: the context rows of the kept rows, cloud by cloud, in their order, or of
        those at the positions ``solved`` (ascending) among them alone; the model's context
        moments (``context_moments_``) from every one of them."""
        rows, filled, moments = None, 0, None
        total = self.kept.total if solved is None else len(solved)
        for _, part_moments, part in self.context_parts(self.solved_by_cloud(solved)):
            moments = part_moments if moments is None else moments + part_moments
            if rows is None:
                if len(part) == total:  # the only cloud with rows solved on
                    rows, filled = part, total
                    continue
                # filled in place: the clouds' rows and a concatenation of them would be twice the fit's largest array
                rows = np.empty((total, part.shape[1]), part.dtype)
            rows[filled:filled + len(part)] = part
            filled += len(part)
        self.model.context_moments_ = moments
        return rows

    def solved_by_cloud(self, solved) -> dict:
        """``{cloud: positions}`` for every cloud with rows kept: the positions, among its kept
        rows, of those at the positions ``solved`` among every kept row (None: all of them)."""
        out, at = {}, 0
        for i in range(self.n_clouds):
            chosen = self.kept.chosen(i)
            if chosen is None:
                continue
            out[i] = None if solved is None else solved[np.searchsorted(solved, at):np.searchsorted(solved, at + len(chosen))] - at
            at += len(chosen)
        return out

    def context_parts(self, selection: dict):
        """``(cloud, moments, rows)`` of every cloud with rows kept, in order
        (:func:`context_part` of its context rows, ``selection[cloud]`` the positions of those
        kept): here, each cloud's features computed again in turn."""
        for i in range(self.n_clouds):
            self.step("context", i)
            chosen = self.kept.chosen(i)
            if chosen is None:  # no labelled point of this cloud is learned: not read again
                continue
            yield (i, *context_part(self.cloud_context_rows(i, chosen), selection[i]))

    def cloud_context_rows(self, index: int, chosen) -> np.ndarray:
        """The context rows of the points ``chosen`` of cloud ``index``, scored out of fold."""
        if self.single is not None:
            points, F, own = self.single
            self.single = None
        else:
            points, _, F, own = self.cloud(index)
            if len(points) != self.kept.sizes[index]:
                raise ValueError(f"{_which(index, self.n_clouds)}{len(points)} points in the second pass, {self.kept.sizes[index]} in the first: each pass must give the same cloud")
        return context_rows_of(self.model, points, F, chosen, inplace=own)

    def final_classifier(self, C, y, thinned=None) -> None:
        """Step 5: the final classifier, on the context rows ``C`` standardised by the
        model's context moments, and their labels ``y``; ``thinned``: of :func:`final_rows`,
        when ``C`` holds the rows it keeps alone."""
        model = self.model
        self.step("final", None)
        model.context_mean_, model.context_scale_ = moments_scaling(model.context_moments_)
        # in place, in float32: the rows are ours, and a float64 copy of them is the fit's largest array
        np.subtract(C, model.context_mean_.astype(np.float32), out=C)
        np.divide(C, model.context_scale_, out=C)
        _fit_final(model, C, y, thinned)


#: the most context rows of a class the final classifier solves on, the rest stood for by
#: weight (:func:`~stacklsh.batchsvm.fit_svms`): its time bounded by the classes, not the
#: rows, at the accuracy of every row (KITTI's held-out scan: 0.76 either way; at 5,000: 0.75)
FINAL_CLASS_ROWS = 20_000


def final_rows(model, y):
    """The positions, among a fit's kept rows of labels ``y``, of those its final SVM solves
    on (of a class of more than :data:`FINAL_CLASS_ROWS` rows, an even sample of about that
    many: :func:`~stacklsh.batchsvm.thin_groups`), and its ``thinned`` argument of
    :func:`~stacklsh.batchsvm.fit_svms`; (None, None) when it solves on every row (a logistic
    final classifier, or no class thinned). Known before the context rows are made, so that
    only these are kept: the others count in the context moments alone."""
    counts = np.bincount(y, minlength=len(model.classes_))
    if model.final != "svm" or counts.max(initial=0) <= FINAL_CLASS_ROWS:
        return None, None
    _, solved, weights, _ = thin_groups(y, np.array([0, len(y)]), np.arange(len(y)), np.zeros(len(y), np.int64), len(counts), 0, FINAL_CLASS_ROWS, model.random_state)
    return solved, (weights, counts[None, None, :])


def _fit_final(model, C, y, thinned=None) -> None:
    """Fit the final classifier of ``model`` on standardised context rows ``C`` and labels
    ``y``: a linear SVM (liblinear's problem, :func:`~stacklsh.batchsvm.fit_svms`, its classes
    spread over ``n_jobs`` threads; ``thinned``: ``C`` holds the rows of :func:`final_rows`)
    or a logistic regression (scikit-learn's); a class absent from ``y`` gets zero weights
    and an intercept of -10."""
    if model.final == "svm":
        coef, intercept, _ = fit_svms(
            C, y, np.array([0, len(y)]), np.arange(len(y)), len(model.classes_), model.final_C, class_weight=model.class_weight,
            absent=-10.0, seed=model.random_state, n_threads=model.n_jobs, split_classes=True, max_epochs=batch_passes(model.learner_passes),
            **({"class_rows": FINAL_CLASS_ROWS} if thinned is None else {"thinned": thinned}),
        )
        model.final_coef_, model.final_intercept_ = coef[0, 0], intercept[0, 0]
        return
    from sklearn.linear_model import LogisticRegression

    est = LogisticRegression(C=model.final_C, class_weight=model.class_weight, max_iter=2000)
    est.fit(C, y)
    coef = np.zeros((len(model.classes_), C.shape[1]), dtype=np.float32)
    intercept = np.full(len(model.classes_), -10.0, dtype=np.float32)
    present = est.classes_
    if len(present) == 2 and est.coef_.shape[0] == 1:
        coef[present[1]], intercept[present[1]] = est.coef_[0], est.intercept_[0]
        coef[present[0]], intercept[present[0]] = -est.coef_[0], -est.intercept_[0]
    else:
        coef[present], intercept[present] = est.coef_, est.intercept_
    model.final_coef_, model.final_intercept_ = coef, intercept


# -- online -----------------------------------------------------------------------------------
def partial_fit(model, points, labels, classes=None, *, point_features=None, fields=None) -> None:
    """Learn from one more labelled cloud, online (:meth:`StackedLSH.partial_fit
    <stacklsh.stacked.StackedLSH.partial_fit>`, which documents it): the cloud checked, on
    the first call the classes and the encoding fixed (:func:`_start_online`), then one pass
    of the code learners and, stacked, of the context learner."""
    first = not hasattr(model, "classes_")
    points, labels = check_cloud(points, labels)
    if first:
        classes = _first_classes(model, classes)
        spacing = None
        if isinstance(model.scale, str):  # "auto": from the first cloud's points
            sample = SpacingSample(seed=model.random_state)
            sample.add(points)
            spacing = sample.spacing()
        model.choose_scale(spacing)
    if model.local != "svm":
        raise ValueError(f"partial_fit learns linear local learners (local='svm'), not {model.local!r}: fit k-NN and majority tables in batch")
    F = model.compute_features(points, fields=fields)[0] if point_features is None else np.asarray(point_features, np.float32)
    if not first and F.shape[1] != model.n_point_features_:
        raise ValueError(f"{F.shape[1]} features per point, the model has {model.n_point_features_}")
    train = labels != UNLABELLED
    n_classes = len(classes) if first else len(model.classes_)
    if labels[train].size and labels[train].max() >= n_classes:
        raise ValueError(f"label {labels[train].max()} is not one of the {n_classes} classes")
    if first:
        _start_online(model, points, labels, F, n_classes)
    if train.any():
        _learn_online(model, points, labels, F, overwrite=point_features is None)


def _first_classes(model, classes):
    """The classes of a first call to :func:`partial_fit`, checked, with the parameters."""
    model.validate_params()
    if classes is None and model.class_table is not None:
        classes = np.arange(len(model.class_table["classes"]))
    if classes is None:
        raise ValueError("classes= (or a class_table) is required on the first call to partial_fit")
    if not np.array_equal(np.asarray(classes), np.arange(len(classes))):
        raise ValueError(f"classes must be the indices 0 .. n_classes - 1, got {classes!r}")
    return classes


def _start_online(model, points, labels, F, n_classes: int) -> None:
    """The first call's classes and encoding, from the first cloud's features ``F``; an
    "auto" code shape chosen on its labelled points."""
    train = labels != UNLABELLED
    if model._auto() and not train.any():
        raise ValueError("bits or hamming_radius 'auto' is chosen from the labelled points of the first cloud given to partial_fit, and this one has none")
    model.classes_ = np.arange(n_classes)
    model.init_encoding(F)
    if model._auto():
        model.choose_code_shape(model._scaled(F[train], inplace=True), labels[train], point_folds(points[train], model.folds, model.random_state))


def _learn_online(model, points, labels, F, *, overwrite: bool) -> None:
    """One pass of the online learners over the labelled points of a cloud, as a fleet learns
    it: its context rows from the model before it (a hasher's), then the code learners, then
    the context learner, each served as soon as it has learned. A model whose code learners
    have not served yet has no context rows to give (a fleet's hashers then hold no model):
    its first cloud teaches the code learners alone."""
    codes_learner, context_learner = _online_learners(model)
    rows = model.training_rows(points, labels, point_features=F, overwrite=overwrite)
    train = labels != UNLABELLED
    y = labels[train]
    # from the model before this cloud, as a fleet's hasher holds it: one method online
    # (tests/stacklsh/test_online.py), so that what this process measures is the fleet's
    context = model.context_rows(points, rows).astype(np.float32, copy=False) if model.stacked and hasattr(model, "table_") else None
    codes_learner.learn(rows.codes[train], rows.X[train], y, rows.folds[train])
    model._serve_codes({0: codes_learner.part()})
    if context is not None:
        context_learner.learn(context, y, overwrite=True)
        model._serve_context(context_learner.part())


def change_classes(model, change) -> None:
    """:meth:`StackedLSH.change_classes <stacklsh.stacked.StackedLSH.change_classes>`: the
    encoding after ``change``, the online learners (made from the model's own if need be)
    changed with it, and the model served from them."""
    model._check_fitted()
    before = model.encoding()
    after = before.with_class_change(change)  # ValueError for a change that cannot be made
    codes_learner, context_learner = _online_learners(model)
    codes_learner.change_classes(after)
    if context_learner is not None:
        context_learner.change_classes(after)
    model.class_table = after.params["class_table"]
    model.classes_ = np.arange(after.n_classes)
    model.class_changes_ = after.class_changes
    model._serve_codes({0: codes_learner.part()})
    if model.stacked and context_learner is not None:
        model._serve_context(context_learner.part())


def _online_learners(model):
    """The learners ``partial_fit`` goes on with (made on its first call)."""
    if not hasattr(model, "online_codes_"):
        model.online_codes_ = model.code_learners()
        model.online_context_ = model.context_learner() if model.stacked else None
    return model.online_codes_, model.online_context_
