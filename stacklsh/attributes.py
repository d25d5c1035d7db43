"""Per-point attributes as features: intensity, returns, colour and NIR, normalised so that they
carry from one survey to the next (:func:`attribute_columns`).

A reader puts what a file carries in :attr:`PointCloud.fields <stacklsh.io.PointCloud.fields>`
under the names of :data:`ATTRIBUTES` (``"intensity"``: LAS intensity, PLY/PCD intensity, KITTI
remission; ``"return_number"``, ``"number_of_returns"``; ``"red"``, ``"green"``, ``"blue"``;
``"nir"``). A model names the attributes it learns from (its ``attributes`` parameter) and
appends their columns to each point's features. Nothing here depends on a sensor's units:

- ``intensity``: the point's rank among the cloud's intensities (0..1), since sensors' units and
  gains differ (16-bit LAS, a 0..1 remission, an 8-bit PCD) and any increasing rescaling of them
  leaves a rank as it was. The ranks are taken against an even sample of the whole cloud
  (:func:`rank_references`), so a tile of a file labelled with the file's references gets the
  columns the whole file gives it.
- ``returns``: whether the pulse had several returns, whether this one is its first, its last,
  and its place among them (return_number / number_of_returns): ratios and flags, whatever the
  sensor's count of returns.
- ``colour``: chromaticity, each channel over their sum, so neither 8- against 16-bit channels
  nor the brightness of the light changes it.
- ``nir``: NDVI, (nir - red) / (nir + red), the vegetation index (both channels in one unit).

Beside a point's own columns, a model's ``attribute_scales`` add their means over the cube of
each half-width around it (:func:`neighbourhood_means`): what the point's neighbourhood
returns, as the eigen features say how it is shaped. A canopy's single returns sit among
pulses of several, a car's remission among the road's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from stacklsh.grid import GridCache

#: Each attribute a model can learn from, and the fields of ``PointCloud.fields`` it reads.
ATTRIBUTES = {
    "intensity": ("intensity",),
    "returns": ("return_number", "number_of_returns"),
    "colour": ("red", "green", "blue"),
    "nir": ("nir", "red"),
}

#: The column names each attribute appends to a point's features.
ATTRIBUTE_COLUMNS = {
    "intensity": ("intensity_rank",),
    "returns": ("several_returns", "first_return", "last_return", "return_position"),
    "colour": ("red_share", "green_share", "blue_share"),
    "nir": ("ndvi",),
}

#: The fields whose columns are ranks within the cloud, against :func:`rank_references`.
RANKED_FIELDS = ("intensity",)

#: Values of a ranked field sampled from a cloud (evenly, by index) to rank its points against.
RANK_SAMPLE = 65_536

#: The half-widths (m, at scale 1) of the cubes over which a model's attribute columns are
#: averaged by default (:func:`neighbourhood_means`): three of the compact features' eigen
#: scales, whose grids the features build anyway.
ATTRIBUTE_SCALES = (0.5, 1.0, 2.0)

#: Least and greatest value of each attribute's columns, by construction.
_BOUNDS = {"intensity": (0.0, 1.0), "returns": (0.0, 1.0), "colour": (0.0, 1.0), "nir": (-1.0, 1.0)}


def check_attributes(attributes) -> tuple[str, ...]:
    """``attributes`` as a tuple of names of :data:`ATTRIBUTES`, in that order; TypeError or
    ValueError naming what is wrong."""
    if isinstance(attributes, str) or not isinstance(attributes, (tuple, list)):
        raise TypeError(f"attributes must be a tuple or list of names ({', '.join(ATTRIBUTES)}), got {attributes!r}")
    unknown = [a for a in attributes if a not in ATTRIBUTES]
    if unknown:
        raise ValueError(f"unknown attribute {unknown[0]!r}: expected some of {', '.join(ATTRIBUTES)}")
    if len(set(attributes)) != len(attributes):
        raise ValueError(f"attributes name one twice: {list(attributes)}")
    return tuple(a for a in ATTRIBUTES if a in attributes)


def parse_attributes(text: str) -> tuple[str, ...]:
    """The attributes of a comma-separated list (``"intensity,returns"``; ``"none"``: none).

    Examples
    --------
    >>> parse_attributes("returns, intensity"), parse_attributes("none")
    (('intensity', 'returns'), ())
    """
    names = [t.strip() for t in text.split(",") if t.strip()]
    return () if names == ["none"] else check_attributes(names)


def attribute_names(attributes: Sequence[str], scales: Sequence[float] = ()) -> list[str]:
    """The names of the columns ``attributes`` append, in order: the point's own, then their
    means over the cube of each half-width of ``scales`` (m, as the model uses them).

    Examples
    --------
    >>> attribute_names(("intensity",), (0.5, 2.0))
    ['intensity_rank', 'intensity_rank_mean_0.5m', 'intensity_rank_mean_2m']
    """
    own = [name for a in attributes for name in ATTRIBUTE_COLUMNS[a]]
    return own + [f"{name}_mean_{s:g}m" for s in scales for name in own]


def attribute_bounds(attributes: Sequence[str], scales: Sequence[float] = ()) -> tuple[list[float], list[float]]:
    """The least and greatest value of each column of ``attributes`` (and of their means over
    ``scales``, which keep their bounds), in order."""
    low = [_BOUNDS[a][0] for a in attributes for _ in ATTRIBUTE_COLUMNS[a]]
    high = [_BOUNDS[a][1] for a in attributes for _ in ATTRIBUTE_COLUMNS[a]]
    return low * (1 + len(scales)), high * (1 + len(scales))


def check_attribute_scales(scales) -> tuple[float, ...]:
    """``scales`` as a tuple of floats, each positive and finite; TypeError or ValueError."""
    if isinstance(scales, str) or not isinstance(scales, (tuple, list)):
        raise TypeError(f"attribute_scales must be a tuple or list of half-widths (m), got {scales!r}")
    values = []
    for s in scales:
        if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)):
            raise TypeError(f"attribute_scales holds {s!r}: each must be a number (m)")
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"attribute_scales holds {s!r}: each must be a positive length (m)")
        values.append(float(s))
    return tuple(values)


def attribute_cells(scales: Sequence[float]) -> list[float]:
    """The voxel edge (m) of each half-width of ``scales``: a cube of half-width s is the
    3 x 3 x 3 block of voxels of edge 2 s / 3 around the point's own, as an eigen scale's."""
    return [2.0 * float(s) / 3.0 for s in scales]


def neighbourhood_means(columns: np.ndarray, grids: GridCache, scales: Sequence[float]) -> np.ndarray:
    """Every point's attribute ``columns`` (float32 (n, k), in the order of ``grids``' points)
    followed by their means over the cube of each half-width of ``scales`` (m) around it
    (:func:`attribute_cells`: every point of a voxel shares its block's mean, its own values
    among them): float32 (n, k (1 + len(scales))), in :func:`attribute_names` order.

    Examples
    --------
    >>> from stacklsh.grid import GridCache
    >>> grids = GridCache.centred(np.array([[0.1, 0.1, 0.1], [0.2, 0.1, 0.1], [9.0, 9.0, 9.0]]), 1.0)
    >>> neighbourhood_means(np.array([[1.0], [0.0], [1.0]], np.float32), grids, (0.75,))[:, 1].tolist()
    [0.5, 0.5, 1.0]
    """
    # here: the command line parses attributes without the kernels
    from stacklsh.arrays import gather_rows
    from stacklsh.grid import block_sums

    if len(columns) != len(grids):
        raise ValueError(f"{len(columns)} rows of attribute columns for a cloud of {len(grids)} points")
    n, k = columns.shape
    out = np.empty((n, k * (1 + len(scales))), np.float32)
    out[:, :k] = columns
    # a column of ones beside the values: each block's count comes with its sums, in one pass
    values = np.ones((n, k + 1))
    values[:, :k] = columns
    for j, grid in enumerate(grids.grids(attribute_cells(scales)), start=1):
        sums = block_sums(grid, values, grids.neighbours(grid))  # a block holds its own voxel's points: no count is 0
        gather_rows(out[:, j * k : (j + 1) * k], (sums[:, :k] / sums[:, k:]).astype(np.float32), grid.point_voxel)
    return out


def fields_read(attributes: Sequence[str]) -> tuple[str, ...]:
    """The fields of ``PointCloud.fields`` that ``attributes`` read, each once."""
    return tuple(dict.fromkeys(f for a in attributes for f in ATTRIBUTES[a]))


def carried(fields: Mapping | None, n_points: int | None = None) -> tuple[str, ...]:
    """The attributes whose every field ``fields`` holds (with one value a point, given
    ``n_points``) and holds more than one value in: a field of one value for every point (the
    RGB of a LAS point format that has it, left at 0; the return counts of a sensor of one
    return a pulse) says nothing of any point.

    Examples
    --------
    >>> carried({"intensity": np.array([3, 9]), "red": np.array([0, 1]), "nir": np.array([2, 0]), "green": np.zeros(2)})
    ('intensity', 'nir')
    """
    fields = fields or {}

    def has(name):
        if name not in fields or (n_points is not None and np.shape(fields[name])[:1] != (n_points,)):
            return False
        values = np.asarray(fields[name])
        return values.size > 0 and values.min() != values.max()

    return tuple(a for a, needs in ATTRIBUTES.items() if all(has(f) for f in needs))


def widen_ranges(ranges: dict, fields: Mapping) -> None:
    """Each field's least and greatest value so far, (min, max) in ``ranges``, widened in
    place by a chunk's ``fields``: what :func:`carried` reads of a file read in chunks.

    >>> ranges = {}
    >>> widen_ranges(ranges, {"intensity": np.array([5, 9])}); widen_ranges(ranges, {"intensity": np.array([2])})
    >>> ranges["intensity"].tolist()
    [2, 9]
    """
    for name, values in fields.items():
        values = np.asarray(values)
        if values.size:
            low, high = values.min(), values.max()
            if name in ranges:
                low, high = min(ranges[name][0], low), max(ranges[name][1], high)
            ranges[name] = np.array([low, high])


def uniform_attributes(attributes: Sequence[str], fields: Mapping | None, n_points: int | None = None) -> tuple[str, ...]:
    """Those of ``attributes`` that ``fields`` do not carry (:func:`carried`). For a cloud
    that holds every field they read (:func:`missing_message` None), those of which a field
    holds one value for every point (a LAS whose producer left intensity at 0): a model that
    learned them labels such a cloud, but their columns say nothing of its points. ``fields``
    may be each field's (min, max) over a file read in chunks.

    >>> uniform_attributes(("intensity", "returns"), {"intensity": np.zeros(3), "return_number": np.array([1, 2, 1]), "number_of_returns": np.array([1, 2, 2])})
    ('intensity',)
    """
    kept = carried(fields, n_points)
    return tuple(a for a in attributes if a not in kept)


def uniform_note(name: str, uniform: Sequence[str]) -> str:
    """What a user is told of the file ``name`` whose :func:`uniform_attributes` are ``uniform``."""
    return (f"{name}: the fields of {', '.join(uniform)} hold one value for every point, so the model's columns for them, "
            "learned where they varied, say nothing of its points: its labels may be less accurate than the model's")


def missing_message(attributes: Sequence[str], fields: Mapping | None, n_points: int) -> str | None:
    """What a cloud of ``n_points`` points with ``fields`` lacks for a model of ``attributes``:
    a sentence naming the fields missing, or None when it has them all."""
    fields = fields or {}
    missing = [f for f in fields_read(attributes) if f not in fields]
    if missing:
        return (f"the model learned from the per-point attributes {', '.join(attributes)} and the cloud has no "
                f"{', '.join(missing)} (it carries {', '.join(sorted(fields)) or 'x y z only'}): give a file that "
                "carries them, or use a model trained without them (stacklsh train --attributes none)")
    wrong = [f for f in fields_read(attributes) if np.shape(fields[f])[:1] != (n_points,)]
    if wrong:
        return f"field {wrong[0]!r} must hold one value a point ({n_points}), got shape {np.shape(fields[wrong[0]])}"
    return None


def rank_step(n_points: int) -> int:
    """Every how many points a ranked field of a cloud of ``n_points`` is sampled."""
    return max(1, -(-int(n_points) // RANK_SAMPLE))


def rank_references(fields: Mapping, attributes: Sequence[str]) -> dict[str, np.ndarray]:
    """The values each ranked field of ``attributes`` is ranked against, from a whole cloud's
    ``fields``: every :func:`rank_step`-th value, sorted (float64). A file read in chunks
    gets the same sample by taking the values at file indices that are multiples of the step."""
    refs = {}
    for name in fields_read(attributes):
        if name in RANKED_FIELDS:
            values = np.asarray(fields[name]).reshape(-1)
            refs[name] = np.sort(values[:: rank_step(len(values))].astype(np.float64))
    return refs


def _rank(values: np.ndarray, reference: np.ndarray) -> np.ndarray:
    # the mid-rank: a value equal to many of the reference's sits in the middle of them
    v = values.astype(np.float64)
    below = np.searchsorted(reference, v, side="left")
    through = np.searchsorted(reference, v, side="right")
    return (below + through) / (2.0 * len(reference))


def _share(part: np.ndarray, whole: np.ndarray, empty: float) -> np.ndarray:
    out = np.full(part.shape, empty)
    np.divide(part, whole, out=out, where=whole > 0)
    return out


def attribute_columns(fields: Mapping | None, attributes: Sequence[str], n_points: int, reference: Mapping | None = None) -> np.ndarray:
    """The feature columns of ``attributes`` for a cloud of ``n_points`` points (float32, shape
    (n_points, len(attribute_names(attributes))), in :func:`attribute_names` order).

    Parameters
    ----------
    fields : mapping of str to array
        The cloud's per-point fields (``PointCloud.fields``).
    attributes : sequence of str
        Names of :data:`ATTRIBUTES`.
    n_points : int
    reference : mapping, optional
        The whole cloud's :func:`rank_references`, when ``fields`` are a tile's of it; by
        default those of ``fields``.

    Raises
    ------
    ValueError
        A field an attribute reads is missing (the message names it) or not one value a point.

    Examples
    --------
    >>> cols = attribute_columns({"intensity": np.array([10, 30, 20, 20])}, ("intensity",), 4)
    >>> cols[:, 0].tolist()
    [0.125, 0.875, 0.5, 0.5]
    >>> bool((attribute_columns({"intensity": np.array([20, 60, 40, 40])}, ("intensity",), 4) == cols).all())
    True
    """
    message = missing_message(attributes, fields, n_points)
    if message is not None:
        raise ValueError(message)
    if reference is None:
        reference = rank_references(fields, attributes)
    columns = []
    for a in attributes:
        if a == "intensity":
            columns.append(_rank(np.asarray(fields["intensity"]).reshape(-1), reference["intensity"]))
        elif a == "returns":
            count = np.maximum(np.asarray(fields["number_of_returns"]).reshape(-1).astype(np.float64), 1.0)
            number = np.clip(np.asarray(fields["return_number"]).reshape(-1).astype(np.float64), 1.0, count)
            columns += [count > 1, number == 1, number == count, number / count]
        elif a == "colour":
            rgb = [np.asarray(fields[c]).reshape(-1).astype(np.float64) for c in ("red", "green", "blue")]
            total = rgb[0] + rgb[1] + rgb[2]
            columns += [_share(c, total, 1.0 / 3.0) for c in rgb]
        else:  # nir
            nir, red = (np.asarray(fields[c]).reshape(-1).astype(np.float64) for c in ("nir", "red"))
            columns.append(_share(nir - red, nir + red, 0.0))
    if not columns:
        return np.zeros((n_points, 0), np.float32)
    return np.column_stack(columns).astype(np.float32)
