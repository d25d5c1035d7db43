"""LAS and LAZ files (laspy; LAZ through lazrs): read, and write back with new classes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stacklsh.io.common import CloudFormatError, PointCloud, TooManyPoints, as_path, check_points
from stacklsh.io.files import atomic_writer

#: Point dimensions :func:`read_las` copies to ``fields`` when the point format has them.
_LAS_FIELDS = (
    "intensity", "return_number", "number_of_returns", "scan_angle", "scan_angle_rank",
    "user_data", "point_source_id", "gps_time", "red", "green", "blue", "nir",
)


def _read_las_data(path: Path, source=None, *, max_points: int | None = None):
    """The whole file as a ``laspy.LasData``, every failure a CloudFormatError.

    ``source`` (a binary file object) is read in place of ``path``, which then only names
    it in messages; ``max_points`` refuses a larger header point count before any point is read.
    """
    import laspy

    try:
        # a corrupt LAZ stream raises lazrs' own error through laspy
        from lazrs import LazrsError as lazrs_error
    except ImportError:  # without lazrs, laspy reports LAZ input as a LazError
        lazrs_error = laspy.errors.LazError
    try:
        with laspy.open(path if source is None else source, closefd=source is None) as reader:
            declared = int(reader.header.point_count)
            if max_points is not None and declared > max_points:
                raise TooManyPoints(path, declared, max_points)
            try:
                las = reader.read()
            except (laspy.errors.LaspyException, ValueError, EOFError):
                _raise_if_cut(path, source, reader.header)
                raise
    except (laspy.errors.LazError, lazrs_error) as exc:
        raise CloudFormatError(path, f"cannot decompress the LAZ points ({exc})") from None
    except (laspy.errors.LaspyException, ValueError, OSError, EOFError) as exc:
        if isinstance(exc, CloudFormatError):
            raise
        raise CloudFormatError(path, f"not a readable LAS/LAZ file ({exc})") from None
    declared, found = int(las.header.point_count), len(las.points)
    if found != declared:  # laspy reads a file cut at a record boundary without a word
        raise CloudFormatError(path, f"point data truncated: the header says {declared} points, the file holds {found}")
    if found == 0:
        raise CloudFormatError(path, "no points (the header's point count is 0)")
    return las


def _raise_if_cut(path: Path, source, header) -> None:
    """CloudFormatError when uncompressed point data ends before the header's point count."""
    if header.are_points_compressed:
        return
    size = path.stat().st_size if source is None else source.seek(0, 2)
    need = int(header.offset_to_point_data) + int(header.point_count) * header.point_format.size
    if size < need:
        raise CloudFormatError(
            path, f"point data truncated: the header says {int(header.point_count)} points "
            f"({need:,} bytes with the header), the file has {size:,} bytes")


def _cloud_of_las(path: Path, las) -> PointCloud:
    points = np.column_stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                              np.asarray(las.z, dtype=np.float64)])
    check_points(path, points, lambda row: None)
    present = set(las.point_format.dimension_names)
    names = [nm for nm in _LAS_FIELDS if nm in present] + list(las.point_format.extra_dimension_names)
    fields = {nm: np.array(las[nm]) for nm in names}
    return PointCloud(
        points=points,
        labels=np.asarray(las.classification).astype(np.int64),
        fields=fields,
        source=str(path),
        offset=np.asarray(las.header.offsets, dtype=np.float64).copy(),
    )


def read_las(path) -> PointCloud:
    """Read a LAS or LAZ file (LAS 1.0-1.4, any point format; LAZ through lazrs).

    Parameters
    ----------
    path : str or os.PathLike
        A ``.las`` or ``.laz`` file.

    Returns
    -------
    PointCloud
        ``points``: the scaled coordinates (integer record x scale + offset) in
        float64; ``labels``: the classification field as stored (raw ASPRS codes,
        int64; 0-31 in point formats 0-5, 0-255 in 6-10); ``offset``: the header's
        x, y, z offset; ``fields``: those of ``intensity``, ``return_number``,
        ``number_of_returns``, ``scan_angle`` / ``scan_angle_rank``, ``user_data``,
        ``point_source_id``, ``gps_time``, ``red``, ``green``, ``blue``, ``nir`` that
        the point format has, and any extra-bytes dimensions, by name.

    Raises
    ------
    CloudFormatError
        Missing file, not a LAS/LAZ file, point data shorter than the header's point
        count, LAZ that cannot be decompressed, or no points.
    """
    path = as_path(path)
    return _cloud_of_las(path, _read_las_data(path))


def write_las(path, source, labels, *, table=None) -> None:
    """Write a LAS/LAZ file's points back with their classification set from class indices.

    The source file is read again and written whole: every point record, the header
    (version, point format, scales, offsets, bounds, system and software ids), the
    VLRs (CRS included) and EVLRs are kept; only the classification field changes,
    to the code each point's class writes in ``table`` (a :class:`~stacklsh.classes.ClassTable`;
    default Oakland's: vegetation 5, wire 14, pole 64, ground 2, facade 6). The output is LAZ when
    ``path`` ends in ``.laz``, whatever the source was.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.las`` or ``.laz`` file to write (replaced atomically).
    source : str, os.PathLike or PointCloud
        The LAS/LAZ file the points came from, or a cloud read from one (its
        ``source``).
    labels : array_like
        One class index of ``table`` per point of the source, in file order, e.g.
        ``model.predict(...)``.
    table : ClassTable, optional
        The model's classes (``model.classes_table()``); default Oakland's.

    Raises
    ------
    CloudFormatError
        The source is not a readable LAS/LAZ file, or it has point format 0-5
        (classification in 5 bits, 0-31) and some label is a pole (code 64).
    ValueError
        Not one label per source point, or a label that is no class index.
    """
    src = Path(source.source if isinstance(source, PointCloud) else source)
    if src.suffix.lower() not in (".las", ".laz"):
        raise CloudFormatError(src, "LAS output needs a LAS/LAZ source file to copy the points and header from")
    las = _with_classes(src, _read_las_data(as_path(src)), labels, convert=False, table=table)
    with atomic_writer(path) as out:
        las.write(out, do_compress=Path(path).suffix.lower() == ".laz")


#: The point format of LAS 1.4 (classification 0-255) that carries what each of 0-5 does.
WIDE_POINT_FORMAT = {0: 6, 1: 6, 2: 7, 3: 7, 4: 9, 5: 10}


def _with_classes(src: Path, las, labels, *, convert: bool, table=None):
    """``las`` with its classification set to the codes ``table`` writes for ``labels``
    (class indices; Oakland's table by default), moved to the :data:`WIDE_POINT_FORMAT` of
    its point format when ``convert`` and a code does not fit in 5 bits (a new LasData;
    else ``las`` itself, changed in place)."""
    from stacklsh.classes import OAKLAND_TABLE

    table = OAKLAND_TABLE if table is None else table
    labels = np.asarray(labels)
    if labels.shape != (len(las.points),):
        raise ValueError(f"{src.name} has {len(las.points)} points but {labels.shape} labels were given")
    if labels.dtype.kind not in "iu" or labels.min() < 0 or labels.max() >= len(table):
        raise ValueError(f"labels must be class indices 0..{len(table) - 1} ({', '.join(table.names)})")
    codes = table.codes_of(labels)
    fmt = las.point_format.id
    if fmt < 6 and codes.max() > 31:
        if convert:
            import laspy

            las = laspy.convert(las, point_format_id=WIDE_POINT_FORMAT[fmt])
        else:
            too_big = sorted({int(c) for c in codes[codes > 31]})
            what = ", ".join(f"{table.names[table.writes.index(c)]} ({c})" for c in too_big)
            raise CloudFormatError(
                src,
                f"LAS point format {fmt} keeps the classification in 5 bits (0-31) and cannot hold the code of "
                f"{what}, given to {int((codes > 31).sum())} points; write .ply or .npy instead, or convert the "
                "file to point format 6-10 (LAS 1.4) first",
            )
    las.classification = codes
    return las


def read_las_bytes(data: bytes, name: str = "cloud.las", *, max_points: int | None = None):
    """Read a LAS or LAZ file held in memory, as :func:`read_las` reads one on disk.

    Parameters
    ----------
    data : bytes-like
        The whole file.
    name : str
        What messages call it.
    max_points : int, optional
        Refuse (:class:`TooManyPoints`) a header point count above this, before reading points.

    Returns
    -------
    cloud : PointCloud
        As :func:`read_las` returns it (``source`` is ``name``).
    las : laspy.LasData
        The file itself, for :func:`las_bytes_with_classes`.

    Raises
    ------
    CloudFormatError
        As :func:`read_las` (and :class:`TooManyPoints`).
    """
    import io

    las = _read_las_data(Path(name), io.BytesIO(data), max_points=max_points)
    return _cloud_of_las(Path(name), las), las


def las_bytes_with_classes(las, labels, *, name: str = "cloud.las", table=None) -> tuple[bytes, int | None]:
    """The file of ``las`` (from :func:`read_las_bytes`) with its classification set, as bytes.

    As :func:`write_las`: every point record, the header, scales, offsets, VLRs (CRS
    included) and EVLRs kept, only the classification set to the ASPRS code of each
    point's class (in ``table``, default Oakland's); LAZ when the input was. Where the point format (0-5) cannot hold a code
    (pole, 64), the file moves to the matching LAS 1.4 format of :data:`WIDE_POINT_FORMAT`
    (3 to 7, ...), every other field carried over.

    Returns
    -------
    data : bytes
        The file.
    moved_to : int or None
        The new point format id, None when the point format is kept.

    Raises
    ------
    ValueError
        Not one label per point, or a label that is no class index.
    """
    import io

    before = las.point_format.id
    las = _with_classes(Path(name), las, labels, convert=True, table=table)
    out = io.BytesIO()
    las.write(out, do_compress=bool(las.header.are_points_compressed))
    after = las.point_format.id
    return out.getvalue(), (after if after != before else None)
