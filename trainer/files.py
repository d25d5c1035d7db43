"""Labelled point-cloud files of your own: which files, the class code of each point, the class
table that reads the codes, and the files as the clouds a model learns from or is scored on.

Codes
-----
Every supported file gives each point a *code*, an integer 0..255 (0..65535 for KITTI):

- ``.las``, ``.laz``: the classification field (ASPRS codes: 2 ground, 6 building, ...); a
  point flagged withheld (ASPRS: not to be processed) has no code a class reads
  (:data:`~stacklsh.classes.WITHHELD`), so it is neither trained on nor scored.
- ``.ply``: the vertex property ``label``, ``classification`` or ``class`` (the first present).
- ``.pcd``: the field ``label``, ``classification`` or ``class`` (the first present).
- ``.npy``: ``X.npy`` holds the points, (N, 3) (or (N, k > 3): its first three columns), and
  ``X.labels.npy`` beside it their N integer codes.
- ``.bin`` (SemanticKITTI): ``sequences/SS/velodyne/NNNNNN.bin`` holds the points and
  ``sequences/SS/labels/NNNNNN.label`` their raw semantic ids (10 car, 40 road, 252 moving car,
  ...), read through the benchmark's ``semantic-kitti.yaml`` given as the class table.
- ``.xyz_label_conf`` (Oakland 3-D raw): label ids mapped by the Oakland protocol
  (:func:`trainer.oakland.map_raw_labels`) to its five classes, coded as
  :data:`~stacklsh.classes.OAKLAND_TABLE` writes them (vegetation 5, wire 14, pole 64, ground 2,
  facade 6); ids the protocol does not score get 1 (unclassified).

A class table (:class:`~stacklsh.classes.ClassTable`) turns codes into classes. Without one
given, it is made from the codes present in the training files: each ASPRS standard class
present becomes a class, another code a class named after it ("code 64"), and ASPRS 0 (never
classified) and 1 (unclassified) mean not labelled; files that are all Oakland raw get
Oakland's table; KITTI scans need a table (their ids are not ASPRS codes). A code the table
does not read is not labelled (255): the point shapes the features and the context of its
cloud but is neither trained on nor scored.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stacklsh.attributes import ATTRIBUTES, carried, fields_read, widen_ranges
from stacklsh.classes import ASPRS_STANDARD_CLASSES, ASPRS_UNLABELLED, MAX_CODE, OAKLAND_TABLE, UNLABELLED, WITHHELD, ClassTable
from stacklsh.io import CloudFormatError, kitti, read_class_table
from stacklsh.io.las import LasChunks, las_codes
from stacklsh.io.lastiles import TILE_POINTS, LasTiles
from stacklsh.spacing import SPACING_POINTS, SpacingSample, column_share, column_side
from trainer.oakland import map_raw_labels
from trainer.oakland_files import read_cloud

#: suffixes of the labelled clouds a model trains on and is scored on (lower case)
LABELLED_SUFFIXES = (".las", ".laz", ".ply", ".pcd", ".npy", ".bin", ".xyz_label_conf")
#: the name ending of the codes beside an ``.npy`` cloud: ``X.npy`` and ``X.labels.npy``
LABELS_ENDING = ".labels.npy"
#: the label fields of PLY and PCD files, in the order they are looked for
LABEL_FIELDS = ("label", "classification", "class")
_OAKLAND_RAW = ".xyz_label_conf"
_FORMATS = ".las, .laz, .ply, .pcd, .npy (with X.labels.npy beside X.npy), .bin (SemanticKITTI, with ../labels/X.label) or .xyz_label_conf"


def note(message: str) -> None:
    """A line for the user on stderr, clear of any progress bar."""
    from tqdm import tqdm

    tqdm.write(message, file=sys.stderr)


def point_progress(shown: bool = True):
    """The core's passes over points (reading, labelling, writing a file of any size: the
    ``progress`` argument of :mod:`stacklsh.io.lastiles` and :func:`stacklsh.tiles.tiled_labels`)
    as tqdm bars, one a pass; none when not ``shown``."""
    from tqdm import tqdm

    def bar(stage: str, total: int):
        return tqdm(total=total, desc=stage, unit="pt", unit_scale=True, disable=not shown)

    return bar


def _is_labels(path: Path) -> bool:
    return path.name.lower().endswith(LABELS_ENDING) or path.suffix.lower() == kitti.LABEL_SUFFIX


def _cloud_of_labels(path: Path) -> str:
    """The cloud whose codes a labels file holds, as the user would name it."""
    if path.suffix.lower() == kitti.LABEL_SUFFIX:
        return f"../velodyne/{path.stem}.bin"
    return path.name[: -len(LABELS_ENDING)] + ".npy"


def labels_path(path) -> Path:
    """The codes of a cloud in a file of their own: ``X.labels.npy`` beside ``X.npy``, the
    ``sequences/SS/labels/NNNNNN.label`` of a KITTI scan ``sequences/SS/velodyne/NNNNNN.bin``."""
    path = Path(path)
    if path.suffix.lower() == ".bin":
        return kitti.labels_path(path)
    return path.with_name(path.name[: -len(".npy")] + LABELS_ENDING)


def expand_inputs(inputs) -> tuple[list[Path], list[str]]:
    """The labelled files named by ``inputs`` (files and folders), and notes for the user.

    A folder means every labelled file directly in it (not in its subfolders), sorted by
    name; hidden files and ``X.labels.npy`` companions are not clouds. A file named twice is
    taken once. ValueError or FileNotFoundError, naming the input, for a missing path, an
    unknown suffix, a companion given as a cloud, or a folder without a labelled file.
    """
    found, notes = [], []
    for arg in inputs:
        path = Path(arg)
        if path.is_dir():
            entries = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
            clouds = [p for p in entries if p.suffix.lower() in LABELLED_SUFFIXES and not _is_labels(p)]
            if not clouds:
                held = f" (it holds {len(entries)} file(s) of other kinds)" if entries else " (it is empty)"
                raise ValueError(f"{path}: no labelled point-cloud file in this folder{held}; supported: {_FORMATS}")
            companions = {labels_path(p) for p in clouds if p.suffix.lower() in (".npy", ".bin")}
            skipped = [p.name for p in entries if p not in clouds and p not in companions]
            if skipped:
                notes.append(f"{path}: {len(skipped)} file(s) of other kinds skipped ({', '.join(skipped[:3])}{', ...' if len(skipped) > 3 else ''})")
            found.extend(clouds)
        elif path.is_file():
            if _is_labels(path):
                raise ValueError(f"{path.name}: holds the codes of {_cloud_of_labels(path)}; give that file")
            if path.suffix.lower() not in LABELLED_SUFFIXES:
                raise ValueError(f"{path.name}: unknown suffix {path.suffix or '(none)'!r}; a labelled cloud is {_FORMATS}")
            found.append(path)
        else:
            raise FileNotFoundError(f"{arg}: no such file or folder")
    unique, seen = [], set()
    for path in found:
        if path.resolve() not in seen:
            seen.add(path.resolve())
            unique.append(path)
    return unique, notes


def _integral_codes(path: Path, values, what: str) -> np.ndarray:
    values = np.asarray(values)
    if values.dtype.kind == "f":
        bad = ~np.isfinite(values) | (values != np.round(values))
        if bad.any():
            raise CloudFormatError(path, f"{what} must be integer codes, found {values[np.argmax(bad)]!r}")
    elif values.dtype.kind not in "iub":
        raise CloudFormatError(path, f"{what} must be integer codes, found dtype {values.dtype}")
    codes = values.astype(np.int64)
    if codes.size and (codes.min() < 0 or codes.max() > MAX_CODE):
        raise CloudFormatError(path, f"{what} must be codes 0..{MAX_CODE} (what a class table reads), found {int(codes.min())}..{int(codes.max())}")
    return codes


def read_codes(path) -> tuple[np.ndarray, np.ndarray, dict]:
    """A labelled file's points (float64, absolute, as the file has them), the code of each
    point (int64, 0..65535) and its other per-point fields (``PointCloud.fields``: intensity,
    returns, colour, ...); :class:`~stacklsh.io.CloudFormatError` naming the file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LABELLED_SUFFIXES or _is_labels(path):
        raise CloudFormatError(path, f"not a labelled cloud; supported: {_FORMATS}")
    if suffix in (".npy", ".bin"):
        beside = labels_path(path)
        if not beside.is_file():
            where = f"{beside.name} beside it" if suffix == ".npy" else f"../labels/{beside.name} beside its folder ({beside})"
            raise CloudFormatError(path, f"no codes: expected {where}, one integer code per point")
    cloud = read_cloud(path)
    return cloud.points, _codes_of(path, suffix, cloud), cloud.fields


def _codes_of(path: Path, suffix: str, cloud) -> np.ndarray:
    """The code of each point of ``cloud``, read from ``path`` (of ``suffix``)."""
    if suffix == _OAKLAND_RAW:
        return OAKLAND_TABLE.codes_of(map_raw_labels(cloud.labels)).astype(np.int64)
    if suffix == ".npy":
        beside = labels_path(path)
        try:
            values = np.load(beside, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise CloudFormatError(beside, f"not a readable .npy array ({exc})") from None
        if not isinstance(values, np.ndarray):
            values.close()
            raise CloudFormatError(beside, "holds an .npz archive, not one array of codes")
        if values.ndim == 2 and values.shape[1] == 1:
            values = values[:, 0]
        rows = len(cloud.points) if cloud.rows is None else cloud.file_rows
        if values.shape != (rows,):
            raise CloudFormatError(beside, f"must hold one code per row of {path.name} ({rows},), found shape {values.shape}")
        return _integral_codes(beside, values if cloud.rows is None else values[cloud.rows], "codes")
    if suffix in (".las", ".laz", ".bin"):
        return np.asarray(cloud.labels, np.int64)
    if suffix == ".ply":
        if cloud.labels is None:
            raise CloudFormatError(path, f"no label property in its vertices (one of {', '.join(LABEL_FIELDS)})")
        return _integral_codes(path, cloud.labels, "labels")
    name = next((n for n in LABEL_FIELDS if n in cloud.fields), None)  # .pcd
    if name is None:
        raise CloudFormatError(path, f"no label field (one of {', '.join(LABEL_FIELDS)}); it has {', '.join(cloud.fields) or 'x y z only'}")
    return _integral_codes(path, np.asarray(cloud.fields[name]).reshape(len(cloud.points), -1)[:, 0], name)


def code_name(code: int) -> str:
    """An ASPRS code with its meaning: ``"code 7 (low point (noise))"``."""
    if code == WITHHELD:
        return "withheld (flagged not to be processed)"
    meaning = ASPRS_STANDARD_CLASSES.get(code, "user definable" if code >= 64 else "reserved")
    return f"code {code} ({meaning})"


def label_codes(table: ClassTable | None, codes, n_classes: int | None = None) -> np.ndarray:
    """Class indices (uint8) of ``codes`` through ``table``; a code it does not read (ignored,
    unknown or :data:`~stacklsh.classes.WITHHELD`) gives 255. Without a table, codes below
    ``n_classes`` are the indices."""
    lookup = np.full(MAX_CODE + 2, UNLABELLED, np.uint8)  # the last for WITHHELD (-1), read by no class
    if table is None:
        lookup[: n_classes or 0] = np.arange(n_classes or 0)
    else:
        for index, spec in enumerate(table.classes):
            lookup[list(spec.reads)] = index
    return lookup[np.asarray(codes, np.int64)]


@dataclass(frozen=True)
class FileCodes:
    """One file's point count, how many points carry each code, and the per-point
    attributes it carries (:func:`stacklsh.attributes.carried`)."""

    path: Path
    points: int
    codes: dict[int, int]
    attributes: tuple[str, ...] = ()

    def read_by(self, table: ClassTable | None, n_classes: int | None = None) -> dict[int, int]:
        """The codes of this file that ``table`` reads, with their point counts."""
        classes = label_codes(table, np.array(sorted(self.codes), np.int64), n_classes)
        return {c: n for (c, n), k in zip(sorted(self.codes.items()), classes, strict=True) if k != UNLABELLED}


class LabelledFiles(Sequence):
    """Labelled files as a sequence of clouds, each read on access (the last one kept):
    ``files[i]`` is ``(points, labels, None, fields, reference)``, cloud i's float64 points,
    their class indices through :attr:`table` (set it first), its per-point fields and, for
    a tile, its file's rank references (None for a whole file): the clouds of
    :meth:`~stacklsh.model.StackedLSHClassifier.fit_clouds`.

    A LAS/LAZ file of more than ``tile_points`` points is read in chunks (:meth:`scan`) and,
    once :meth:`split` knows the model's halo, is several clouds: its x-y tiles
    (:class:`trainer.tiled.LasTiles`), each with the points of its halo unlabelled, so memory
    holds one tile whatever the file's size; its tiles carry the fields of
    :attr:`attributes` (set it before :meth:`split`). Use as a context manager: the tiles'
    scratch files live until the block ends.
    """

    def __init__(self, paths, table: ClassTable | None = None, *, tile_points: int = TILE_POINTS):
        self.paths = [Path(p) for p in paths]
        self.table = table
        self.attributes: tuple[str, ...] = ()
        self.tile_points = tile_points
        self._last = None
        self._tiles: dict[int, LasTiles] = {}
        self._scratch = ExitStack()  # the tiles' scratch files
        self._clouds = [(i, None) for i in range(len(self.paths))]  # cloud -> (file, tile)

    def __enter__(self) -> LabelledFiles:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Remove the tiles' scratch files."""
        self._scratch.close()
        self._tiles.clear()
        self._clouds = [(i, None) for i in range(len(self.paths))]

    def __len__(self) -> int:
        return len(self._clouds)

    def name(self, j: int) -> str:
        """What cloud j is called: the file's name, and the tile's place for a tiled file."""
        i, t = self._clouds[j]
        return self.paths[i].name if t is None else f"{self.paths[i].name} tile {t + 1}/{len(self._tiles[i])}"

    def _large(self, i: int) -> int | None:
        """File i's point count when it is a LAS/LAZ file to read in chunks, else None."""
        if self.paths[i].suffix.lower() not in (".las", ".laz"):
            return None
        with LasChunks(self.paths[i]) as chunks:
            return chunks.point_count if chunks.point_count > self.tile_points else None

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray, dict]:
        """File i's points, codes and fields (:func:`read_codes`)."""
        if self._last is None or self._last[0] != i:
            self._last = None  # let the last one go before the next is read
            self._last = (i, *read_codes(self.paths[i]))
        return self._last[1:]

    def __getitem__(self, j):
        if isinstance(j, slice):
            raise TypeError("LabelledFiles are read one file at a time")
        if self.table is None:
            raise ValueError("no class table yet: set LabelledFiles.table")
        i, t = self._clouds[j]
        if t is None:
            points, codes, fields = self.read(i)
            return points, label_codes(self.table, codes), None, fields, None
        tiles = self._tiles[i]
        points, codes, core = tiles.tile(t)
        labels = label_codes(self.table, codes)
        labels[~core] = UNLABELLED  # the halo: features and context only, learned in its own tile
        return points, labels, None, tiles.fields(t), tiles.reference

    def scan(self, on_file=None, spacing: SpacingSample | None = None) -> list[FileCodes]:
        """Every file read once: its point count and codes (a bad file fails here, before
        any training), and its points measured into ``spacing`` when given (a file read in
        chunks on an even share of its x-y columns, :func:`~stacklsh.spacing.column_share`).
        ``on_file(i)`` is called before file i."""
        found = []
        for i, path in enumerate(self.paths):
            if on_file is not None:
                on_file(i)
            if self._large(i) is not None:
                counts, withheld = np.zeros(256, np.int64), 0
                ranges = {}  # the least and greatest value of each attribute's field: whether it varies
                with LasChunks(path) as chunks:
                    # the spacing of a large file, from the points of some of its x-y columns, whole
                    side = column_side(chunks.point_count, chunks.header.mins, chunks.header.maxs)
                    share, columns = SPACING_POINTS / chunks.point_count, []
                    dimensions = set(chunks.header.point_format.dimension_names) & set(fields_read(tuple(ATTRIBUTES)))
                    for _, points in chunks:
                        xyz = chunks.xyz(points)  # NaN coordinates are refused here, as read_codes does
                        if spacing is not None:
                            columns.append(xyz[column_share(xyz, side, share)])
                        codes = las_codes(points)
                        withheld += int((codes == WITHHELD).sum())
                        counts += np.bincount(codes[codes != WITHHELD], minlength=256)
                        widen_ranges(ranges, {name: points[name] for name in dimensions})
                if spacing is not None:
                    spacing.add(np.concatenate(columns), represents=chunks.point_count)
                codes = {int(c): int(counts[c]) for c in np.flatnonzero(counts)} | ({WITHHELD: withheld} if withheld else {})
                found.append(FileCodes(path, int(counts.sum()) + withheld, codes, carried(ranges)))
                continue
            points, codes, fields = self.read(i)
            if spacing is not None:
                spacing.add(points)
            values, counts = np.unique(codes, return_counts=True)
            found.append(FileCodes(path, len(points), {int(c): int(n) for c, n in zip(values, counts, strict=True)}, carried(fields, len(points))))
        return found

    def split(self, halo: float, *, work_dir=None, progress: bool = False) -> None:
        """Tile every LAS/LAZ file of more than ``tile_points`` points with a halo of ``halo``
        metres (a model's :attr:`~stacklsh.model.StackedLSHClassifier.reach`)."""
        self.close()
        clouds = []
        for i, path in enumerate(self.paths):
            if self._large(i) is None:
                clouds.append((i, None))
                continue
            tiles = self._scratch.enter_context(LasTiles(path, halo=halo, tile_points=self.tile_points, work_dir=work_dir, progress=point_progress(progress),
                                                         attributes=self.attributes))
            self._tiles[i] = tiles
            clouds.extend((i, t) for t in range(len(tiles)))
        self._clouds = clouds


def _codes_text(codes: dict[int, int]) -> str:
    return ", ".join(f"{code_name(c)} {n:,} points" for c, n in sorted(codes.items()))


def training_table(scans: list[FileCodes], classes=None) -> ClassTable:
    """The class table of a training run: read from ``classes`` (a YAML or JSON file) when
    given, Oakland's when every file is Oakland raw, else the classes of the codes present
    (:meth:`ClassTable.from_codes`). ValueError naming a file in which the table reads no code,
    or a KITTI scan without ``classes``."""
    if classes is not None:
        table = read_class_table(classes)
    elif all(s.path.suffix.lower() == _OAKLAND_RAW for s in scans):
        table = OAKLAND_TABLE
    elif kitti_scan := next((s for s in scans if s.path.suffix.lower() == ".bin"), None):
        raise ValueError(f"{kitti_scan.path.name}: a SemanticKITTI scan's ids are not ASPRS codes; give --classes with the "
                         "benchmark's semantic-kitti.yaml (its learning_map) or a class table that reads them")
    else:
        for s in scans:
            if not set(s.codes) - {*ASPRS_UNLABELLED, WITHHELD}:
                if not set(s.codes) - {WITHHELD}:
                    raise ValueError(f"{s.path.name}: no labelled point to train on: every point is flagged withheld (not to be processed), "
                                     "and such points are never trained on")
                raise ValueError(f"{s.path.name}: no labelled point to train on: {_codes_text(s.codes)}, and ASPRS 0 and 1 mean not labelled; "
                                 "give --classes with a class table that reads its codes")
        table = ClassTable.from_codes(sorted(set().union(*(s.codes for s in scans))))
    check_read(scans, table, "train on")
    return table


def check_read(scans: list[FileCodes], table: ClassTable | None, what: str, n_classes: int | None = None) -> None:
    """ValueError naming the first file of which ``table`` reads no code."""
    for s in scans:
        if not s.read_by(table, n_classes):
            reads = sorted(c for spec in table.classes for c in spec.reads) if table is not None else list(range(n_classes or 0))
            raise ValueError(f"{s.path.name}: no labelled point to {what}: {_codes_text(s.codes)}; the class table reads codes {reads}")


def unread_note(scans: list[FileCodes], table: ClassTable | None, what: str, n_classes: int | None = None) -> str | None:
    """How many points of which codes the table does not read, over every file: a line for
    the user, or None when it reads every code."""
    unread: dict[int, int] = {}
    for s in scans:
        read = s.read_by(table, n_classes)
        for c, n in s.codes.items():
            if c not in read:
                unread[c] = unread.get(c, 0) + n
    if not unread:
        return None
    total = sum(unread.values())
    files = sum(1 for s in scans if set(s.codes) - set(s.read_by(table, n_classes)))
    return f"{total:,} points in {files} file(s) have codes the class table does not read, {what}: {_codes_text(unread)}"


def class_counts(scans: list[FileCodes], table: ClassTable | None, n_classes: int) -> np.ndarray:
    """Labelled points per class over every file (int64, n_classes)."""
    counts = np.zeros(n_classes, np.int64)
    for s in scans:
        for c, n in s.read_by(table, n_classes).items():
            counts[label_codes(table, [c], n_classes)[0]] += n
    return counts
