"""The feature sets' configuration: what each set computes, its revision, its columns' names and
bounds, and the voxel edges and reach of its grids; arithmetic on the configuration alone.

The kernels that compute the features are :mod:`stacklsh.features` (its notes describe each
set). This module imports no numba, so that what only names or checks a set (the command's
parser, a snapshot's revision check, the gateway's settings) does not load the JIT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

#: Voxels of a spin image's neighbour grid per support radius: the grid's edge is radius / 2.
SPIN_CELLS_PER_RADIUS = 2

#: The lattice unit of the named feature sets with the default context radii (m), at scale 1.
LATTICE_UNIT = 8.0

#: The point spacing (m, :mod:`stacklsh.spacing`) of Oakland's training cloud (part3_an),
#: where the named sets' lengths were chosen: a cloud of this spacing gets scale 1.
REFERENCE_SPACING = 0.151

#: The scales a model may take: powers of two from 1 to 16. Not below 1: a street's objects
#: are as large whatever scans them, and the named sets' lengths are theirs; only data too
#: sparse for them needs longer ones (Oakland's other clouds are at 0.29 to 0.82 times
#: part3_an's spacing, a KITTI scan at 0.53, an airborne tile at 1.5 to 2.1).
MIN_SCALE, MAX_SCALE = 1.0, 16.0


def is_scale(value) -> bool:
    """Whether ``value`` is a scale a model may take: a power of two (a float or an int, not a
    bool) in [:data:`MIN_SCALE`, :data:`MAX_SCALE`].

    >>> is_scale(4), is_scale(0.5), is_scale(3.0), is_scale(32.0)
    (True, False, False, False)
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    value = float(value)
    return MIN_SCALE <= value <= MAX_SCALE and math.frexp(value)[0] == 0.5


def scale_for_spacing(spacing: float) -> float:
    """The scale of a cloud of point spacing ``spacing`` (m): the power of two nearest (in
    log2) ``spacing / REFERENCE_SPACING``, within [:data:`MIN_SCALE`, :data:`MAX_SCALE`]
    (a cloud denser than part3_an keeps the named lengths).

    Powers of two keep every voxel edge a whole number of lattice quanta and the doubling
    eigen and context grids one ladder (:mod:`stacklsh.grid`), the lattice unit ``8 * scale``
    m; and a survey a little denser or sparser than another gets the same scale, so the same
    features. ValueError for a spacing that is not a finite number > 0.

    >>> scale_for_spacing(0.5 * REFERENCE_SPACING), scale_for_spacing(1.6 * REFERENCE_SPACING), scale_for_spacing(3.2 * REFERENCE_SPACING)
    (1.0, 2.0, 4.0)
    """
    if isinstance(spacing, bool) or not isinstance(spacing, (int, float, np.integer, np.floating)) or not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"a point spacing must be a finite number of metres > 0, got {spacing!r}")
    power = round(math.log2(float(spacing) / REFERENCE_SPACING))
    return float(2.0 ** min(max(power, math.log2(MIN_SCALE)), math.log2(MAX_SCALE)))


@dataclass(frozen=True)
class SpinImageConfig:
    """One spin image: support radius (m), bins a side, and neighbour limits."""

    radius: float = 0.5
    bins: int = 16
    max_neighbours: int = 256
    min_neighbours: int = 5
    source_cell: float = 0.0  # > 0: read neighbours from a cloud downsampled to this voxel edge
    per_voxel: bool = False  # with source_cell: one image per downsampled voxel, shared by its points
    vertical_axis: bool = False  # spin about +z instead of the PCA normal (a variant, not the paper's)


@dataclass(frozen=True)
class FeatureConfig:
    """What features a model computes. ``paper()``, ``compact()`` and ``extended()`` are the
    named sets (:data:`FEATURE_SETS`)."""

    name: str = "paper"
    spins: tuple[SpinImageConfig, ...] = (SpinImageConfig(),)
    eigen_scales: tuple[float, ...] = ()
    column_cells: tuple[float, ...] = ()

    @classmethod
    def paper(cls) -> FeatureConfig:
        return cls()

    @classmethod
    def paper_z(cls) -> FeatureConfig:
        """The paper's spin image spun about +z instead of the normal: our variant."""
        return cls(name="paper-z", spins=(SpinImageConfig(vertical_axis=True),))

    @classmethod
    def extended(cls) -> FeatureConfig:
        return cls(
            name="extended",
            # revision 2: the fine image from 64 neighbours at most, the coarse one per 40 cm
            # voxel from 32. The fine image spins about the normal: about +z it helps batch
            # fits and hurts online ones (docs/BENCHMARKS.md)
            spins=(
                SpinImageConfig(max_neighbours=64),
                SpinImageConfig(radius=1.0, bins=8, max_neighbours=32, source_cell=0.4, per_voxel=True),
            ),
            # revision 4: a 4 m scale (a tree crown, a storey), no columns: their heights above
            # the lowest point nearby grow with the building, and a linear learner carries the
            # training street's building heights into every street (docs/BENCHMARKS.md)
            eigen_scales=(0.25, 0.5, 1.0, 2.0, 4.0),
        )

    @classmethod
    def compact(cls) -> FeatureConfig:
        # the extended set without its 0.5 m image: rows of 124 features, not 380, and the
        # set a fleet on two cores labels and learns at sensor rate (docs/BENCHMARKS.md)
        extended = cls.extended()
        return cls(name="compact", spins=extended.spins[1:], eigen_scales=extended.eigen_scales, column_cells=extended.column_cells)

    @classmethod
    def named(cls, name: str, scale: float = 1.0) -> FeatureConfig:
        """The named set ``name`` (:data:`FEATURE_SETS`), its lengths times ``scale``
        (:meth:`scaled`)."""
        if name not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {name!r}: expected one of {', '.join(FEATURE_SETS)}")
        return getattr(cls, name.replace("-", "_"))().scaled(scale)

    def scaled(self, scale: float) -> FeatureConfig:
        """This set with every length times ``scale`` (a power of two, :func:`is_scale`):
        support radii, downsampling voxels, eigen scales, column cells. Counts (bins,
        neighbour limits) stay: on a cloud ``scale`` times sparser, a support holds as many
        points, and every feature (shares, ratios, heights in units of the scale) is the
        same as at scale 1 on the cloud shrunk ``scale`` times.

        >>> FeatureConfig.compact().scaled(2.0).eigen_scales
        (0.5, 1.0, 2.0, 4.0, 8.0)
        """
        if not is_scale(scale):
            raise ValueError(f"scale must be a power of two in [{MIN_SCALE:g}, {MAX_SCALE:g}], got {scale!r}")
        if scale == 1:
            return self
        spins = tuple(replace(s, radius=s.radius * scale, source_cell=s.source_cell * scale) for s in self.spins)
        return replace(self, spins=spins, eigen_scales=tuple(s * scale for s in self.eigen_scales), column_cells=tuple(c * scale for c in self.column_cells))


#: The named feature sets, cheapest first ("paper-z": the paper's image spun about +z).
FEATURE_SETS = ("paper", "paper-z", "compact", "extended")


#: Revision of each named feature set. It goes up whenever the set computes other features;
#: a model or a fleet's encoding made with another revision is refused (:func:`check_revision`)
#: rather than fed features it never learned from. Revision 2 of "extended": the 0.5 m image
#: from at most 64 neighbours, the 1 m image one per 40 cm voxel from at most 32. Revision 2
#: of "paper", "paper-z" and "compact", 3 of "extended": every grid on the fixed lattice,
#: features from quantised coordinates (see the module notes). Revision 3 of "compact", 4 of
#: "extended": no point counts, no columns, a 4 m eigen scale.
FEATURE_REVISIONS = {"paper": 2, "paper-z": 2, "compact": 3, "extended": 4}


def check_revision(name: str, revision: int) -> None:
    """ValueError unless ``revision`` is the current revision of feature set ``name``."""
    current = FEATURE_REVISIONS.get(name)
    if current is None:
        raise ValueError(f"unknown feature set {name!r}: expected one of {sorted(FEATURE_REVISIONS)}")
    if revision != current:
        raise ValueError(
            f"made with revision {revision} of the {name!r} features, and this version computes revision {current}: "
            "retrain the model (stacklsh train) and start the fleet from it"
        )


EIGEN_NAMES = (
    "linearity", "planarity", "scattering", "omnivariance", "eigenentropy", "curvature",
    "normal_verticality", "axis_verticality", "z_above_mean", "z_above_min", "z_below_max",
    "log_spread",
)
COLUMN_NAMES = ("z_above_column_min", "z_below_column_max")


def feature_names(config: FeatureConfig) -> list[str]:
    """Column names of :func:`~stacklsh.features.compute_features` for ``config``."""
    names = []
    for s in config.spins:
        names += [f"spin{s.radius:g}_a{a}_b{b}" for a in range(s.bins) for b in range(s.bins)]
    for scale in config.eigen_scales:
        names += [f"{n}@{scale:g}" for n in EIGEN_NAMES]
    for cell in config.column_cells:
        names += [f"{n}@{cell:g}" for n in COLUMN_NAMES]
    return names


#: Slack on every bound of :func:`feature_bounds`, for the rounding of float32 features.
BOUND_SLACK = 1e-3


def feature_bounds(config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """The least and greatest value each feature of ``config`` can take, by construction,
    whatever the cloud (float64 arrays in :func:`feature_names` order, with
    :data:`BOUND_SLACK` of room): spin image cells are shares (0..1); eigenvalue ratios and
    verticalities 0..1, omnivariance and change of curvature up to 1/3, eigen-entropy up to
    ln 3; heights within a block of three voxels of ``2 s / 3`` lie within two scales; the
    spread of a block is at most its width, and at least the floor of its eigenvalues
    (1e-12 m^2 each). Column heights, in metres, are bounded by nothing but the cloud. A
    feature row outside them was not computed by this code: the learners refuse it.

    Examples
    --------
    >>> lo, hi = feature_bounds(FeatureConfig.compact())
    >>> len(lo) == len(feature_names(FeatureConfig.compact())), float(hi[0])
    (True, 1.001)
    """
    low, high = [], []
    for s in config.spins:
        low += [0.0] * s.bins**2
        high += [1.0] * s.bins**2
    for scale in config.eigen_scales:
        spread_floor = 0.5 * np.log(3e-12) - np.log(scale)
        low += [0, 0, 0, 0, 0, 0, 0, 0, -2, 0, 0, spread_floor]
        high += [1, 1, 1, 1 / 3, np.log(3), 1 / 3, 1, 1, 2, 2, 2, 0.5 * np.log(3)]
    for _ in config.column_cells:
        low += [0.0, 0.0]
        high += [np.inf, np.inf]
    return np.asarray(low, np.float64) - BOUND_SLACK, np.asarray(high, np.float64) + BOUND_SLACK


def feature_cells(config: FeatureConfig) -> list[float]:
    """Every voxel edge (m) the features of ``config`` use: each spin image's neighbour grid
    (radius / 2) and downsampling, the eigen scales' grids (2 s / 3), the columns."""
    cells = []
    for s in config.spins:
        cells.append(s.radius / SPIN_CELLS_PER_RADIUS)
        if s.source_cell > 0:
            cells.append(s.source_cell)
    return cells + [2.0 * s / 3.0 for s in config.eigen_scales] + list(config.column_cells)


def locality_cell(config: FeatureConfig) -> float | None:
    """The voxel edge of :func:`~stacklsh.features.locality_order` (m): the first spin image's
    grid; None without a spin image."""
    return config.spins[0].radius / SPIN_CELLS_PER_RADIUS if config.spins else None


_ROOT2 = float(np.sqrt(2.0))


def feature_reach(config: FeatureConfig) -> float:
    """The largest x-y distance (m) from a point to any point whose coordinates can change its
    features under ``config``.

    - a spin image of the cloud itself: its support radius r (neighbours within r; their
      count sets the thinning, which keeps neighbours within r only);
    - a spin image of a cloud downsampled to voxels of edge c: r from the query (a point, or
      the centroid of its own voxel, which lies within the voxel's x-y diagonal c sqrt 2 of
      it) to the centroids it reads, each a voxel's whose points lie within c sqrt 2 of it
      (a voxel cut short would move its centroid): r + 2 c sqrt 2 per voxel, r + c sqrt 2
      from a point;
    - a 3 x 3 x 3 block of voxels of edge c (eigen scales, c = 2 s / 3) or of x-y columns
      (column cells): the block ends within 2 c of the point along x and along y, so within
      2 c sqrt 2.
    """
    reach = 0.0
    for s in config.spins:
        if s.source_cell <= 0:
            reach = max(reach, s.radius)
        else:
            reach = max(reach, s.radius + (2.0 if s.per_voxel else 1.0) * _ROOT2 * s.source_cell)
    for cell in [2.0 * s / 3.0 for s in config.eigen_scales] + list(config.column_cells):
        reach = max(reach, block_reach(cell))
    return reach


def block_reach(cell: float) -> float:
    """The x-y reach (m) of a 3 x 3 x 3 block of voxels of edge ``cell`` around a point's own
    (:func:`feature_reach`): the block ends within 2 ``cell`` along x and along y."""
    return 2.0 * _ROOT2 * cell
