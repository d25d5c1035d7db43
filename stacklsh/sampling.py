"""The rows a batch fit keeps of its clouds, drawn by a seeded hash of each point's cloud and
index (:func:`point_keys`), so that a draw is even, the same on every run, and the same
whether the clouds come one by one or all at once:

- :class:`LabelledRows`: the labelled points learned from; over a cap, the classes with the
  most points are thinned, each class keeping min(its count, q) points, q as large as the cap
  allows (:func:`water_level`), so every class is kept.
- :class:`EncodingSample`: an even sample of the points of several clouds, from which the
  feature scaling and hyperplanes of the fit come.
"""

from __future__ import annotations

import numpy as np

from stacklsh.classes import UNLABELLED
from stacklsh.jit import njit

#: points of several clouds from which :meth:`StackedLSH.fit_clouds
#: <stacklsh.stacked.StackedLSH.fit_clouds>` fixes its encoding
ENCODING_POINTS = 100_000

# salts of the point hashes: the encoding sample and the thinning of labelled points draw apart
SAMPLE_SALT, THIN_SALT = 0x5A3C, 0xC3A5


def point_keys(cloud: int, index, salt: int, seed: int) -> np.ndarray:
    """A seeded hash (splitmix64, a bijection) of each point's cloud and index: distinct keys,
    spread evenly, the same on every run; the smallest keys are an even sample.

    Examples
    --------
    >>> keys = point_keys(0, np.arange(1000), salt=1, seed=0)
    >>> len(np.unique(keys)), bool((keys == point_keys(0, np.arange(1000), salt=1, seed=0)).all())
    (1000, True)
    """
    h = (np.uint64(cloud) << np.uint64(40)) ^ np.asarray(index, np.uint64)
    return splitmix64(h ^ np.uint64((seed * GOLDEN_GAMMA + salt) % (1 << 64)))


#: splitmix64's increment, 2**64 over the golden ratio
GOLDEN_GAMMA = 0x9E3779B97F4A7C15


@njit(cache=True)
def splitmix64(h):
    """splitmix64's output for state ``h`` (Steele, Lea and Flood, OOPSLA 2014): the state moved
    by :data:`GOLDEN_GAMMA`, then mixed; a bijection of the uint64s. ``h`` a uint64 or an array
    of them (the arithmetic wraps around mod 2**64). Every seeded draw of a batch fit goes
    through it (:func:`point_keys`, the thinning of :mod:`stacklsh.batchsvm`).

    >>> hex(splitmix64(np.uint64(0)))  # the generator's first output from seed 0
    '0xe220a8397b1dcdaf'
    """
    h = h + np.uint64(GOLDEN_GAMMA)
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def water_level(counts, cap: int) -> int:
    """The largest q >= 1 with sum(min(counts, q)) <= cap: each class keeps min(count, q).

    Examples
    --------
    >>> water_level([10, 500, 2000], 1000)  # the rare class whole, the others 495 each
    495
    >>> water_level([10, 20], 1000)  # under the cap: everything
    20
    """
    counts = np.asarray(counts, np.int64)
    lo, hi = 1, max(int(counts.max()), 1)
    if np.minimum(counts, hi).sum() <= cap:
        return hi
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if np.minimum(counts, mid).sum() <= cap:
            lo = mid
        else:
            hi = mid - 1
    return lo


class LabelledRows:
    """The labelled points of every cloud that a batch fit learns from, with their raw
    features, labels and folds, in cloud then point order; over ``cap`` (None: no cap) the
    classes with the most points are thinned to the points of the smallest keys: thinning as
    clouds come keeps what thinning all of them at once would. ``seed`` seeds the keys.

    ``width`` is for the caller: the feature width of the clouds added so far.
    """

    def __init__(self, cap: int | None, seed: int):
        self.cap, self.seed = cap, seed
        self.parts: dict[int, list] = {}  # cloud -> [index, features, labels, folds, keys]
        self.sizes: dict[int, int] = {}
        self.seen = np.zeros(UNLABELLED + 1, np.int64)  # labelled points per class, kept or not
        self.width = None

    @property
    def total(self) -> int:
        """The points kept."""
        return sum(len(p[0]) for p in self.parts.values())

    @property
    def max_label(self) -> int:
        """The largest class seen, kept or not."""
        return int(np.flatnonzero(self.seen).max())

    def add(self, cloud: int, size: int, index, F, y, folds, seen=None) -> None:
        """Add the labelled points ``index`` (ascending) of cloud ``cloud`` (of ``size``
        points), their raw features ``F``, labels ``y`` and folds; thinned over the cap.
        ``seen``: the cloud's labelled points per class when ``index`` holds only its
        :func:`thinning_candidates` (by default, ``y``'s counts)."""
        self.sizes[cloud] = size
        keys = point_keys(cloud, index, THIN_SALT, self.seed) if self.cap is not None else None
        self.parts[cloud] = [index, F, y, folds, keys]
        self.seen += np.bincount(y, minlength=len(self.seen)) if seen is None else np.asarray(seen, np.int64)
        if self.cap is not None and self.total > self.cap:
            self._thin()

    def _thin(self):
        # q only falls as clouds come: the points a class keeps are always among those it kept
        q = water_level(self.seen, self.cap)
        y = np.concatenate([p[2] for p in self.parts.values()])
        keys = np.concatenate([p[4] for p in self.parts.values()])
        limit = np.full(len(self.seen), np.iinfo(np.uint64).max, np.uint64)
        for c in np.flatnonzero(np.bincount(y, minlength=len(self.seen)) > q):
            limit[c] = np.partition(keys[y == c], q - 1)[q - 1]
        for cloud in list(self.parts):
            part = self.parts[cloud]
            keep = part[4] <= limit[part[2]]
            if not keep.all():
                self.parts[cloud] = [a[keep] for a in part]
            if not keep.any():
                del self.parts[cloud]

    def chosen(self, cloud: int):
        """Indices (ascending) of the points of ``cloud`` learned from, or None."""
        part = self.parts.get(cloud)
        return None if part is None else part[0]

    def rows(self):
        """The raw features, labels and folds of every point kept, concatenated (and let go)."""
        parts = [self.parts[c] for c in sorted(self.parts)]
        if len(parts) == 1:
            _, F, y, folds, _ = parts[0]
            parts[0][1] = None
            return F, y, folds
        y = np.concatenate([p[2] for p in parts])
        folds = np.concatenate([p[3] for p in parts])
        F = np.empty((len(y), parts[0][1].shape[1]), parts[0][1].dtype)
        at = 0
        for p in parts:  # each cloud's rows let go once copied: the copy is the only one kept
            F[at:at + len(p[1])] = p[1]
            at += len(p[1])
            p[1] = None
        return F, y, folds


def thinning_candidates(cloud: int, index, y, cap: int | None, seed: int) -> np.ndarray:
    """The positions, among a cloud's labelled points ``index`` (labels ``y``), of those that
    :class:`LabelledRows` of ``cap`` may keep: of each class, the ``cap`` of smallest keys
    (every point without a cap). A class keeps at most ``cap`` points over all clouds, those of
    the smallest keys, so these are all it can keep of this cloud: a worker that sends only
    them sends what the fit needs."""
    y = np.asarray(y)
    if cap is None or len(y) <= cap:
        return np.arange(len(y))
    keys = point_keys(cloud, index, THIN_SALT, seed)
    keep = np.ones(len(y), bool)
    for c in np.flatnonzero(np.bincount(y) > cap):
        of_class = np.flatnonzero(y == c)
        limit = np.partition(keys[of_class], cap - 1)[cap - 1]
        keep[of_class[keys[of_class] > limit]] = False
    return np.flatnonzero(keep)


def thinning_limits(labelled, cap: int | None, seed: int) -> np.ndarray:
    """The key under which :class:`LabelledRows` of ``cap`` keeps a point of each class
    (uint64, one a label; the largest key where a class is not thinned), from the labelled
    points of every cloud, ``labelled``: ``(cloud, index, y)`` each. Computed from the labels
    alone, before any feature: a worker then sends only the rows the fit keeps."""
    limits = np.full(UNLABELLED + 1, np.iinfo(np.uint64).max, np.uint64)
    if cap is None:
        return limits
    labelled = list(labelled)
    seen = np.zeros(UNLABELLED + 1, np.int64)
    for _, _, y in labelled:
        seen += np.bincount(y, minlength=len(seen))
    if seen.sum() <= cap:
        return limits
    q = water_level(seen, cap)
    for c in np.flatnonzero(seen > q):
        keys = np.concatenate([point_keys(cloud, index[y == c], THIN_SALT, seed) for cloud, index, y in labelled])
        limits[c] = np.partition(keys, q - 1)[q - 1]
    return limits


def sample_limit(sizes, size: int, seed: int):
    """The largest key of the points :class:`EncodingSample` of ``size`` draws from clouds
    whose points are all its candidates, ``sizes``: ``(cloud, points)`` each (None: it draws
    every point). Computed from the sizes alone."""
    keys = np.concatenate([point_keys(cloud, np.arange(n), SAMPLE_SALT, seed) for cloud, n in sizes] or [np.empty(0, np.uint64)])
    return None if len(keys) <= size else np.partition(keys, size - 1)[size - 1]


def sample_candidates(cloud: int, index, size: int, seed: int) -> np.ndarray:
    """The positions, among the points ``index`` of a cloud, of the ``size`` that
    :class:`EncodingSample` may draw from it (those of the smallest keys), ascending."""
    index = np.asarray(index)
    if len(index) <= size:
        return np.arange(len(index))
    keys = point_keys(cloud, index, SAMPLE_SALT, seed)
    return np.sort(np.argpartition(keys, size - 1)[:size])


class EncodingSample:
    """An even sample of the points of several clouds (the ``size`` smallest keys over all,
    seeded by ``seed``), their raw features: what the encoding of a fit on several clouds
    comes from. The clouds' candidates are gathered and cut to ``size`` only when they hold
    twice as many: one cut per few clouds, not a copy of the whole sample per cloud."""

    def __init__(self, size: int, seed: int):
        self.size, self.seed = size, seed
        self.parts: list[tuple[np.ndarray, np.ndarray]] = []  # (keys, float32 features) of each cloud's candidates
        self.count = 0
        self.below = None  # once ``size`` keys are held, a point enters only under the size-th smallest

    def add(self, cloud: int, F, index=None) -> None:
        """Draw from the raw features ``F`` of every point of cloud ``cloud`` (or of its
        points ``index``, when ``F`` holds their rows alone)."""
        keys = point_keys(cloud, np.arange(len(F)) if index is None else np.asarray(index), SAMPLE_SALT, self.seed)
        given = F
        if self.below is not None:
            entering = np.flatnonzero(keys < self.below)
            if len(entering) < len(keys):
                keys, F = keys[entering], F[entering]
        keys, F = self._smallest(keys, F)
        # the rows held are a copy (the cloud's features are let go), made once
        self.parts.append((keys, np.array(F, dtype=np.float32) if F is given else np.asarray(F, np.float32)))
        self.count += len(keys)
        if self.count >= self.size:
            held = np.concatenate([k for k, _ in self.parts])
            self.below = np.partition(held, self.size - 1)[self.size - 1]
            if self.count >= 2 * self.size:
                self._cut()

    def _cut(self) -> None:
        """The candidates cut to the ``size`` of the smallest keys, in their order."""
        keys, F = self._smallest(np.concatenate([k for k, _ in self.parts]), np.concatenate([f for _, f in self.parts]))
        self.parts, self.count = [(keys, F)], len(keys)

    def _smallest(self, keys, F):
        """The ``size`` rows of the smallest keys, in their order, and their keys."""
        if len(keys) <= self.size:
            return keys, F
        pick = np.sort(np.argpartition(keys, self.size - 1)[: self.size])
        return keys[pick], F[pick]

    def rows(self):
        """The raw features of the points drawn."""
        if not self.parts:
            return None
        self._cut()
        return self.parts[0][1]
