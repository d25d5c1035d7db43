"""The whole method as one estimator: :class:`StackedLSH`, which imports no scikit-learn.

Training fits its linear SVMs with :mod:`stacklsh.batchsvm`, and takes scikit-learn only for
a logistic final classifier, imported then; loading a snapshot and labelling never do, so a
process that only labels starts without it (importing scikit-learn takes about 0.7 s and 70
MiB here). :class:`stacklsh.model.StackedLSHClassifier`
is the same estimator with scikit-learn's bases (``get_params``, ``clone``, ``score``,
the estimator checks).

Here are its parameters and their validation, inference (the paper's Algorithm 1) and the
public methods of the API; the work of fitting is :mod:`stacklsh.fitting`'s, the checks of
its input :mod:`stacklsh.checks`', the choice of an "auto" code shape
:func:`stacklsh.hashing.choose_code_shape`'s, and its encoding an
:class:`~stacklsh.encoding.Encoding`.
"""

from __future__ import annotations

import inspect
import time

import numpy as np

from stacklsh import fitting
from stacklsh.arrays import argmax_rows, scatter_rows
from stacklsh.attributes import ATTRIBUTE_SCALES, attribute_cells, attribute_columns, check_attribute_scales, check_attributes, neighbourhood_means
from stacklsh.batchsvm import batch_passes
from stacklsh.checks import check_cloud, check_int, check_int_or_auto, check_option, check_positive, check_scale, check_share
from stacklsh.classes import UNLABELLED, ClassTable
from stacklsh.context import context_cells, context_features, context_reach, context_scores
from stacklsh.encoding import Encoding
from stacklsh.features import (
    block_scores,
    compute_features,
    locality_order,
    scores_from_blocks,
    spin_scores,
    trailing_features,
)
from stacklsh.featureset import FEATURE_REVISIONS, FEATURE_SETS, REFERENCE_SPACING, FeatureConfig, block_reach, feature_cells, feature_reach, scale_for_spacing
from stacklsh.grid import MAX_AXIS_VOXELS, UNITS_PER_METRE, GridCache, cell_units, lattice_unit
from stacklsh.hashing import AUTO, AUTO_RULE, ball_masks, choose_code_shape, hash_codes, make_hyperplanes
from stacklsh.local import FULL, TABLES
from stacklsh.online import CodeLearners, ContextLearner, TrainingRows, point_folds, served_intercept, serving_table
from stacklsh.sampling import ENCODING_POINTS
from stacklsh.sgd import moments_scaling


def _spin_first(config: FeatureConfig) -> bool:
    """Whether the features start with a spin image of the cloud itself (the paper's and the
    extended set; the compact one starts with a per-voxel image): then inference scores each
    row in the kernel that builds its image (:func:`spin_scores`), the rest of the row read
    beside it, and the image block is never written."""
    return bool(config.spins) and config.spins[0].source_cell <= 0


class _Clock:
    """Writes the seconds since the last call into ``timings[stage]`` (nothing without a dict)."""

    def __init__(self, timings):
        self.timings = timings
        self.last = time.perf_counter()

    def __call__(self, stage):
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[stage] = now - self.last
            self.last = now


def _softmax(z):
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


class UnknownParameters(ValueError):
    """Estimator parameters this version does not know (:meth:`StackedLSH.params_from_doc`)."""


class StackedLSH:
    """Stacked locally hashed learning for point clouds (the paper's method).

    Features of every point, hashed by ``bits`` random hyperplanes into a code; one local
    learner per code (``local``), trained on the Hamming ball of radius ``hamming_radius``;
    then, when ``stacked``, a final linear classifier over the label distributions of each
    point's x-y-z neighbourhood, learned from out-of-fold local labels (``folds`` folds).

    Parameters
    ----------
    bits : int or "auto", default=8
        Hash bits b, 0 to 16 (0: no hashing, the global learner alone). "auto": chosen at fit
        time among 2 .. 12 (:data:`~stacklsh.hashing.AUTO_BITS`) by held-out information gain and the
        one-standard-error rule, see below.
    hamming_radius : int or "auto", default=1
        Radius h of the Hamming ball a training point is sent to (0 to 16; above ``bits``,
        the whole cube). "auto": chosen at fit time among 0 .. min(3, b), by the same rule.

        With either "auto", :meth:`fit` (:meth:`fit_clouds`), once the feature scaling is
        fixed, hashes the labelled training rows with the hyperplanes of the largest
        candidate b (those of fewer bits are their first rows) and scores every candidate
        (b, h) by its out-of-fold information gain
        (:func:`~stacklsh.hashing.held_out_information_gain`): each stacking fold's labels
        under the smoothed class counts of the other folds in their code's Hamming ball.
        Too many bits leave the cells empty and noisy and lower it. Near its top the gain
        is often nearly flat, while more bits and wider balls cost far more to fit (more,
        larger local fits), often for no measurable gain in accuracy. So the
        one-standard-error rule (Breiman et al., CART) chooses: the simplest candidate
        (fewest bits, then the smallest radius) whose gain is within one standard error of
        the best gain, that of the best's mean held-out log-loss (the rows' standard
        deviation over sqrt(n)). The choice is ``bits_`` and ``hamming_radius_``, the table
        ``information_gains_``. The parameters stay "auto" (a refit chooses again); the
        encoding (:meth:`encoding`), what fleets build on, records the chosen ints.
        :meth:`partial_fit` chooses on its first cloud's labelled points, and refuses a
        first cloud without any.
    folds : int, default=5
        Stacking folds k.
    local : {"svm", "knn", "majority"}, default="svm"
    features : {"paper", "compact", "extended"}, default="paper"
        "paper": the 16 x 16 spin image alone; "extended": see :mod:`stacklsh.features`;
        "compact": the extended set without its 0.5 m spin image.
    stacked : bool, default=True
    context_radii : tuple of float, default=(0.5, 1.0, 2.0, 4.0)
        Half-widths (m) of the neighbourhoods (cubes) of the context.
    context_columns : tuple of float, default=(0.5, 1.0, 2.0, 4.0)
        Half-widths (m) of the x-y columns (all heights) of the context; may be empty.
    scale : float or "auto", default=1.0
        What every length of the model is multiplied by: the feature set's support radii,
        voxels and eigen scales, the context's half-widths (``context_radii`` and
        ``context_columns`` are those at scale 1). A power of two, 1 to 16
        (:func:`~stacklsh.featureset.is_scale`), so that every grid stays on the lattice.
        "auto": chosen at fit time from the training clouds' point spacing
        (:mod:`stacklsh.spacing`), the power of two nearest its ratio to Oakland's training
        cloud's (:func:`~stacklsh.featureset.scale_for_spacing`): a cloud k times sparser
        gets lengths k times longer, and its supports and blocks hold as many points. The
        choice is ``scale_``, the spacing ``point_spacing_`` (:meth:`choose_scale`); the
        encoding records the number chosen.
    context_with_features : bool, default=False
        Give the final classifier the point's own features too.
    final : {"svm", "logistic"}, default="svm"
        The final (stacked) classifier.
    C : float, default=0.01
        Regularisation of the local linear SVMs (liblinear's C).
    final_C : float, default=1.0
    online_alpha : float, default=0.01
        L2 regularisation of the online (averaged SGD) fits of the local learners in
        :meth:`partial_fit`.
    final_alpha : float, default=0.01
        The same for the final classifier. Weaker (1e-3), it fits its training clouds' context
        rows: on SemanticKITTI's 19 classes a fleet from nothing fell 0.03 mean IoU short of
        its configuration in batch; stronger (0.1), a class added to a young model is not
        learned (docs/BENCHMARKS.md, "Online against batch").
    online_replay : float, default=0.5
        What the online local learners learn again of their past with each batch of new rows,
        as a share of the batch: each keeps an even sample of the rows it has learned
        (:mod:`stacklsh.replay`). A model that learns a second place keeps the first: ten
        passes over a KITTI scan after Oakland cost Oakland's test cloud 0.025 of accuracy
        without it, 0.006 with 0.5 (docs/BENCHMARKS.md, "Oakland, then a new city"). 0 learns
        the new rows alone.
    knn_k : int, default=5
    min_code_points : int, default=20
        A code with fewer training rows in its ball defers to the global learner.
    learner_rows : int or None, default=None
        Most rows of a class a local SVM of a batch fit solves on (its code's ball, or every
        row for the global learner): above it an even sample of about that many, each row
        of it costing as much as the rows it stands for (:func:`~stacklsh.batchsvm.thin_groups`),
        so that a fit's time is bounded by codes x classes, not by the rows. None: every row.
    learner_passes : int or None, default=None
        Most passes of a batch fit's local SVMs and final classifier over their rows (a fold
        learner, which starts from its full learner's answer less its fold's rows: at most
        :data:`~stacklsh.batchsvm.FOLD_EPOCHS`). None: up to
        :data:`~stacklsh.batchsvm.MAX_EPOCHS` each, liblinear's tolerance first.
    class_weight : None or "balanced", default=None
    random_state : int, default=0
        Seeds the hyperplanes and the folds.
    n_jobs : int, default=2
        Threads for the batch fits (the local learners and the final classifier).
    class_table : dict or None, default=None
        The classes, as a :class:`~stacklsh.classes.ClassTable` map (``to_doc()``): a name per
        class and the codes it reads and writes. Labels are indices into it. None: classes
        are the indices 0 .. max label.
    attributes : tuple of str, default=()
        Per-point attributes learned from beside the geometry, some of
        :data:`~stacklsh.attributes.ATTRIBUTES` ("intensity", "returns", "colour", "nir"):
        their columns (:func:`~stacklsh.attributes.attribute_columns`, normalised within each
        cloud) join every point's features. Every cloud given to fit or to label must then
        carry their fields (``fields=``, a :class:`~stacklsh.io.PointCloud`'s); one without
        them is refused with a ValueError naming what is missing.
    attribute_scales : tuple of float, default=(0.5, 1.0, 2.0)
        Half-widths (m, at scale 1; multiplied by the scale, as every length) of the cubes
        over which the ``attributes``' columns are averaged around each point, the means
        joining the point's own columns (:func:`~stacklsh.attributes.neighbourhood_means`).
        A snapshot or encoding that does not name them has none (it was made before them).

    Attributes
    ----------
    classes_ : ndarray
        Class indices 0 .. n_classes - 1.
    n_features_in_ : int
        Always 3: a model takes clouds.
    bits_ : int
        The hash bits in use: ``bits``, or the bits chosen for "auto".
    hamming_radius_ : int
        The Hamming radius in use: ``hamming_radius``, or the radius chosen for "auto".
    scale_ : float
        The scale in use: ``scale``, or the one chosen for "auto".
    point_spacing_ : float
        Only with ``scale="auto"``: the training clouds' point spacing (m) it was chosen by.
    information_gains_ : list of dict
        Only with an "auto" parameter: every candidate ``{"bits", "hamming_radius",
        "gain_bits", "stderr_bits", "best", "chosen"}``, fewer bits first: its held-out
        information gain and the standard error of it (bits), whether it has the highest
        gain and whether the one-standard-error rule chose it.
    hyperplanes_ : ndarray of shape (bits_, n_features)
    slot_of_code_ : ndarray of shape (2**bits_,)
        Learner slot of every code (0: global).

    Examples
    --------
    >>> from stacklsh.synthetic import street_scene
    >>> points, labels = street_scene(8_000, seed=1)
    >>> model = StackedLSH(bits=4, folds=3, features="compact", C=0.001).fit(points, labels)
    >>> test_points, test_labels = street_scene(8_000, seed=2)
    >>> float((model.predict(test_points) == test_labels).mean()) > 0.9
    True
    """

    def __init__(
        self,
        *,
        bits=8,
        hamming_radius=1,
        folds=5,
        local="svm",
        features="paper",
        stacked=True,
        context_radii=(0.5, 1.0, 2.0, 4.0),
        context_columns=(0.5, 1.0, 2.0, 4.0),
        scale=1.0,
        context_with_features=False,
        final="svm",
        C=0.01,
        final_C=1.0,
        online_alpha=0.01,
        final_alpha=0.01,
        online_replay=0.5,
        knn_k=5,
        min_code_points=20,
        learner_rows=None,
        learner_passes=None,
        class_weight=None,
        random_state=0,
        n_jobs=2,
        class_table=None,
        attributes=(),
        attribute_scales=ATTRIBUTE_SCALES,
    ):
        self.bits = bits
        self.hamming_radius = hamming_radius
        self.folds = folds
        self.local = local
        self.features = features
        self.stacked = stacked
        self.context_radii = context_radii
        self.context_columns = context_columns
        self.scale = scale
        self.context_with_features = context_with_features
        self.final = final
        self.C = C
        self.final_C = final_C
        self.online_alpha = online_alpha
        self.final_alpha = final_alpha
        self.online_replay = online_replay
        self.knn_k = knn_k
        self.min_code_points = min_code_points
        self.learner_rows = learner_rows
        self.learner_passes = learner_passes
        self.class_weight = class_weight
        self.random_state = random_state
        self.n_jobs = n_jobs
        self.class_table = class_table
        self.attributes = attributes
        self.attribute_scales = attribute_scales

    def params(self) -> dict:
        """The constructor's parameters as they are set (scikit-learn's ``get_params``, for a
        :class:`StackedLSH` without scikit-learn's bases)."""
        return {name: getattr(self, name) for name in inspect.signature(StackedLSH.__init__).parameters if name != "self"}

    def stored_params(self) -> dict:
        """:meth:`params` as a snapshot or an encoding writes them: without ``online_replay``
        when it is 0, as the code from before the replay wrote them (and reads them)."""
        params = self.params()
        if not params["online_replay"]:
            del params["online_replay"]
        return params

    def _check_fitted(self) -> None:
        """AttributeError before :meth:`fit` (scikit-learn's NotFittedError in
        :class:`~stacklsh.model.StackedLSHClassifier`)."""
        if not hasattr(self, "table_"):
            raise AttributeError(f"This {type(self).__name__} instance is not fitted yet: fit it, or load a fitted one (stacklsh.snapshot.load_model)")

    def validate_params(self) -> None:
        """Check every parameter; TypeError for a wrong type, ValueError for a wrong value."""
        for name in ("bits", "hamming_radius"):
            check_int_or_auto(self, name, 0, 16)
        check_int(self, "folds", 2)
        check_int(self, "knn_k", 1)
        check_int(self, "min_code_points", 1)
        for name in ("learner_rows", "learner_passes"):
            if getattr(self, name) is not None:
                check_int(self, name, 1)
        check_int(self, "random_state", 0)
        check_int(self, "n_jobs", 1)
        if self.class_table is not None:
            if not isinstance(self.class_table, dict):
                raise TypeError(f"class_table must be a class table map (ClassTable.to_doc()) or None, got {type(self.class_table).__name__}")
            ClassTable.from_doc(self.class_table)  # ValueError saying what is wrong
        check_attributes(self.attributes)
        check_attribute_scales(self.attribute_scales)
        check_option(self, "local", tuple(TABLES))
        check_option(self, "features", FEATURE_SETS)
        check_option(self, "final", ("svm", "logistic"))
        check_option(self, "class_weight", (None, "balanced"))
        for name in ("stacked", "context_with_features"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("C", "final_C", "online_alpha", "final_alpha"):
            check_positive(name, getattr(self, name))
        check_share(self, "online_replay")
        check_scale(self, "scale")
        for name, what in (("context_radii", "context radius"), ("context_columns", "context column half-width")):
            radii = getattr(self, name)
            if not isinstance(radii, (tuple, list)):
                raise TypeError(f"{name} must be a tuple or list of floats, got {radii!r}")
            for r in radii:
                check_positive(f"a {name} entry", r)
                if cell_units(2.0 * r / 3.0) is None:
                    raise ValueError(
                        f"{what} {r!r} m: its voxels of 2r/3 = {2.0 * r / 3.0:.6g} m are not a whole number of lattice quanta "
                        f"(1/{UNITS_PER_METRE} m), so its grid would not sit on the lattice; use a multiple of 0.0005 m (0.5, 1, 2, 4)"
                    )

    # -- the scale, the lattice and the reach -----------------------------------------------
    def _scale(self) -> float:
        """The scale in use: ``scale_`` once chosen, else ``scale``; ValueError for an "auto"
        scale not chosen yet (nothing that depends on lengths is known before)."""
        if hasattr(self, "scale_"):
            return self.scale_
        if isinstance(self.scale, str):
            raise ValueError("scale 'auto' is chosen from the training clouds' point spacing (fit, partial_fit or choose_scale): no length is known before")
        return float(self.scale)

    def choose_scale(self, point_spacing: float) -> StackedLSH:
        """Fix the scale: ``scale``, or for "auto" the scale of the training clouds' point
        spacing ``point_spacing`` (m, :class:`~stacklsh.spacing.SpacingSample`;
        :func:`~stacklsh.featureset.scale_for_spacing`), recorded as ``point_spacing_``.
        Sets ``scale_``; returns self."""
        self.__dict__.pop("point_spacing_", None)
        if isinstance(self.scale, str):
            self.scale_ = scale_for_spacing(point_spacing)
            self.point_spacing_ = float(point_spacing)
        else:
            self.scale_ = float(self.scale)
        return self

    def feature_config(self) -> FeatureConfig:
        """The configuration of the features this model computes: its set at its scale."""
        return FeatureConfig.named(self.features, self._scale())

    def scaled_context(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The half-widths (m) of the context's cubes and columns at this model's scale."""
        scale = self._scale()
        return tuple(r * scale for r in self.context_radii), tuple(r * scale for r in self.context_columns)

    def scaled_attribute_scales(self) -> tuple[float, ...]:
        """The half-widths (m) of the cubes the attributes are averaged over, at this model's
        scale (none without attributes)."""
        scale = self._scale()
        return tuple(s * scale for s in self.attribute_scales) if self.attributes else ()

    def _cells(self) -> list[float]:
        cells = feature_cells(self.feature_config()) + attribute_cells(self.scaled_attribute_scales())
        return cells + context_cells(*self.scaled_context()) if self.stacked else cells

    @property
    def lattice_unit(self) -> float:
        """The lattice unit U (m): the least common multiple of every voxel edge the model uses
        (spin images' neighbour grids and downsampling, eigen and column grids, the context's
        cubes and columns, the locality order's grid). Labels do not change when a cloud is
        moved by a multiple of U (8 m for the named feature sets and the default context)."""
        return lattice_unit(self._cells())

    @property
    def max_extent(self) -> float:
        """The widest cloud (m, along any axis) the model labels or learns whole: its finest
        voxel grid numbers :data:`~stacklsh.grid.MAX_AXIS_VOXELS` voxels an axis (two are kept
        for the alignment of the grid and the rounding to the lattice); a wider cloud raises
        ValueError. Label such a cloud in tiles (:mod:`stacklsh.tiles`) if only x and y are wide."""
        return (MAX_AXIS_VOXELS - 2) * min(self._cells())

    @property
    def reach(self) -> float:
        """The largest x-y distance (m) from a point to any point whose coordinates can change
        its label: the feature reach (:func:`~stacklsh.featureset.feature_reach`: the support
        of its spin images, the 3 x 3 x 3 blocks of its eigen and column grids), plus, when
        stacked, the context's (:func:`~stacklsh.context.context_reach`: the context reads
        the local labels of the points of its blocks, each of them the label of that point's
        own features). A tile classified with every point within ``reach`` of it gets the
        labels of the whole cloud, given in the same order (the thinning of dense spin image
        supports keeps neighbours by their order within a voxel)."""
        # an attribute cube is a 3 x 3 x 3 block of its voxels, as an eigen scale's
        reach = max([feature_reach(self.feature_config())] + [block_reach(c) for c in attribute_cells(self.scaled_attribute_scales())])
        return reach + context_reach(*self.scaled_context()) if self.stacked else reach

    # -- classes -------------------------------------------------------------------------
    def classes_table(self) -> ClassTable | None:
        """The :class:`~stacklsh.classes.ClassTable` of ``class_table``, or None."""
        return None if self.class_table is None else ClassTable.from_doc(self.class_table)

    def class_names(self) -> list[str]:
        """The name of each class, by index: the class table's, else the index itself."""
        table = self.classes_table()
        return list(table.names) if table is not None else [str(i) for i in getattr(self, "classes_", [])]

    def describe(self) -> dict:
        """What this model is, as plain data: its configuration, feature set and revision,
        class table (names and the codes each class reads and writes) and, once fitted, what
        it has learned."""
        table = self.classes_table()
        bits, radius = getattr(self, "bits_", self.bits), getattr(self, "hamming_radius_", self.hamming_radius)
        doc = {
            "method": {"local": self.local, "bits": bits, "hamming_radius": radius, "folds": self.folds, "stacked": self.stacked},
            "features": {"set": self.features, "revision": FEATURE_REVISIONS[self.features]},
            "scale": self._describe_scale(),
            "classes": [{"index": i, "name": name} for i, name in enumerate(self.class_names())],
            "ignore": list(table.ignore) if table is not None else [],
        }
        if not isinstance(doc["scale"]["factor"], str):  # lengths are known
            doc.update(reach_m=self.reach, lattice_unit_m=self.lattice_unit)
        doc["attributes"] = list(self.attributes)
        doc["online"] = {"replay": float(self.online_replay)}  # what a fleet started from it replays
        if self.attributes and not isinstance(doc["scale"]["factor"], str):
            doc["attribute_means_m"] = list(self.scaled_attribute_scales())  # the cubes' half-widths
        if table is not None:
            for entry, spec in zip(doc["classes"], table.classes, strict=True):
                entry.update(reads=list(spec.reads), writes=spec.writes, **({"retired": True} if spec.retired else {}))
        if self._auto():
            # "method" holds the choice once made (the parameters until then)
            doc["code_choice"] = {"by": "held-out information gain", "rule": AUTO_RULE, "bits": self.bits, "hamming_radius": self.hamming_radius}
            if hasattr(self, "information_gains_"):
                gains = self.information_gains_
                chosen = next(g for g in gains if (g["bits"], g["hamming_radius"]) == (self.bits_, self.hamming_radius_))
                best = next((g for g in gains if g.get("best")), None) or max(gains, key=lambda g: g["gain_bits"])
                doc["code_choice"].update(chosen=dict(chosen), best=dict(best), candidates=[dict(g) for g in gains])
        if hasattr(self, "classes_"):
            doc["features"]["per_point"] = int(self.n_point_features_)
            doc["learned"] = {
                "points": int(getattr(self, "points_learned_", 0)), "codes_populated": int((self.slot_of_code_ > 0).sum()) if hasattr(self, "slot_of_code_") else 0,
                "codes": 1 << self.bits_, "final_classifier": self.serves_stacked,
            }
        return doc

    def _describe_scale(self) -> dict:
        """The scale of :meth:`describe`: its factor (the parameter until an "auto" one is
        chosen), how it was set, and for "auto" the spacing measured and the reference."""
        auto = isinstance(self.scale, str)
        scale = {"factor": getattr(self, "scale_", self.scale if auto else float(self.scale)), "by": "point spacing" if auto else "given"}
        if hasattr(self, "point_spacing_"):
            scale["point_spacing_m"] = self.point_spacing_
        if auto:
            scale["reference_spacing_m"] = REFERENCE_SPACING
        return scale

    # -- features ------------------------------------------------------------------------
    def compute_features(self, points, *, fields=None, reference=None, grids: GridCache | None = None):
        """Raw (unscaled) features of every point of a cloud, and the feature report;
        ``grids``: the cloud's cache from :meth:`voxel_ordered_grids`, shared with the context.
        With ``attributes``, the columns of the cloud's ``fields`` follow the geometry's
        (:meth:`attribute_columns`; ``reference``: see there)."""
        points, _ = check_cloud(points)
        # first: a cloud without the attributes' fields costs no features
        columns = self.attribute_columns(fields, len(points), reference) if self.attributes else None
        if columns is not None and grids is None:  # one set of grids for the features and the attributes' means
            grids = GridCache.centred(points, self.lattice_unit)
        F, report = compute_features(points, self.feature_config(), grids=grids)  # which checks the two agree
        return (F, report) if columns is None else (np.hstack([F, self.attribute_means(columns, grids)]), report)

    def attribute_columns(self, fields, n_points: int, reference=None) -> np.ndarray:
        """The columns of this model's ``attributes`` for a cloud of ``n_points`` points with
        per-point ``fields`` (float32 (n_points, k); k = 0 without attributes).
        ``reference``: the whole cloud's :func:`~stacklsh.attributes.rank_references`, when
        the cloud is a tile of it, so that the tile's columns are the whole cloud's. ValueError
        naming the fields missing."""
        return attribute_columns(fields, self.attributes, n_points, reference)

    def attribute_means(self, columns, grids: GridCache) -> np.ndarray:
        """:meth:`attribute_columns` of a cloud (in the order of its ``grids``) followed by
        their means over this model's attribute cubes: the attribute part of each row."""
        return neighbourhood_means(columns, grids, self.scaled_attribute_scales())

    def voxel_ordered_grids(self, points, *, with_context: bool = True) -> tuple[np.ndarray, GridCache]:
        """The order in which a cloud's points are labelled or learned, voxel by voxel
        (:func:`~stacklsh.features.locality_order`: the feature kernels then write their
        rows in sequence), and the cloud's grid cache in that order, on the lattice, its
        eigen scales and (``with_context``) context cubes grouped in one doubling ladder: one
        set of grids that the features and the context share."""
        config = self.feature_config()
        grids = GridCache.centred(points, self.lattice_unit)
        order = locality_order(None, config, units=grids.units)
        grids = grids.take(order)
        context = [2.0 * r / 3.0 for r in self.scaled_context()[0]] if with_context and self.stacked else []
        grids.prepare([2.0 * s / 3.0 for s in config.eigen_scales] + context)
        return order, grids

    def _scaled(self, F, inplace=False):
        # in place when F is our own: a fresh copy of a wide cloud costs more than the arithmetic
        X = F if inplace else np.array(F, dtype=np.float32)
        np.subtract(X, self.feature_mean_.astype(np.float32), out=X)
        np.multiply(X, (1.0 / self.feature_scale_).astype(np.float32), out=X)
        return X

    def _codes(self, Xs):
        if len(self.hyperplanes_) == 0:
            return np.zeros(len(Xs), dtype=np.int64)
        return hash_codes(Xs, self.hyperplanes_)

    # -- fitting (stacklsh.fitting) ------------------------------------------------------
    def fit(self, points, labels, *, point_features=None, fields=None):
        """Fit on one cloud. ``labels`` are class indices, 255 for geometry-only points.

        ``point_features`` may pass precomputed :meth:`compute_features` output; ``fields``,
        the cloud's per-point fields, which a model with ``attributes`` needs. The same as
        ``fit_clouds([(points, labels, point_features, fields)])``.
        """
        return self.fit_clouds([(points, labels, point_features, fields)])

    def fit_clouds(self, clouds, *, max_points=None, encoding_points=ENCODING_POINTS, point_spacing=None, on_step=None):
        """Fit on several clouds, each cloud's features and context computed within it.

        Parameters
        ----------
        clouds : sequence of tuples (points, labels[, point_features[, fields[, reference]]])
            Read by index (``len(clouds)``, ``clouds[i]``), in two passes when ``stacked``: a
            lazy sequence (files read on access) keeps one cloud in memory at a time. Each
            pass must give the same cloud. ``point_features`` may be None (computed here);
            ``fields``: the cloud's per-point fields (``PointCloud.fields``), which the
            ``attributes`` read; ``reference``: the whole file's
            :func:`~stacklsh.attributes.rank_references` when the cloud is a tile of it.
        max_points : int or None
            Most labelled points to learn from. Above it the classes with the most points are
            thinned, evenly (a seeded hash of each point's cloud and index picks them): each
            class keeps min(its count, q) points, q as large as the cap allows, so every class
            is kept. None: every labelled point.
        encoding_points : int
            With several clouds, the feature scaling and hyperplanes (:meth:`init_encoding`)
            come from this many points drawn evenly across every cloud (the same hash); with
            one cloud, from all of its points.
        point_spacing : float or None
            With ``scale="auto"``: the clouds' point spacing (m), when the caller measured it
            (:class:`~stacklsh.spacing.SpacingSample`, as it read them); None: measured
            here, by a pass that reads every cloud once more.
        on_step : callable, optional
            Called as ``on_step(step, index)`` before each step: ``("spacing", i)`` for the
            pass that measures an "auto" scale's spacing, ``("features", i)`` for the
            first pass over cloud i, ``("choose", None)`` before an "auto" ``bits`` or
            ``hamming_radius`` is chosen, ``("local", None)`` before the local learners are fitted,
            ``("context", i)`` for the second pass, ``("final", None)`` before the final
            classifier.

        Memory between clouds: the raw features of the labelled points kept (at most
        ``max_points``) and the encoding sample, never every point's features. The second
        pass recomputes each cloud's features to score its points out of fold and build its
        context rows (one cloud alone keeps its features from the first pass). The steps:
        :class:`stacklsh.fitting.CloudsFit`.
        """
        fitting.fit_clouds(self, clouds, max_points=max_points, encoding_points=encoding_points, point_spacing=point_spacing, on_step=on_step)
        return self

    def init_encoding(self, point_features):
        """Fix what turns features into codes, from a first cloud's ``point_features``: the
        feature scaling, the hyperplanes and the Hamming ball. With an "auto" ``bits`` or
        ``hamming_radius``, the scaling alone: the hyperplanes and the ball wait for
        :meth:`choose_code_shape`. Returns self."""
        fitting.init_encoding(self, point_features)
        return self

    def _auto(self) -> bool:
        """Whether ``bits`` or ``hamming_radius`` is "auto" (chosen from the training rows)."""
        return any(isinstance(v, str) and v == AUTO for v in (self.bits, self.hamming_radius))

    def _set_code_shape(self, bits, radius):
        # the first ``bits`` hyperplanes of the seed (make_hyperplanes is prefix-stable)
        self.bits_, self.hamming_radius_ = bits, radius
        self.hyperplanes_ = make_hyperplanes(self.n_point_features_, max(bits, 1), self.random_state)[:bits]
        self.masks_ = ball_masks(bits, min(radius, bits))

    def choose_code_shape(self, X, y, folds) -> StackedLSH:
        """Choose the "auto" ``bits`` and ``hamming_radius`` from labelled training rows: ``X``
        standardised by this model's scaling (:meth:`init_encoding`), ``y`` their classes,
        ``folds`` their stacking folds. Every candidate of
        :func:`~stacklsh.hashing.code_shape_candidates` is scored by
        :func:`~stacklsh.hashing.held_out_information_gain`, its gain and the standard error
        of it; the one-standard-error rule (:func:`~stacklsh.hashing.one_standard_error_choice`)
        takes the simplest candidate (fewest bits, then the smallest radius) within one
        standard error of the best gain (:func:`~stacklsh.hashing.choose_code_shape`). Sets
        ``bits_``, ``hamming_radius_``, ``information_gains_``, the hyperplanes and the ball.
        Returns self."""
        shape, self.information_gains_ = choose_code_shape(
            X, y, folds, self.bits, self.hamming_radius, seed=self.random_state, n_classes=len(self.classes_), n_folds=self.folds,
        )
        self._set_code_shape(*shape)
        return self

    def partial_fit(self, points, labels, classes=None, *, point_features=None, fields=None):
        """Learn from one more labelled cloud, online (one averaged-SGD pass of the linear
        learners), exactly as a fleet learns it (:mod:`stacklsh.online`).

        The first call fixes what later calls build on: ``classes`` (required then), the
        feature scaling (from this cloud) and the hyperplanes, so that codes never move. A
        code serves once its ball has brought it ``min_code_points`` rows; until then the
        global learner serves it. The final classifier learns from the cloud's context rows
        as the model before it gives them (out-of-fold local scores; a fleet's hashers hold
        that model), so a first cloud teaches the local learners alone. After :meth:`fit`,
        learning goes on from the batch solution.
        Linear local learners only (``local="svm"``).

        An "auto" ``bits`` or ``hamming_radius`` is chosen on the first call, from the
        labelled points of its cloud (:meth:`choose_code_shape`), and kept from then on: a
        first cloud without labelled points is refused (ValueError), since nothing could be
        chosen from it. An "auto" ``scale`` too, from the point spacing of its points.
        """
        fitting.partial_fit(self, points, labels, classes, point_features=point_features, fields=fields)
        return self

    def change_classes(self, change):
        """Change the class table of a fitted model as a running fleet does
        (:class:`~stacklsh.classes.ClassChange`: add, split, rename or remove a class): the
        same codes, every class keeping what it learned and its index, a class added or split
        off learning from the next labelled clouds given to :meth:`partial_fit` at the pace
        of the others (:meth:`~stacklsh.local.LinearTable.add_class`). The model's learners become online ones (a batch fit's go on from
        its solution). ValueError saying why the change cannot be made."""
        fitting.change_classes(self, change)
        return self

    def training_rows(self, points, labels, *, point_features=None, fields=None, overwrite: bool = False) -> TrainingRows:
        """What a labelled cloud gives the learners (:class:`~stacklsh.online.TrainingRows`),
        from a model with an encoding. ``overwrite``: standardise ``point_features`` (float32)
        in place, when the caller has no further use for them (a copy of a wide cloud costs
        more than the arithmetic); features computed here are always standardised in place.
        ``fields``: the cloud's per-point fields, for a model with ``attributes``."""
        F = self.compute_features(points, fields=fields)[0] if point_features is None else np.asarray(point_features)
        X = self._scaled(F, inplace=point_features is None or (overwrite and F.dtype == np.float32))
        folds = point_folds(points, self.folds, self.random_state)
        return TrainingRows(X, self._codes(X), folds, np.asarray(labels) != UNLABELLED)

    def context_rows(self, points, rows: TrainingRows, *, grids: GridCache | None = None) -> np.ndarray:
        """Context rows of the labelled points of ``rows``, from out-of-fold local scores (each
        point scored by the learners of its code that never saw its fold); ``grids``: the
        cloud's cache from :meth:`voxel_ordered_grids`, shared with the features."""
        folds = np.where(rows.labelled, rows.folds, FULL)
        scores = self.table_.scores(rows.X, self.slot_of_code_[rows.codes], folds)
        return self._context(np.asarray(points, np.float64), scores, rows.X, np.flatnonzero(rows.labelled), grids=grids)  # which checks the two agree

    def _make_table(self):
        # an unstacked model never asks for out-of-fold scores: only the full learners
        return TABLES[self.local](
            len(self.classes_), self.folds if self.stacked else 0, C=self.C, alpha=self.online_alpha, class_weight=self.class_weight, n_jobs=self.n_jobs, k=self.knn_k,
            class_rows=self.learner_rows, max_epochs=batch_passes(self.learner_passes), fold_epochs=batch_passes(self.learner_passes, fold=True),
        )

    def _context(self, points, scores, Xs, rows=None, grids: GridCache | None = None):
        # the context rows of the points ``rows`` (indices; None: every point), the only ones
        # made, before the point's own features join them
        radii, columns = self.scaled_context()
        C = context_features(points, scores, radii, columns=columns, grids=grids, rows=rows)
        if not self.context_with_features:
            return C
        return np.hstack([C, Xs if rows is None else Xs[rows]])

    # -- the encoding and the model in parts (stacklsh.encoding, stacklsh.parts) ----------
    def _encoding_params(self) -> dict:
        """The parameters, an "auto" ``bits`` or ``hamming_radius`` as the int chosen, the
        scale as the number in use; a scale of 1 is left out, and no ``attributes`` (or
        ``attribute_scales``) entry is written when there are none, so that such an encoding
        has the parameters, and the id, of the encodings from before scales and attributes."""
        params = self.stored_params()
        if not params["attributes"]:
            del params["attributes"]
        if not self.attributes or not params["attribute_scales"]:
            del params["attribute_scales"]  # none: what an encoding from before them reads
        if self._auto():
            if not hasattr(self, "bits_"):
                raise ValueError("bits or hamming_radius 'auto' has no encoding before it is chosen from labelled rows (fit, partial_fit or choose_code_shape)")
            params.update(bits=int(self.bits_), hamming_radius=int(self.hamming_radius_))
        scale = self._scale()
        if scale == 1:
            del params["scale"]
        else:
            params["scale"] = scale
        return params

    def encoding(self) -> Encoding:
        """What fixes this model's codes (:class:`~stacklsh.encoding.Encoding`): its
        parameters, class count, feature width and revision, scaling, hyperplanes and ball,
        and ``id``, a digest of them. Every learner built on it (:mod:`stacklsh.online`) is
        tagged with that id. An "auto" ``bits`` or ``hamming_radius`` is recorded as the int
        chosen: the encoding of an auto model is that of a model given those ints (the same
        codes, the same id)."""
        return Encoding(
            params=self._encoding_params(), n_classes=len(self.classes_), n_point_features=int(self.n_point_features_),
            feature_revision=FEATURE_REVISIONS[self.features], feature_mean=self.feature_mean_, feature_scale=self.feature_scale_,
            hyperplanes=self.hyperplanes_, masks=self.masks_, class_changes=getattr(self, "class_changes_", ()),
        )

    @staticmethod
    def params_from_doc(params: dict) -> dict:
        """Parameters as a snapshot or an encoding stores them (msgpack gives tuples back as
        lists) as the constructor takes them: a copy, the neighbourhood half-widths and the
        attributes tuples. :class:`UnknownParameters` (a ValueError) naming any parameter this
        code does not know: a model or encoding of a newer version, which older code cannot
        serve as it was meant."""
        params = dict(params)
        unknown = sorted(set(params) - set(inspect.signature(StackedLSH.__init__).parameters) - {"self"})
        if unknown:
            raise UnknownParameters(f"parameter{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} unknown to this version of stacklsh: "
                             "written by a newer one (upgrade stacklsh to read it)")
        # without the key: a model with attributes from before their means averages none; one
        # without attributes has nothing to average, and keeps the default as a new one
        params.setdefault("attribute_scales", () if params.get("attributes") else ATTRIBUTE_SCALES)
        # without the key: a model or encoding from before the replay replays nothing, and
        # keeps its encoding's id
        params.setdefault("online_replay", 0.0)
        for name in ("context_radii", "context_columns", "attributes", "attribute_scales"):
            if isinstance(params.get(name), list):
                params[name] = tuple(params[name])
        return params

    @classmethod
    def from_encoding(cls, encoding: Encoding) -> StackedLSH:
        """A model that computes the features and codes of ``encoding`` (it labels clouds once
        :meth:`serve_parts` gave it learners). ValueError or TypeError for bad parameters."""
        model = cls(**cls.params_from_doc(encoding.params))
        model.validate_params()
        model.classes_ = np.arange(encoding.n_classes)
        model.n_features_in_ = 3
        model.n_point_features_ = encoding.n_point_features
        # writable copies: the kernels are compiled for writable arrays
        model.feature_mean_ = np.array(encoding.feature_mean)
        model.feature_scale_ = np.array(encoding.feature_scale)
        model.hyperplanes_ = np.array(encoding.hyperplanes)
        model.masks_ = np.array(encoding.masks)
        model.bits_, model.hamming_radius_ = model.bits, model.hamming_radius  # ints: encodings record the choice
        model.scale_ = float(model.scale)  # a number: encodings record the choice
        if encoding.class_changes:
            model.class_changes_ = encoding.class_changes
        return model

    def serve_parts(self, shards: dict, context: dict | None = None) -> StackedLSH:
        """Label clouds with the learners of ``shards`` (``{i: part}``, shard 0 among them,
        see :class:`~stacklsh.online.CodeLearners`) and, when given, the final classifier of
        ``context`` (a :class:`~stacklsh.online.ContextLearner` part). Without it the model
        labels by its local learners alone. Parts are taken as they are: check them first."""
        self._serve_codes(shards)
        self._serve_context(context)
        return self

    def _serve_codes(self, shards: dict) -> None:
        self.table_, self.slot_of_code_, self.code_counts_, self.points_learned_ = serving_table(self.encoding(), shards)
        self.n_slots_ = len(self.table_.n_seen_) // (self.table_.folds + 1)

    def _serve_context(self, context: dict | None) -> None:
        for k in ("context_moments_", "context_mean_", "context_scale_", "final_coef_", "final_intercept_"):
            self.__dict__.pop(k, None)
        if context is not None:
            self.context_moments_ = context["moments"]
            self.context_mean_, self.context_scale_ = moments_scaling(context["moments"])
            self.final_coef_, self.final_intercept_ = context["coef"], served_intercept(context)

    def code_learners(self, shard: int = 0, shards: int = 1) -> CodeLearners:
        """The code learners of shard ``shard`` of ``shards``, going on from this model's
        learners once it has any (a batch fit, a snapshot), fresh before."""
        encoding = self.encoding()
        if not hasattr(self, "table_"):
            return CodeLearners(encoding, shard, shards)
        return CodeLearners.from_table(encoding, self.table_, self.slot_of_code_, self.points_learned_, shard, shards)

    def context_learner(self) -> ContextLearner:
        """The final classifier as an online learner, going on from this model's once it has one."""
        encoding = self.encoding()
        if not hasattr(self, "final_coef_"):
            return ContextLearner(encoding)
        moments = getattr(self, "context_moments_", None)
        if moments is None:  # a model that never kept moments: rebuilt from mean and scale
            n = float(self.points_learned_)
            moments = np.vstack([np.full_like(self.context_mean_, n), self.context_mean_ * n, (self.context_scale_**2 + self.context_mean_**2) * n])
        return ContextLearner.from_weights(encoding, self.final_coef_, self.final_intercept_, moments, self.points_learned_)

    # -- inference (the paper's Algorithm 1) ---------------------------------------------
    @property
    def serves_stacked(self) -> bool:
        """Whether labels come through the final classifier: a stacked model that has one (a
        fleet's model before its first context part labels by its local learners alone)."""
        return self.stacked and hasattr(self, "final_coef_")

    def local_scores(self, points, *, point_features=None, fields=None, reference=None, timings=None):
        """Scores of the full local learners: step one of Algorithm 1.

        ``timings``, a dict, receives the seconds of the stages "features", "hash", "local";
        ``fields`` and ``reference``: as :meth:`decision_function`.
        """
        self._check_fitted()
        points, _ = check_cloud(points)
        clock = _Clock(timings)
        if point_features is None:
            Xs = self._scaled(self.compute_features(points, fields=fields, reference=reference)[0], inplace=True)
        else:
            Xs = self._scaled(np.asarray(point_features, np.float32))
        clock("features")
        slots = self.slot_of_code_[self._codes(Xs)]
        clock("hash")
        scores = self.table_.scores(Xs, slots)
        clock("local")
        return scores, Xs

    def decision_function(self, points, *, point_features=None, fields=None, reference=None, timings=None):
        """Final class scores of every point of a cloud, shape (n, n_classes).

        ``fields``: the cloud's per-point fields (``PointCloud.fields``), which a model with
        ``attributes`` needs (ValueError naming what is missing without them); ``reference``:
        the whole cloud's :func:`~stacklsh.attributes.rank_references` when this cloud is a
        tile of it. ``timings``, a dict, receives the seconds of each stage: "features", "local" (the
        codes and the local scores; with k-NN and majority tables "hash" apart), "context"
        (the neighbourhood distributions and the final classifier). With the paper's and the
        extended features each row is scored as its first spin image is built: "local" then
        holds those images, and "features" the voxel order, the grids and the other features.
        """
        self._check_fitted()
        if not hasattr(self.table_, "fused_scores"):
            return self._decision_by_stages(points, point_features, fields, reference, timings)
        stacked = self.serves_stacked
        points, _ = check_cloud(points)
        clock = _Clock(timings)
        order = None
        if point_features is None:
            # on the lattice, then in voxel order: every kernel then writes the wide feature
            # rows in sequence, where input order scatters them over memory; the scores go
            # back at the end
            config = self.feature_config()
            # checked first: a cloud without the attributes' fields costs no features
            columns = self.attribute_columns(fields, len(points), reference) if self.attributes else None
            order, grids = self.voxel_ordered_grids(points, with_context=stacked)
            # the rows are scored where they are made, never written out: in the kernel that
            # builds their first images, or put together from their voxels' blocks; rows with
            # attributes are written whole, the columns beside the geometry's
            F = None
            if columns is not None:
                F = np.hstack([compute_features(None, config, grids=grids)[0], self.attribute_means(columns[order], grids)])
            elif _spin_first(config):
                tail = trailing_features(None, config, grids=grids)
            elif not scores_from_blocks(config):
                F = compute_features(None, config, grids=grids)[0]
        else:
            F = np.asarray(point_features, np.float32)
            grids = None
        clock("features")
        inv_scale = (1.0 / self.feature_scale_).astype(np.float32)  # as in _scaled
        feature_mean = self.feature_mean_.astype(np.float32)
        W, b, k = self._final_weights() if stacked else (None, None, 0)
        own = W[:, k:] if stacked and self.context_with_features else None
        if F is None:
            scorer = self.table_.row_scorer(feature_mean, inv_scale, self.hyperplanes_, self.slot_of_code_, own)
            if _spin_first(config):
                scores, own_term, _ = spin_scores(None, config.spins[0], scorer, tail, units=grids.units)
            else:
                scores, own_term = block_scores(config, grids, scorer)
        else:
            scores, own_term = self.table_.fused_scores(F, feature_mean, inv_scale, self.hyperplanes_, self.slot_of_code_, own)
        clock("local")
        if stacked:
            radii, columns = self.scaled_context()
            scores = context_scores(None if grids is not None else points, scores, radii, W[:, :k], b, columns=columns, grids=grids)
            if own is not None:
                scores += own_term
            clock("context")
        scores = scores.astype(np.float32, copy=False)
        if order is None:
            return scores
        out = np.empty_like(scores)
        scatter_rows(out, scores, order)
        return out

    def _final_weights(self):
        # the standardisation is folded into the final weights, and the point's own features
        # meet their weights apart: no standardised copy, no stacked copy of the wide rows
        W = (self.final_coef_ / self.context_scale_).astype(np.float32)
        b = self.final_intercept_ - W @ self.context_mean_
        return W, b, len(self.classes_) * (1 + len(self.context_radii) + len(self.context_columns))

    def _decision_by_stages(self, points, point_features, fields, reference, timings):
        scores, Xs = self.local_scores(points, point_features=point_features, fields=fields, reference=reference, timings=timings)
        if not self.serves_stacked:
            return scores
        clock = _Clock(timings)
        radii, columns = self.scaled_context()
        ctx = context_features(np.asarray(points, np.float64), scores, radii, columns=columns)
        W, b, k = self._final_weights()
        out = ctx @ W[:, :k].T + b
        if self.context_with_features:
            out += Xs @ W[:, k:].T
        clock("context")
        return out.astype(np.float32)

    def predict_proba(self, points, *, point_features=None, fields=None, reference=None):
        """Class probabilities: vote fractions for unstacked k-NN and majority models, else the
        softmax of the linear scores (ranked like the labels, not calibrated). ``fields``,
        ``reference``: as :meth:`decision_function`."""
        return self.proba_from_scores(self.decision_function(points, point_features=point_features, fields=fields, reference=reference))

    def proba_from_scores(self, scores):
        """:meth:`predict_proba` from :meth:`decision_function` output."""
        if not self.serves_stacked and self.local in ("knn", "majority"):
            return scores
        return _softmax(scores.astype(np.float64)).astype(np.float32)

    def predict(self, points, *, point_features=None, fields=None, reference=None):
        """One class index (uint8) per point of a cloud, in input order. ``fields``,
        ``reference``: as :meth:`decision_function`."""
        return argmax_rows(self.decision_function(points, point_features=point_features, fields=fields, reference=reference), np.uint8)
