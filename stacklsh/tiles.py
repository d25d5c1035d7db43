"""X-y tiles with a halo: a cloud of any size labelled piece by piece, each point as in the whole.

A model's label of a point depends only on the points within :attr:`StackedLSHClassifier.reach
<stacklsh.model.StackedLSHClassifier.reach>` of it (in x and y; every height counts). A tile is
a square of a fixed lattice of cells; it is labelled together with its halo, every point
within ``halo`` of the square, and keeps the labels of its own points (its core). With a halo
of at least the model's reach, every point then gets the label the whole cloud would give it,
and memory holds one tile at a time, whatever the size of the cloud.

Tiles come from a quadtree over the occupied cells (:func:`plan_tiles`): squares of
``root_cells`` cells are split in four until each holds at most ``max_points`` points (or is a
single cell), so sparse country gets big tiles and a dense street small ones. The plan is a
pure function of the cells' point counts: the same cloud gives the same tiles, wherever it
lies in a file.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from stacklsh.attributes import fields_read, missing_message, rank_references

__all__ = [
    "LABEL_TILE_POINTS", "TILE_CELL", "TilePlan", "cell_counts", "cells_of", "keep_core", "merge_counts", "plan_points", "plan_tiles",
    "silent_progress", "tile_rows", "tiled_labels", "tiled_scores",
]

#: Edge (m) of the cells tiles are made of: the features' lattice unit, so tile borders fall
#: on voxel borders (labels do not need it; it keeps the plan of a cloud the same wherever
#: the cloud lies, by multiples of it).
TILE_CELL = 8.0

_BIAS = np.int64(1 << 30)  # cell indices are packed biased, 31 bits an axis: the keys stay positive


def cells_of(xy: np.ndarray, cell: float) -> np.ndarray:
    """The lattice cell (ix, iy) of every point, int64 (n, 2): ``floor(xy / cell)``."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] < 2:
        raise ValueError(f"points must have shape (n, 2) or (n, 3), got {xy.shape}")
    cells = np.floor(xy[:, :2] / cell)
    if cells.size and not np.abs(cells).max() < _BIAS:  # the keys pack 31 bits an axis: beyond, two cells would share one
        raise ValueError(f"cloud too large: a coordinate lies over {float(_BIAS) * cell:.3g} m from the origin, beyond the lattice of its tiles")
    return cells.astype(np.int64)


def _pack(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    return ((cx + _BIAS) << np.int64(32)) | (cy + _BIAS)


def _unpack(keys: np.ndarray) -> np.ndarray:
    return np.column_stack([(keys >> np.int64(32)) - _BIAS, (keys & np.int64(0xFFFFFFFF)) - _BIAS])


def cell_counts(xy: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """The occupied cells of ``xy`` and their point counts: ``(cells (m, 2) int64, counts (m,))``."""
    keys, counts = np.unique(_pack(*cells_of(xy, cell).T), return_counts=True)
    return _unpack(keys), counts.astype(np.int64)


def merge_counts(*parts: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Cell counts of several chunks added up, as :func:`cell_counts` of their union gives them."""
    if not parts:
        return np.empty((0, 2), np.int64), np.empty(0, np.int64)
    keys = np.concatenate([_pack(c[:, 0], c[:, 1]) for c, _ in parts])
    counts = np.concatenate([n for _, n in parts])
    merged, inverse = np.unique(keys, return_inverse=True)
    return _unpack(merged), np.bincount(inverse.ravel(), weights=counts, minlength=len(merged)).astype(np.int64)


@dataclass(frozen=True, eq=False)
class TilePlan:
    """Square tiles of a cell lattice, and the halo each is labelled with.

    Attributes
    ----------
    cell : float
        Edge (m) of the lattice cells tiles are made of.
    halo : float
        Width (m) of the band around a tile whose points are labelled with it.
    tiles : ndarray of shape (n_tiles, 3), int64
        Lower-left cell (ix, iy) and edge in cells of every tile.
    counts : ndarray of shape (n_tiles,), int64
        Points of every tile's core.
    """

    cell: float
    halo: float
    tiles: np.ndarray
    counts: np.ndarray

    def __post_init__(self):
        if not self.cell > 0 or not self.halo >= 0:
            raise ValueError(f"the cell must be positive and the halo not negative, got {self.cell} and {self.halo}")
        # the tiles of each edge, by lower-left cell: a cell's tile is found with one search an
        # edge (tiles sit on multiples of their edge), in memory that grows with the tiles, not
        # with the area they cover
        by_edge = {}
        for edge in np.unique(self.tiles[:, 2]):
            ids = np.flatnonzero(self.tiles[:, 2] == edge)
            if edge < 1 or edge & (edge - 1) or ((self.tiles[ids, :2] % edge) != 0).any():
                raise ValueError(f"tile edges must be powers of two, each tile on multiples of its edge (edge {int(edge)})")
            keys = _pack(self.tiles[ids, 0], self.tiles[ids, 1])
            order = np.argsort(keys, kind="stable")
            if (np.diff(keys[order]) == 0).any():
                raise ValueError("tiles overlap")
            by_edge[int(edge)] = (keys[order], ids[order])
        object.__setattr__(self, "_by_edge", by_edge)
        # aligned squares of power-of-two edges are apart or nested: two overlap when the
        # lower-left cell of one lies in another
        if len(self.tiles) and (self._lookup(self.tiles[:, :2], many=True) > 1).any():
            raise ValueError("tiles overlap")

    def __len__(self) -> int:
        return len(self.tiles)

    @property
    def reach_cells(self) -> int:
        """Cells a halo spans beyond a tile's edge (rounded up)."""
        return int(np.ceil(self.halo / self.cell))

    def bounds(self, tile: int) -> tuple[float, float, float, float]:
        """A tile's core square in metres: ``(x0, y0, x1, y1)``."""
        x, y, s = (int(v) for v in self.tiles[tile])
        return x * self.cell, y * self.cell, (x + s) * self.cell, (y + s) * self.cell

    def _lookup(self, cells: np.ndarray, *, many: bool = False) -> np.ndarray:
        # the tile of every cell (-1: none); ``many``: how many tiles hold it instead
        cells = np.asarray(cells, np.int64).reshape(-1, 2)
        tile = np.full(len(cells), -1, np.int64)
        count = np.zeros(len(cells), np.int64)
        for edge, (keys, ids) in self._by_edge.items():
            corner = np.floor_divide(cells, edge) * edge
            want = _pack(corner[:, 0], corner[:, 1])
            pos = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
            hit = keys[pos] == want
            tile[hit] = ids[pos[hit]]
            count += hit
        return count if many else tile

    def core_tile(self, xy: np.ndarray) -> np.ndarray:
        """The tile whose core holds every point, int64 (-1: a cell no tile covers)."""
        return self._lookup(cells_of(xy, self.cell))

    def members(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every (point, tile) pair where the tile's core or halo holds the point: ``(rows,
        tiles)``, int64, each pair once, by tile and then by row. A tile's halo is the band of
        width ``halo`` around its core square (x and y; the square's lower edges in, upper
        edges out)."""
        xy = np.asarray(xy, dtype=np.float64)[:, :2]
        n = len(xy)
        keys, inverse = np.unique(_pack(*cells_of(xy, self.cell).T), return_inverse=True)
        inverse = inverse.ravel()
        cells = _unpack(keys)
        # the tiles that may hold a point of each occupied cell: those with a cell within the
        # halo's reach of it, found once a cell (cells are few, points many)
        k = self.reach_cells
        pair_cell, pair_tile = [], []
        for dx in range(-k, k + 1):
            for dy in range(-k, k + 1):
                tile = self._lookup(cells + (dx, dy))
                hit = np.flatnonzero(tile >= 0)
                pair_cell.append(hit)
                pair_tile.append(tile[hit])
        pairs = np.unique(np.concatenate(pair_tile) * len(keys) + np.concatenate(pair_cell))  # a tile is met through several of its cells
        pair_tile, pair_cell = np.divmod(pairs, len(keys))
        # every point of each pair's cell, then the test of the tile's expanded square
        by_cell = np.argsort(inverse, kind="stable")
        starts = np.concatenate([[0], np.cumsum(np.bincount(inverse, minlength=len(keys)))])
        lengths = starts[pair_cell + 1] - starts[pair_cell]
        first = np.repeat(starts[pair_cell] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        rows = by_cell[first + np.arange(len(first))]
        tiles = np.repeat(pair_tile, lengths)
        x0, y0, s = (self.tiles[tiles, i] * self.cell for i in range(3))
        p = xy[rows]
        inside = (p[:, 0] >= x0 - self.halo) & (p[:, 0] < x0 + s + self.halo) & (p[:, 1] >= y0 - self.halo) & (p[:, 1] < y0 + s + self.halo)
        ordered = np.sort(tiles[inside] * max(n, 1) + rows[inside])
        tiles, rows = np.divmod(ordered, max(n, 1))
        return rows, tiles


def plan_tiles(cells: np.ndarray, counts: np.ndarray, *, cell: float, halo: float, max_points: int, root_cells: int = 64) -> TilePlan:
    """Tiles over the occupied ``cells`` (from :func:`cell_counts`): a quadtree of squares of
    ``root_cells`` cells (a power of two), each split in four while it holds more than
    ``max_points`` points and is wider than one cell; empty squares dropped.

    Examples
    --------
    >>> cells = np.array([[0, 0], [1, 0], [5, 5]])
    >>> plan = plan_tiles(cells, np.array([10, 10, 3]), cell=8.0, halo=4.0, max_points=15, root_cells=8)
    >>> plan.tiles.tolist(), plan.counts.tolist()
    ([[0, 0, 1], [1, 0, 1], [4, 4, 4]], [10, 10, 3])
    """
    if root_cells < 1 or root_cells & (root_cells - 1):
        raise ValueError(f"root_cells must be a power of two, got {root_cells}")
    if max_points < 1:
        raise ValueError(f"max_points must be positive, got {max_points}")
    cells = np.asarray(cells, np.int64).reshape(-1, 2)
    counts = np.asarray(counts, np.int64)
    out: list[tuple[int, int, int, int]] = []
    # squares as (x0, y0, edge) with the cells inside; split depth first, in a fixed order
    stack = []
    roots = np.floor_divide(cells, root_cells)
    keys, inverse = np.unique(_pack(roots[:, 0], roots[:, 1]), return_inverse=True)
    inverse = inverse.ravel()
    for r, key in enumerate(keys):
        inside = np.flatnonzero(inverse == r)
        rx, ry = _unpack(np.array([key]))[0]
        stack.append((int(rx) * root_cells, int(ry) * root_cells, root_cells, inside))
    stack.reverse()
    while stack:
        x0, y0, edge, inside = stack.pop()
        total = int(counts[inside].sum())
        if total == 0:
            continue
        if total <= max_points or edge == 1:
            out.append((x0, y0, edge, total))
            continue
        half = edge // 2
        c = cells[inside]
        quarter = (c[:, 0] >= x0 + half).astype(np.int64) * 2 + (c[:, 1] >= y0 + half)
        children = []
        for q in range(4):
            children.append((x0 + half * (q // 2), y0 + half * (q % 2), half, inside[quarter == q]))
        stack.extend(reversed(children))
    tiles = np.array([t[:3] for t in out], np.int64).reshape(-1, 3)
    return TilePlan(cell=float(cell), halo=float(halo), tiles=tiles, counts=np.array([t[3] for t in out], np.int64))


def plan_points(points: np.ndarray, *, tile_points: int, halo: float, cell: float = TILE_CELL) -> TilePlan:
    """The tiles of a cloud held in memory: at most ``tile_points`` points a core."""
    return plan_tiles(*cell_counts(points, cell), cell=cell, halo=halo, max_points=tile_points)


def tile_rows(plan: TilePlan, points: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """``(tile, rows)`` for every tile of ``plan``: the rows of ``points`` its core or halo
    holds, ascending (so a tile's points keep the order the whole cloud has them in)."""
    rows, tiles = plan.members(points)
    bounds = np.searchsorted(tiles, np.arange(len(plan) + 1))
    for t in range(len(plan)):
        yield t, rows[bounds[t] : bounds[t + 1]]


#: Points of a cloud held in memory labelled whole, without tiles, by default: a cloud of up
#: to this many is labelled in one piece (615k points 0.64 s, against 0.78 s in two tiles),
#: in about 1 KiB a point at its peak.
LABEL_TILE_POINTS = 1_000_000


class _Silent:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def update(self, n: int) -> None:
        pass


def silent_progress(stage: str, total: int) -> _Silent:
    """The progress of a pass that nobody watches. A *progress* argument of this package is a
    callable ``progress(stage, total)`` (``stage``: "read", "label", "write"; ``total``: the
    points of the pass) that returns a context manager whose value has ``update(points)``, as
    a ``tqdm`` bar has: the callers outside the core make their bars from it."""
    return _Silent()


def keep_core(plan: TilePlan, tile: int, rows: np.ndarray, xyz: np.ndarray, values: np.ndarray, out: np.ndarray) -> int:
    """Write the values of tile ``tile``'s core points into ``out`` (``rows``: the tile's rows of
    the whole cloud, ``xyz`` their coordinates, ``values`` one row of results each); returns
    how many points the core holds."""
    core = plan.core_tile(xyz) == tile
    out[rows[core]] = values[core]
    return int(core.sum())


def tiled_labels(model, points: np.ndarray, *, fields=None, tile_points: int = LABEL_TILE_POINTS, halo: float | None = None,
                 cell: float = TILE_CELL, progress=silent_progress, reference=None) -> np.ndarray:
    """One class index (uint8) per point of ``points`` (float64 (n, 3)), labelled tile by tile
    with a halo (by default the model's reach, which gives ``model.predict(points)``'s labels);
    a cloud of at most ``tile_points`` points is labelled whole. ``fields``: the cloud's
    per-point fields, which a model with attributes reads (each tile's ranked against the
    whole cloud's, or against ``reference``: a larger cloud's, of which ``points`` is a part,
    :func:`~stacklsh.attributes.rank_references`). ``progress``: see :func:`silent_progress`."""
    points = np.asarray(points, dtype=np.float64)
    # a cloud without the fields the model reads is refused before any tile, and before the bar
    missing = missing_message(model.attributes, fields, len(points))
    if missing is not None:
        raise ValueError(missing)
    with progress("label", len(points)) as bar:
        if len(points) <= tile_points:  # one tile, its halo empty: the cloud whole, without planning it
            labels = model.predict(points, fields=fields, reference=reference)
            bar.update(len(points))
            return labels
        if model.attributes and reference is None:
            reference = rank_references(fields, model.attributes)
        plan = plan_points(points, tile_points=tile_points, halo=model.reach if halo is None else float(halo), cell=cell)
        labels = np.full(len(points), 255, np.uint8)
        for t, rows in tile_rows(plan, points):
            xyz = points[rows]
            tile_fields = {name: np.asarray(fields[name])[rows] for name in fields_read(model.attributes)}
            bar.update(keep_core(plan, t, rows, xyz, model.predict(xyz, fields=tile_fields, reference=reference), labels))
    return labels


def tiled_scores(model, points: np.ndarray, *, tile_points: int, timings: dict | None = None, run=None) -> np.ndarray:
    """``model.decision_function(points)`` computed tile by tile with a halo of the model's
    reach (float32 (n, n_classes)): every point gets the scores the whole cloud gives it,
    and memory holds one tile's working set at a time. ``timings`` adds up the stages of
    every tile; ``run(work)``, which calls ``work()`` and returns what it returns (by default
    here), does the labelling of each tile and the tile plan (which takes as much memory as a
    tile): the gateway runs them on its labelling threads, one job a tile."""
    run = run if run is not None else (lambda work: work())

    def planned():
        plan = plan_points(points, tile_points=tile_points, halo=model.reach)
        return plan, list(tile_rows(plan, points))

    plan, tiles = run(planned)
    scores = None
    for t, rows in tiles:
        xyz = points[rows]
        stages = {}
        got = run(lambda xyz=xyz, stages=stages: model.decision_function(xyz, timings=stages))
        if scores is None:
            scores = np.empty((len(points), got.shape[1]), np.float32)
        keep_core(plan, t, rows, xyz, got, scores)
        if timings is not None:
            for stage, seconds in stages.items():
                timings[stage] = timings.get(stage, 0.0) + seconds
    return scores
