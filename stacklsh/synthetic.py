"""Synthetic street scenes, so that demos and tests run without the Oakland data.

A scene is a straight street along x seen from a mobile LiDAR driving along
y = 0 at 2 m height: a cambered, gently sloped road with kerbs and raised
sidewalks (ground), building facades with recessed windows on both sides
(facade), utility poles every 10-15 m (pole), wires strung as catenaries between
the pole tops (wire), and street trees whose crowns are vegetation and whose
trunks are labelled pole, as in Oakland. Point density falls with the distance
from the sensor path, and every point gets about 1.5 cm of Gaussian noise.

Labels are indices into :data:`~stacklsh.classes.OAKLAND_CLASSES`.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from stacklsh.classes import OAKLAND_CLASSES

__all__ = ["CLASS_FRACTIONS", "street_scene", "street_scenes"]

_VEG, _WIRE, _POLE, _GROUND, _FACADE = range(len(OAKLAND_CLASSES))

#: Share of the points per class (Oakland-like: ground majority, rare wires and poles).
CLASS_FRACTIONS = np.array([0.14, 0.015, 0.025, 0.64, 0.18])

_SENSOR_Z = 2.0  # sensor height above the road, m
_NOISE = 0.015  # range noise, m


def _class_counts(n: int) -> np.ndarray:
    """Split ``n`` points over the classes by :data:`CLASS_FRACTIONS`, summing exactly to n."""
    exact = CLASS_FRACTIONS * n
    counts = np.floor(exact).astype(np.int64)
    # Largest remainders get the leftover points, so the total is exact.
    counts[np.argsort(-(exact - counts), kind="stable")[: n - counts.sum()]] += 1
    if n >= len(counts):  # every class present: lend one point from ground to any empty class
        empty = counts == 0
        counts[empty] = 1
        counts[_GROUND] -= int(empty.sum())
    return counts


def _sample_pdf(rng: np.random.Generator, n: int, lo: float, hi: float, pdf) -> np.ndarray:
    """Draw ``n`` values in [lo, hi] from an unnormalised density, by inverse CDF on a grid."""
    grid = np.linspace(lo, hi, 513)
    w = pdf(grid)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(grid))])
    return np.interp(rng.random(n) * cdf[-1], cdf, grid)


def _range_pdf(d0: float):
    """Density falling off like 1/(1 + (r/d0)^2): LiDAR returns thin out with range."""
    return lambda r: 1.0 / (1.0 + (np.asarray(r) / d0) ** 2)


def _split(rng: np.random.Generator, n: int, weights) -> np.ndarray:
    """Divide ``n`` points among objects in proportion to ``weights`` (random rounding)."""
    weights = np.asarray(weights, dtype=np.float64)
    if n == 0 or len(weights) == 0:
        return np.zeros(len(weights), dtype=np.int64)
    return rng.multinomial(n, weights / weights.sum())


def _layout(rng: np.random.Generator, length: float) -> dict:
    """Random street geometry: widths, slope, pole and tree positions, buildings."""
    road = rng.uniform(4.0, 6.0)  # road half-width
    side = rng.uniform(2.5, 4.0)  # sidewalk width
    lay = {
        "road": road,
        "side": side,
        "kerb": rng.uniform(0.10, 0.16),
        "slope": rng.uniform(-0.03, 0.03),
        "camber": rng.uniform(0.01, 0.025),
        "facade_y": road + side + rng.uniform(0.0, 0.5, size=2),  # one per side (-y, +y)
        "pole_side": rng.choice([-1.0, 1.0]),
    }
    # Poles every 10-15 m; at least two so that wires have a span.
    spacing = rng.uniform(10.0, 15.0)
    first = rng.uniform(0.1, 0.4) * spacing
    pole_x = np.arange(first, length, spacing)
    if len(pole_x) < 2:
        pole_x = np.array([0.2, 0.8]) * length
    lay["pole_x"] = pole_x
    lay["pole_spacing"] = float(pole_x[1] - pole_x[0])
    lay["pole_h"] = rng.uniform(6.0, 9.0)
    lay["pole_r"] = rng.uniform(0.12, 0.2, size=len(pole_x))
    # Trees on the other sidewalk, every 7-12 m.
    tree_x = np.arange(rng.uniform(1.0, 5.0), length, rng.uniform(7.0, 12.0))
    if len(tree_x) == 0:  # a very short street still gets one tree
        tree_x = np.array([0.5 * length])
    lay["tree_x"] = tree_x
    lay["trunk_h"] = rng.uniform(2.0, 3.5, size=len(tree_x))
    lay["trunk_r"] = rng.uniform(0.1, 0.2, size=len(tree_x))
    lay["crown_r"] = rng.uniform(1.2, 2.2, size=len(tree_x))
    lay["crown_h"] = rng.uniform(1.2, 2.0, size=len(tree_x))
    # Buildings: segments of 8-20 m along each side, own height and setback.
    for s in (0, 1):
        edges = np.concatenate([[0.0], np.cumsum(rng.uniform(8.0, 20.0, size=int(length // 8) + 2))])
        edges = edges[edges < length]
        lay[f"bld{s}"] = np.column_stack([
            edges,
            np.append(edges[1:], length),
            rng.uniform(7.0, 15.0, size=len(edges)),  # height
            rng.uniform(-0.3, 0.3, size=len(edges)),  # setback
        ])
    lay["win"] = (rng.uniform(2.5, 3.5), rng.uniform(1.0, 1.5), rng.uniform(1.2, 1.8), rng.uniform(0.15, 0.3))
    return lay


def _ground_z(lay: dict, x, y) -> np.ndarray:
    """Road surface height: slope along x, camber across y, raised sidewalk beyond the kerb."""
    z = lay["slope"] * x - lay["camber"] * np.minimum(np.abs(y), lay["road"])
    return z + np.where(np.abs(y) > lay["road"], lay["kerb"], 0.0)


def _ground(rng, n, lay, length):
    """Road, sidewalks and kerb faces, denser near the sensor path."""
    n_kerb = n // 30  # the vertical kerb faces
    n_flat = n - n_kerb
    y_far = lay["facade_y"]
    # Sample |y| with range fall-off, then a side; each side ends at its facade.
    side = np.where(rng.random(n_flat) < 0.5, -1.0, 1.0)
    limit = np.where(side < 0, y_far[0], y_far[1])
    ay = _sample_pdf(rng, n_flat, 0.0, float(y_far.max()), _range_pdf(6.0))
    ay = np.where(ay > limit, rng.uniform(0.0, limit), ay)  # fold the overshoot back inside
    x = rng.uniform(0.0, length, n_flat)
    y = side * ay
    z = _ground_z(lay, x, y) + rng.normal(0.0, 0.01, n_flat)  # asphalt roughness
    kx = rng.uniform(0.0, length, n_kerb)
    ky = np.where(rng.random(n_kerb) < 0.5, -1.0, 1.0) * lay["road"]
    kz = _ground_z(lay, kx, ky * 0.999) + rng.uniform(0.0, lay["kerb"], n_kerb)
    return np.column_stack([np.concatenate([x, kx]), np.concatenate([y, ky]), np.concatenate([z, kz])])


def _facades(rng, n, lay, length):
    """Building fronts on both sides, with recessed windows; density falls with height."""
    parts = []
    weights = 1.0 / lay["facade_y"] ** 2  # the nearer facade gets more returns
    period, sill, win_w, depth = lay["win"]
    win_h = 1.5
    for s, k in enumerate(_split(rng, n, weights)):
        bld = lay[f"bld{s}"]
        # Per building: points in proportion to length times (range-weighted) height.
        seg = _split(rng, k, (bld[:, 1] - bld[:, 0]) * np.sqrt(bld[:, 2]))
        sign = -1.0 if s == 0 else 1.0
        for (x0, x1, h, setback), m in zip(bld, seg):
            y0 = lay["facade_y"][s] + setback
            x = rng.uniform(x0, x1, m)
            zb = _ground_z(lay, x, sign * (y0 - 0.01))
            up = _sample_pdf(rng, m, 0.0, h, lambda z, y0=y0: 1.0 / (y0**2 + (z - _SENSOR_Z) ** 2))
            # Windows on a regular grid, from the first floor up; their glass sits `depth` deeper.
            floor = np.floor((up - sill) / 3.2)
            in_win = (
                (floor >= 0)
                & ((up - sill) - floor * 3.2 < win_h)
                & (np.mod(x - x0, period) > (period - win_w) / 2)
                & (np.mod(x - x0, period) < (period + win_w) / 2)
                & (up < h - 1.0)
            )
            y = sign * (y0 + np.where(in_win, depth, 0.0))
            parts.append(np.column_stack([x, y, zb + up]))
    return np.concatenate(parts) if parts else np.empty((0, 3))


def _cylinders(rng, counts, xs, ys, zs, heights, radii):
    """Points on the sensor-facing half of vertical cylinders."""
    parts = []
    for m, x0, y0, z0, h, r in zip(counts, xs, ys, zs, heights, radii):
        facing = np.arctan2(-y0, 0.0)  # towards the street centre line
        ang = facing + rng.uniform(-0.45 * np.pi, 0.45 * np.pi, m)
        dist = abs(y0)
        z = _sample_pdf(rng, m, 0.0, h, lambda z, d=dist: 1.0 / (d**2 + (z - _SENSOR_Z) ** 2))
        parts.append(np.column_stack([x0 + r * np.cos(ang), y0 + r * np.sin(ang), z0 + z]))
    return np.concatenate(parts) if parts else np.empty((0, 3))


def _pole_geometry(lay):
    py = lay["pole_side"] * (lay["road"] + 0.5)
    xs = lay["pole_x"]
    return xs, np.full(len(xs), py), _ground_z(lay, xs, np.full(len(xs), py))


def _tree_geometry(lay):
    ty = -lay["pole_side"] * (lay["road"] + 0.35 * lay["side"])
    xs = lay["tree_x"]
    return xs, np.full(len(xs), ty), _ground_z(lay, xs, np.full(len(xs), ty))


def _poles_and_trunks(rng, n, lay):
    px, py, pz = _pole_geometry(lay)
    tx, ty, tz = _tree_geometry(lay)
    heights = np.concatenate([np.full(len(px), lay["pole_h"]), lay["trunk_h"]])
    radii = np.concatenate([lay["pole_r"], lay["trunk_r"]])
    counts = _split(rng, n, heights * radii)
    return _cylinders(rng, counts, np.concatenate([px, tx]), np.concatenate([py, ty]),
                      np.concatenate([pz, tz]), heights, radii)


def _wires(rng, n, lay, length):
    """Catenaries between consecutive pole tops, extended to the scene edges."""
    px, py, pz = _pole_geometry(lay)
    top = pz + lay["pole_h"]
    gap = lay["pole_spacing"]
    # Virtual poles beyond both ends: the wires run on out of the scene.
    ax = np.concatenate([[px[0] - gap], px, [px[-1] + gap]])
    az = np.concatenate([[top[0] - lay["slope"] * gap], top, [top[-1] + lay["slope"] * gap]])
    # Several parallel wires hang from a crossarm: lateral offset and drop below the top.
    offsets = np.array([[-0.6, 0.25], [0.6, 0.25], [-0.3, 0.6], [0.3, 0.6]])[: 2 + int(rng.integers(0, 3))]
    spans = [(i, w) for i in range(len(ax) - 1) for w in range(len(offsets))]
    lengths = [max(0.0, min(ax[i + 1], length) - max(ax[i], 0.0)) for i, _ in spans]
    counts = _split(rng, n, lengths)
    sag = rng.uniform(0.2, 0.6)
    parts = []
    for (i, w), m in zip(spans, counts):
        x0, x1 = ax[i], ax[i + 1]
        x = rng.uniform(max(x0, 0.0), min(x1, length), m)
        half = 0.5 * (x1 - x0)
        # Catenary parameter from the parabola approximation of a*(cosh(half/a)-1) = sag;
        # close enough for sags far below the span.
        a = half**2 / (2.0 * sag)
        u = x - 0.5 * (x0 + x1)
        chord = az[i] + (az[i + 1] - az[i]) * (x - x0) / (x1 - x0)
        z = chord - offsets[w, 1] - (a * (np.cosh(half / a) - np.cosh(u / a)))
        parts.append(np.column_stack([x, py[0] + lay["pole_side"] * offsets[w, 0] * np.ones(m), z]))
    return np.concatenate(parts) if parts else np.empty((0, 3))


def _crowns(rng, n, lay):
    """Foliage: clumpy scatter in ellipsoids on top of the trunks."""
    tx, ty, tz = _tree_geometry(lay)
    rad, hgt, base = lay["crown_r"], lay["crown_h"], lay["trunk_h"]
    counts = _split(rng, n, rad**2 * hgt)
    parts = []
    for m, x0, y0, z0, r, h, b in zip(counts, tx, ty, tz, rad, hgt, base):
        # Clumps (leaf clusters) inside the crown, points scattered around each clump.
        n_clumps = 12
        d = rng.normal(size=(n_clumps, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        centres = d * rng.uniform(0.3, 0.9, (n_clumps, 1)) ** (1 / 3) * [r, r, h]
        which = rng.integers(0, n_clumps, m)
        pts = centres[which] + rng.normal(0.0, 0.25 * min(r, h), (m, 3))
        # Returns come mostly from the sensor-facing side of the crown.
        towards = -np.sign(y0) * r * 0.25
        pts[:, 1] += towards
        pts += [x0, y0, z0 + b + h]
        # Branches stop at the wall: mirror what would poke through the facade.
        wall = lay["facade_y"][0 if y0 < 0 else 1] - 0.15
        ay = np.abs(pts[:, 1])
        pts[:, 1] = np.sign(y0) * np.where(ay > wall, 2 * wall - ay, ay)
        parts.append(pts)
    return np.concatenate(parts) if parts else np.empty((0, 3))


def street_scene(
    n_points: int = 60_000, seed: int = 0, *, length: float = 40.0
) -> tuple[np.ndarray, np.ndarray]:
    """Generate one labelled synthetic street scene.

    Parameters
    ----------
    n_points : int
        Exact number of points returned (at least 5 so that every class appears).
    seed : int
        Seed for ``np.random.default_rng``; the scene is a pure function of
        ``(n_points, seed, length)``.
    length : float
        Street length along x, metres (at least 5).

    Returns
    -------
    points : numpy.ndarray
        float32, shape (n_points, 3), metres; x along the street, z up, the sensor
        path at y = 0. Shuffled, so any prefix is a fair subsample.
    labels : numpy.ndarray
        uint8, shape (n_points,), indices into ``OAKLAND_CLASSES``.

    Examples
    --------
    >>> points, labels = street_scene(2_000, seed=1)
    >>> points.shape, points.dtype.name, labels.dtype.name
    ((2000, 3), 'float32', 'uint8')
    >>> sorted(set(labels.tolist())) == list(range(len(OAKLAND_CLASSES)))
    True
    """
    n_points = int(n_points)
    if n_points < len(OAKLAND_CLASSES):
        raise ValueError(f"n_points must be at least {len(OAKLAND_CLASSES)}, got {n_points}")
    if not length >= 5.0:
        raise ValueError(f"length must be at least 5 m, got {length}")
    rng = np.random.default_rng(seed)
    lay = _layout(rng, float(length))
    counts = _class_counts(n_points)
    parts = [
        _crowns(rng, counts[_VEG], lay),
        _wires(rng, counts[_WIRE], lay, length),
        _poles_and_trunks(rng, counts[_POLE], lay),
        _ground(rng, counts[_GROUND], lay, length),
        _facades(rng, counts[_FACADE], lay, length),
    ]
    points = np.concatenate(parts)
    points += rng.normal(0.0, _NOISE, points.shape)
    labels = np.repeat(np.arange(len(parts), dtype=np.uint8), [len(p) for p in parts])
    order = rng.permutation(n_points)
    return points[order].astype(np.float32), labels[order]


def street_scenes(count: int | None = None, n_points: int = 60_000, seed: int = 0, *,
                  length: float = 40.0) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield different synthetic scenes, e.g. for streaming demos.

    Parameters
    ----------
    count : int or None
        Number of scenes; None streams forever.
    n_points : int
        Points per scene.
    seed : int
        Seed of the whole stream; scene ``i`` uses a seed derived from it with
        ``np.random.SeedSequence``, so layouts differ and the stream is reproducible.
    length : float
        Street length of each scene, metres.

    Yields
    ------
    points, labels
        As returned by :func:`street_scene`.

    Examples
    --------
    >>> [len(p) for p, _ in street_scenes(2, n_points=500, seed=3)]
    [500, 500]
    """
    seq = np.random.SeedSequence(seed)
    i = 0
    while count is None or i < count:
        (child,) = seq.spawn(1)
        yield street_scene(n_points, int(child.generate_state(1)[0]), length=length)
        i += 1
