"""LAS/LAZ files of any size in x-y tiles with a halo (:mod:`stacklsh.tiles`), in bounded memory.

:class:`LasTiles` gives a labelled file's tiles to train on, one at a time; :func:`classify_las`
labels a file in four passes (a cloud held in memory: :func:`stacklsh.tiles.tiled_labels`):

1. read the file in chunks: the coordinates go to a scratch file, the points of every 8 m cell
   are counted;
2. plan the tiles (a quadtree over the cells, at most ``tile_points`` points a tile) and sort
   every point into the scratch file of each tile whose core or halo holds it;
3. label the tiles one at a time, keeping the labels of each tile's core;
4. read the file again and write it out chunk by chunk (:func:`~stacklsh.io.write_las`), every point record, the header, its
   scales, offsets, VLRs and EVLRs kept, the classification set to the codes of the model's
   class table (in a wider point format where the input's cannot hold them).

Memory holds a chunk or a tile at a time, and one byte a point of the file (its label) on
disk. With a halo of the model's reach every point gets the label the whole cloud would give it.

A file may be one tile of a survey (:mod:`trainer.survey`): ``halo_from`` names the files beside
it, whose points within the halo of its x-y bounds are read in pass 2 into the tiles they
border, labelled with them and not written; each point keeps its row in the merged cloud (a
file before this one gives negative rows), so every tile holds its points in the merged
cloud's order and gets the merged cloud's labels.
"""

from __future__ import annotations

import tempfile
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stacklsh.attributes import RANKED_FIELDS, fields_read, rank_step, uniform_attributes, widen_ranges
from stacklsh.classes import OAKLAND_TABLE, UNLABELLED
from stacklsh.io.files import atomic_writer
from stacklsh.io.las import LasChunks, las_codes, wide_point_format, withheld_flags, write_las
from stacklsh.tiles import TILE_CELL, cell_counts, keep_core, merge_counts, plan_tiles, silent_progress

#: Points a tile of a LAS/LAZ file holds at most (its core; the halo comes on top), by default,
#: to learn or to label.
TILE_POINTS = 400_000

#: Points read or written at a time, by default.
CHUNK_POINTS = 1_000_000


@dataclass
class TiledSummary:
    """What :func:`classify_las` did."""

    points: int
    tiles: int
    halo_points: int
    seconds: float
    label_seconds: float
    point_format: int
    moved_from: int | None
    withheld: int = 0  # points flagged withheld: label 255, their classification kept in a LAS output
    uniform_attributes: tuple[str, ...] = ()  # the model's attributes whose fields hold one value over the file


class _TileSpill:
    """Per-tile scratch files of (row, x, y, z, code) records, and of the points' ``fields``
    (float64, one column each), appended chunk by chunk."""

    _RECORD = np.dtype([("row", "<i8"), ("xyz", "<f8", (3,)), ("code", "<i2")])  # las_codes: WITHHELD is -1

    def __init__(self, folder: Path, fields: tuple[str, ...] = (), name: str = ""):
        self.folder, self.fields, self.name = folder, fields, name  # name: the file's, for errors
        self.points = 0
        self.withheld = np.empty(0, np.int64)  # the file's rows flagged withheld, ascending
        self.ranges: dict[str, np.ndarray] = {}  # each field's (min, max) over the file

    def _path(self, tile: int, what: str = "bin") -> Path:
        return self.folder / f"tile-{tile}.{what}"

    def add(self, rows: np.ndarray, tiles: np.ndarray, xyz: np.ndarray, codes: np.ndarray | None = None, values: np.ndarray | None = None) -> None:
        order = np.lexsort((rows, tiles))
        rows, tiles, xyz = rows[order], tiles[order], xyz[order]
        codes = None if codes is None else codes[order]
        values = None if values is None else values[order]
        cuts = np.flatnonzero(np.diff(tiles)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(tiles)]):
            rec = np.zeros(b - a, self._RECORD)
            rec["row"], rec["xyz"] = rows[a:b], xyz[a:b]
            if codes is not None:
                rec["code"] = codes[a:b]
            with open(self._path(int(tiles[a])), "ab") as f:
                rec.tofile(f)
            if values is not None:
                with open(self._path(int(tiles[a]), "fields"), "ab") as f:
                    np.ascontiguousarray(values[a:b], np.float64).tofile(f)
        self.points += len(rows)

    def read(self, tile: int, *, remove: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """A tile's rows (ascending), coordinates, codes and fields."""
        path, fields_path = self._path(tile), self._path(tile, "fields")
        if not path.exists():
            return np.empty(0, np.int64), np.empty((0, 3)), np.empty(0, np.int16), {name: np.empty(0) for name in self.fields}
        rec = np.fromfile(path, self._RECORD)
        values = np.fromfile(fields_path, np.float64).reshape(len(rec), -1) if self.fields else None
        if len(rec) > 1 and (np.diff(rec["row"]) < 0).any():  # the files beside a survey's tile come after its own points, in rows before and after
            order = np.argsort(rec["row"], kind="stable")
            rec = rec[order]
            values = None if values is None else values[order]
        if remove:
            path.unlink()
            fields_path.unlink(missing_ok=True)
        fields = {name: np.ascontiguousarray(values[:, k]) for k, name in enumerate(self.fields)}
        return rec["row"].copy(), np.ascontiguousarray(rec["xyz"]), rec["code"].copy(), fields


def _las_fields(chunks: LasChunks, attributes) -> tuple[str, ...]:
    """The fields that ``attributes`` read from the file of ``chunks``; ValueError naming those
    its point format lacks."""
    fields = fields_read(attributes)
    present = set(chunks.header.point_format.dimension_names)
    missing = [name for name in fields if name not in present]
    if missing:
        raise ValueError(f"{chunks.path.name}: the model learned from the per-point attributes {', '.join(attributes)} and point format "
                         f"{chunks.header.point_format.id} has no {', '.join(missing)}: give a file that carries them, or use a model "
                         "trained without them (stacklsh train --attributes none)")
    return fields


def _spill_las(chunks: LasChunks, scratch: Path, *, tile_points: int, halo: float, cell: float, progress, with_codes: bool = False,
               fields: tuple[str, ...] = (), halo_from=()):
    """Passes 1 and 2: the tile plan of a LAS/LAZ file, and every point in the scratch file of
    each tile that holds it (with its classification code when ``with_codes``, and the values
    of ``fields``); and the rank references of the ranked ones among ``fields`` over the whole
    file (:func:`stacklsh.attributes.rank_references`: the values at multiples of the step).
    ``halo_from``: (path, first row) of the files beside it (see the module notes); the file's
    points must then lie within its header's x-y bounds, from which its halo is taken."""
    n, chunk_points = chunks.point_count, chunks.chunk_points
    bounds = _header_bounds(chunks) if halo_from else None
    xyz_path = scratch / "xyz.f8"
    code_path = scratch / "codes.i2"
    fields_path = scratch / "fields.f8"
    step = rank_step(n)
    samples = {name: [] for name in fields if name in RANKED_FIELDS}
    ranges = {}  # each field's (min, max) over the file
    parts, withheld = [], []  # the rows flagged withheld (few, if any)
    with open(xyz_path, "wb") as f, open(code_path, "wb") if with_codes else nullcontext() as fc, \
            open(fields_path, "wb") if fields else nullcontext() as ff, progress("read", n) as bar:
        for start, points in chunks:
            xyz = chunks.xyz(points)
            flags = withheld_flags(points)
            if flags is not None:
                withheld.append(np.flatnonzero(flags) + start)
            if bounds is not None:
                _check_within(chunks, xyz, bounds)
            xyz.tofile(f)
            if with_codes:
                las_codes(points).astype("<i2").tofile(fc)
            if fields:  # each field unpacked from the records once, for the spill, the ranges and the samples
                values = {name: np.asarray(points[name], np.float64) for name in fields}
                np.column_stack(list(values.values())).tofile(ff)
                widen_ranges(ranges, values)
            for name, sample in samples.items():
                sample.append(values[name][(-start) % step :: step])
            parts.append(cell_counts(xyz, cell))
            if len(parts) > 16:  # keep the partial counts small
                parts = [merge_counts(*parts)]
            bar.update(len(xyz))
    cells, counts = merge_counts(*parts)
    plan = plan_tiles(cells, counts, cell=cell, halo=halo, max_points=tile_points, root_cells=_root_cells(cells, n, tile_points))
    spill = _TileSpill(scratch, fields, chunks.path.name)
    spill.withheld = np.concatenate(withheld) if withheld else np.empty(0, np.int64)
    spill.ranges = ranges
    with open(xyz_path, "rb") as f, open(code_path, "rb") if with_codes else nullcontext() as fc, \
            open(fields_path, "rb") if fields else nullcontext() as ff:
        for start in range(0, n, chunk_points):
            count = min(chunk_points, n - start)
            xyz = np.fromfile(f, np.float64, count=3 * count).reshape(-1, 3)
            codes = np.fromfile(fc, "<i2", count=count) if with_codes else None
            values = np.fromfile(ff, np.float64, count=len(fields) * count).reshape(count, -1) if fields else None
            rows, tiles = plan.members(xyz)
            spill.add(rows + start, tiles, xyz[rows], None if codes is None else codes[rows], None if values is None else values[rows])
    for path, first_row in halo_from:
        _spill_halo(spill, plan, path, first_row, bounds, halo, chunk_points, with_codes, fields)
    for path in (xyz_path, code_path, fields_path):
        path.unlink(missing_ok=True)
    return plan, spill, {name: np.sort(np.concatenate(sample)) for name, sample in samples.items()}


#: The widest span (cells) of a file that :func:`_root_cells` makes one tile: 8 km of 8 m cells,
#: past the tiles of any survey, short of a width the model could not label whole.
_MAX_SPAN_CELLS = 1024


def _root_cells(cells: np.ndarray, n: int, tile_points: int) -> int:
    """The quadtree's root edge (cells) for a file of ``n`` points over ``cells``: for a file
    of at most ``tile_points`` points spanning at most :data:`_MAX_SPAN_CELLS`, the least power
    of two whose aligned square holds every cell, so the file is one tile, with no halo inside
    it (roots of the default edge would cut a survey's tile where it crosses their lattice);
    else, or where no such square exists (cells on both sides of zero), the default."""
    if n > tile_points or not len(cells) or (cells.max(axis=0) - cells.min(axis=0)).max() > _MAX_SPAN_CELLS:
        return 64
    root = 1
    while root < 1 << 31 and (np.floor_divide(cells, root) != np.floor_divide(cells[0], root)).any():  # cells lie within 2**30 of zero
        root *= 2
    return root if root < 1 << 31 else 64


def _header_bounds(chunks: LasChunks) -> tuple[float, float, float, float]:
    h = chunks.header
    return float(h.mins[0]), float(h.mins[1]), float(h.maxs[0]), float(h.maxs[1])


def _check_within(chunks: LasChunks, xyz: np.ndarray, bounds) -> None:
    # the halos of a survey's tiles are chosen from their headers' bounds: a header that lies would leave seams
    x0, y0, x1, y1 = bounds
    # a writer may round the bounds to the grid of its coordinates; by more is a lie
    slack = float(max(chunks.header.scales[:2])) + 1e-9 * max(1.0, abs(x0), abs(y0), abs(x1), abs(y1))
    if len(xyz) and not (xyz[:, 0].min() >= x0 - slack and xyz[:, 0].max() <= x1 + slack and xyz[:, 1].min() >= y0 - slack and xyz[:, 1].max() <= y1 + slack):
        raise ValueError(f"{chunks.path.name}: its points reach past the x-y bounds its header gives ({x0}, {y0}) to ({x1}, {y1}); "
                         "rewrite its header (e.g. laspy's update_header)")


def _spill_halo(spill: _TileSpill, plan, path, first_row: int, bounds, halo: float, chunk_points: int, with_codes: bool, fields) -> None:
    """The points of the file at ``path`` within ``halo`` of ``bounds`` into the tiles whose
    halo holds them, as rows ``first_row`` on (a file beside a survey's tile)."""
    x0, y0, x1, y1 = bounds
    with LasChunks(path, chunk_points) as chunks:
        missing = [name for name in fields if name not in set(chunks.header.point_format.dimension_names)]
        if missing:
            raise ValueError(f"{chunks.path.name}: a tile beside {spill.name} and its point format {chunks.header.point_format.id} has no "
                             f"{', '.join(missing)}, which the model reads: the tiles of a survey must all carry them")
        for start, points in chunks:
            # x and y alone first, and the rest of the few points near: most of a file beside is far
            with np.errstate(over="ignore", invalid="ignore"):  # a scale that overflows: refused by xyz() if such a point is near
                x, y = np.asarray(points.x, np.float64), np.asarray(points.y, np.float64)
            near = np.flatnonzero((x >= x0 - halo) & (x <= x1 + halo) & (y >= y0 - halo) & (y <= y1 + halo))
            if not len(near):
                continue
            points = points[near]
            xyz = chunks.xyz(points)
            rows, tiles = plan.members(xyz)
            codes = las_codes(points)[rows] if with_codes else None
            values = np.column_stack([np.asarray(points[name], np.float64)[rows] for name in fields]) if fields else None
            spill.add(near[rows] + first_row + start, tiles, xyz[rows], codes, values)


class LasTiles:
    """A labelled LAS/LAZ file of any size as tiles to train on, one at a time.

    :meth:`tile` gives a tile's core and halo points (float64, file order), their
    classification codes and which of them are its core: a fit learns the core points'
    labels only, from features computed with their whole neighbourhood, so every labelled
    point is learned once. Tiles can be read more than once (a fit takes two passes); the
    scratch files live until the block ends. ``progress``: the reading pass's, as
    :func:`stacklsh.tiles.silent_progress` says. ``attributes``: the per-point attributes
    (:data:`stacklsh.attributes.ATTRIBUTES`) whose fields each tile carries too
    (:meth:`fields`), ranked against the whole file's (:attr:`reference`).
    """

    def __init__(self, path, *, halo: float, tile_points: int = TILE_POINTS, chunk_points: int = CHUNK_POINTS,
                 work_dir=None, progress=silent_progress, cell: float = TILE_CELL, attributes: tuple[str, ...] = (), halo_from=()):
        self.path, self.halo = Path(path), float(halo)
        self.tile_points, self.chunk_points, self.work_dir, self.progress, self.cell = tile_points, chunk_points, work_dir, progress, cell
        self.attributes = tuple(attributes)
        self.halo_from = tuple(halo_from)  # (path, first row) of the files beside, for one tile of a survey (see the module notes)

    def __enter__(self) -> LasTiles:
        self._scratch = tempfile.TemporaryDirectory(prefix="stacklsh-tiles-", dir=self.work_dir)
        try:
            with LasChunks(self.path, self.chunk_points) as chunks:
                self.points = chunks.point_count
                self.plan, self._spill, self.reference = _spill_las(
                    chunks, Path(self._scratch.name), tile_points=self.tile_points, halo=self.halo, cell=self.cell, progress=self.progress,
                    with_codes=True, fields=_las_fields(chunks, self.attributes), halo_from=self.halo_from)
        except BaseException:
            self._scratch.cleanup()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._scratch.cleanup()

    def __len__(self) -> int:
        return len(self.plan)

    def tile(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tile ``t``'s points, their codes, and a mask of its core points."""
        return self.tile_rows(t)[1:]

    def tile_rows(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tile ``t``'s rows in the file (ascending; those of the files beside before and
        after it), points, codes, and a mask of its core points (the file's own)."""
        rows, xyz, codes, _ = self._spill.read(t)
        return rows, xyz, codes, (self.plan.core_tile(xyz) == t) & (rows >= 0) & (rows < self.points)

    def fields(self, t: int) -> dict[str, np.ndarray]:
        """The fields that the ``attributes`` read, of tile ``t``'s points (float64, in the
        order of :meth:`tile`)."""
        return self._spill.read(t)[3]

    def __iter__(self):
        for t in range(len(self.plan)):
            yield self.tile(t)


def classify_las(model, source, out, *, tile_points: int = TILE_POINTS, chunk_points: int = CHUNK_POINTS, halo: float | None = None,
                 point_format: int | None = None, work_dir=None, progress=silent_progress, cell: float = TILE_CELL, halo_from=(),
                 reference: dict | None = None) -> TiledSummary:
    """Label every point of the LAS/LAZ file ``source`` and write ``out``: a LAS/LAZ copy of
    the source (LAZ when ``out`` ends in ``.laz``) with the classification set to the codes of
    ``model.classes_table()``, or, for a ``.npy`` ``out``, the class indices (uint8, file order).

    ``point_format``: the LAS output's; by default the input's, or the LAS 1.4 format that
    carries the same fields where a code written does not fit in the input's 5 bits
    (``moved_from`` then names the input's). Scratch files go to ``work_dir`` (default: the
    system's temporary folder), up to about 60 bytes a point (the halos included); they are removed at
    the end. ``progress``: the passes' (read, label, write), as :func:`stacklsh.tiles.silent_progress` says.
    ``halo_from``: (path, first row) of the LAS/LAZ files beside the source when it is a tile
    of a survey (see the module notes); ``reference``: the rank references of the ranked
    attributes (:func:`~stacklsh.attributes.rank_references`) of the cloud the source is a part
    of (by default the source's own).

    Raises
    ------
    CloudFormatError
        The source cannot be read (a corrupt LAZ chunk, truncated points, NaN coordinates).
    ValueError
        ``point_format`` cannot hold the codes written.
    """
    t0 = time.perf_counter()
    table = model.classes_table() or OAKLAND_TABLE  # a model without a table has Oakland's classes, as write_las
    halo = model.reach if halo is None else float(halo)
    as_npy = Path(out).suffix.lower() == ".npy"
    with LasChunks(source, chunk_points) as chunks, tempfile.TemporaryDirectory(prefix="stacklsh-tiles-", dir=work_dir) as scratch:
        scratch = Path(scratch)
        fmt = chunks.header.point_format.id
        if point_format is not None and not as_npy:
            wide_point_format(fmt, [], point_format)  # a bad --point-format is refused before any work
        labels, plan, spill, label_seconds = _label_las(model, chunks, scratch, tile_points=tile_points, halo=halo, cell=cell, progress=progress,
                                                        halo_from=halo_from, reference=reference)
        moved_from = None
        if as_npy:
            with atomic_writer(out) as f:
                np.save(f, labels)
        else:
            with progress("write", chunks.point_count) as bar:
                moved_to = write_las(out, source, labels, table=table, point_format=point_format, chunk_points=chunk_points, on_chunk=bar.update)
            if moved_to is not None:
                moved_from, fmt = fmt, moved_to
        del labels  # the scratch folder goes with it
    return TiledSummary(points=chunks.point_count, tiles=len(plan), halo_points=spill.points - chunks.point_count, seconds=time.perf_counter() - t0,
                        label_seconds=label_seconds, point_format=fmt, moved_from=moved_from, withheld=len(spill.withheld),
                        uniform_attributes=uniform_attributes(model.attributes, spill.ranges))


def _label_las(model, chunks: LasChunks, scratch: Path, *, tile_points: int, halo: float, cell: float, progress, halo_from=(), reference=None):
    """Passes 1 to 3 of :func:`classify_las`: the labels of every point, a uint8 array mapped
    on a scratch file. Nothing here holds a value per point of the file in memory."""
    n = chunks.point_count
    plan, spill, own_reference = _spill_las(chunks, scratch, tile_points=tile_points, halo=halo, cell=cell, progress=progress,
                                            fields=_las_fields(chunks, model.attributes), halo_from=halo_from)
    reference = own_reference if reference is None else reference
    labels = np.lib.format.open_memmap(scratch / "labels.npy", mode="w+", dtype=np.uint8, shape=(n,))
    t_label = time.perf_counter()
    done = 0
    with progress("label", n) as bar:
        for t in range(len(plan)):
            rows, xyz, _, fields = spill.read(t, remove=True)
            if len(rows):  # rows ascending: the tile's points in input order, as the whole cloud has them
                predicted = model.predict(xyz, fields=fields, reference=reference)
                own = slice(np.searchsorted(rows, 0), np.searchsorted(rows, n))  # the points of the files beside are halo only
                core = keep_core(plan, t, rows[own], xyz[own], predicted[own], labels)
                done += core
                bar.update(core)
    if done != n:  # cannot happen: every point's cell is in one tile
        raise RuntimeError(f"{n - done} points were in no tile")
    labels[spill.withheld] = UNLABELLED  # not to be processed: no label (a LAS output keeps their classification)
    return labels, plan, spill, time.perf_counter() - t_label
