"""The point spacing of training clouds, from which a model's scales follow
(:func:`~stacklsh.featureset.scale_for_spacing`).

A cloud's point spacing is ``sqrt(pi / k) d_k``, ``d_k`` the median, over an even sample of
its points, of the distance from a point to its k-th nearest neighbour (k =
:data:`SPACING_NEIGHBOURS`): on a surface of ``rho`` points a square metre, k neighbours lie
within ``sqrt(k / (pi rho))``, so the spacing is ``1 / sqrt(rho)``, the side of the square a
point has to itself (a square grid of step s gives s, within 1%). The k-th neighbour, not
the first: a scan line's points lie close along the line and far across it (a spinning
scanner's rings, a push-broom's lines), and the first neighbour measures the line alone,
where 16 span the lines around. The median: a spinning scanner's density falls with range,
and the spacing is that of the typical point, not moved by the sparse far field nor by
duplicated points. Measured on every point of a cloud, never on a subsample (which would
make the cloud look sparser): the sample only picks the points whose neighbours are found.

Several clouds are measured as one (:class:`SpacingSample`): a cloud weighs as many points
as it has. A cloud too large to hold is measured on the points of an even share of its x-y
columns (:func:`column_share`), kept whole as the file is read chunk by chunk: a chunk of a
file is not a whole area (a flight line without the lines that overlap it, points in any
order), and would look sparser than the cloud.
"""

from __future__ import annotations

import numpy as np

from stacklsh.sampling import point_keys

#: The neighbour whose distance measures the spacing (the k of ``d_k``).
SPACING_NEIGHBOURS = 16

#: Points of a cloud whose k-th neighbour is found.
SPACING_SAMPLE = 20_000

#: Points of the columns a cloud too large to hold is measured on (:func:`column_share`).
SPACING_POINTS = 500_000

#: Points an x-y column holds about, in a cloud measured on columns: wide enough that few of
#: its points lie near its sides (16 neighbours reach about 2.3 spacings; a column of 20,000
#: points is some 140 spacings wide).
COLUMN_POINTS = 20_000

_SPACING_SALT, _COLUMN_SALT = 0x3C5A, 0xA53C  # apart from the encoding sample's and the thinning's draws


def neighbour_distances(points: np.ndarray, queries: np.ndarray, k: int = SPACING_NEIGHBOURS) -> np.ndarray:
    """The distance from each point ``points[queries]`` to its ``k``-th nearest other point
    of ``points`` (float64); the farthest point for a cloud of k points or fewer.

    >>> grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    >>> neighbour_distances(grid, np.array([55]), k=4).tolist()
    [1.0]
    """
    from scipy.spatial import cKDTree  # training only: labelling never measures

    points = np.ascontiguousarray(points, dtype=np.float64)
    k = min(k, len(points) - 1)
    if k < 1 or len(queries) == 0:
        return np.empty(0)
    # the same neighbours as a balanced tree finds, in half its build time; queried on every core
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    distances, _ = tree.query(points[queries], k=k + 1, workers=-1)  # the point itself first
    return distances[:, k]


def column_share(points: np.ndarray, side: float, share: float, seed: int = 0) -> np.ndarray:
    """Which of ``points`` lie in an even ``share`` of the x-y columns of edge ``side`` (m),
    drawn by a seeded hash of each column's place: the same columns for every chunk of a
    cloud (a bool mask).

    >>> xy = np.c_[np.arange(0.0, 1000.0), np.zeros(1000), np.zeros(1000)]
    >>> kept = column_share(xy, 10.0, 0.3)
    >>> bool(0.1 < kept.mean() < 0.5), bool((kept.reshape(100, 10) == kept.reshape(100, 10)[:, :1]).all())
    (True, True)
    """
    if share >= 1:
        return np.ones(len(points), dtype=bool)
    cells = (np.floor(np.asarray(points, np.float64)[:, :2] / side).astype(np.int64) + (1 << 31)).astype(np.uint64)
    keys = point_keys(0, (cells[:, 0] << np.uint64(32)) | cells[:, 1], _COLUMN_SALT, seed)
    return keys < np.uint64(share * 2.0**64)


def column_side(point_count: int, mins, maxs) -> float:
    """The side (m) of the x-y columns in which a cloud of ``point_count`` points within the
    bounds ``mins`` .. ``maxs`` (x, y, ...) holds about :data:`COLUMN_POINTS` points a column,
    were it spread evenly over its bounds (a column of a cloud that is not holds more), at
    least 1 m."""
    area = max(float(maxs[0]) - float(mins[0]), 1.0) * max(float(maxs[1]) - float(mins[1]), 1.0)
    return max(float(np.sqrt(COLUMN_POINTS * area / max(point_count, 1))), 1.0)


class SpacingSample:
    """The k-th neighbour distances of an even sample of the points of each cloud measured
    (``size`` at most a cloud, drawn by a seeded hash), each weighing its cloud's points over
    its sample's: what :meth:`spacing` measures.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> plane = np.c_[rng.uniform(0, 10, (10_000, 2)), np.zeros(10_000)]  # 100 points a m2
    >>> sample = SpacingSample()
    >>> sample.add(plane)
    >>> round(sample.spacing(), 2)
    0.1
    """

    def __init__(self, size: int = SPACING_SAMPLE, seed: int = 0):
        self.size, self.seed = size, seed
        self.distances, self.weights = [], []
        self.points = 0

    def add(self, points, represents: int | None = None) -> None:
        """Measure a cloud's ``points``: every point of it, or every point of the columns of
        it that :func:`column_share` kept, the cloud holding ``represents`` points."""
        points = np.asarray(points, dtype=np.float64)
        keys = point_keys(len(self.distances), np.arange(len(points)), _SPACING_SALT, self.seed)
        queries = np.arange(len(points)) if len(points) <= self.size else np.sort(np.argpartition(keys, self.size - 1)[: self.size])
        distances = neighbour_distances(points, queries)
        if len(distances) == 0:  # a cloud of one point has no neighbour
            return
        count = len(points) if represents is None else int(represents)
        self.distances.append(distances)
        self.weights.append(np.full(len(distances), count / len(distances)))
        self.points += count

    def spacing(self) -> float:
        """The point spacing (m) of the clouds added: ``sqrt(pi / k)`` times the median k-th
        neighbour distance, each point's weighed by its cloud. ValueError before a cloud of
        two points or more, or when the median is 0 (over half the points duplicated)."""
        if not self.distances:
            raise ValueError("no point spacing: no cloud of two points or more was measured")
        distances, weights = np.concatenate(self.distances), np.concatenate(self.weights)
        order = np.argsort(distances, kind="stable")
        cumulative = np.cumsum(weights[order])
        median = distances[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])]
        spacing = float(np.sqrt(np.pi / SPACING_NEIGHBOURS) * median)
        if not spacing > 0:
            raise ValueError("no point spacing: over half the points measured lie on another point")
        return spacing
