"""LAS and LAZ files (laspy; LAZ through lazrs): read, and write back with new classes."""

from __future__ import annotations

import logging
import os
import struct
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from stacklsh.classes import OAKLAND_TABLE, UNLABELLED, WITHHELD
from stacklsh.io.common import CloudFormatError, PointCloud, TooManyPoints, as_path, check_points, no_line
from stacklsh.io.files import atomic_writer

#: Point dimensions :func:`read_las` copies to ``fields`` when the point format has them.
_LAS_FIELDS = (
    "intensity", "return_number", "number_of_returns", "scan_angle", "scan_angle_rank",
    "user_data", "point_source_id", "gps_time", "red", "green", "blue", "nir",
)


def _lazrs_error():
    import laspy

    try:  # a corrupt LAZ stream raises lazrs' own error through laspy
        from lazrs import LazrsError
    except ImportError:  # without lazrs, laspy reports LAZ input as a LazError
        return laspy.errors.LazError
    return LazrsError


#: what laspy raises, beside its own errors, on a file whose header or records are not what
#: they say (a header cut inside a field gives struct.error; a count past a table, IndexError)
PARSER_FAULTS = (ValueError, OSError, EOFError, struct.error, IndexError, KeyError, OverflowError)

#: the most bytes of points a chunk of :class:`LasChunks` reads at once
CHUNK_BYTES = 256 << 20

#: how a written file's header text (system identifier, generating software, VLR
#: descriptions) takes characters ASCII lacks, which a file read may carry: replaced with "?",
#: not a failure to write the labelled file
HEADER_TEXT_ERRORS = "replace"

#: LASzip's default chunk of points
_LASZIP_CHUNK = 50_000
#: bytes of a VLR's header and of an EVLR's (LAS 1.4): what each of the records a header counts takes at least
_VLR_HEADER_BYTES, _EVLR_HEADER_BYTES = 54, 60


def _check_record_counts(path: Path, source=None) -> None:
    """CloudFormatError for a LAS header of a version other than 1.0 to 1.4, whose counts of
    VLRs or EVLRs cannot fit in the file, or an EVLR whose length runs past its end. laspy
    reads as many records as the header says, on past the end of the file, so a count that
    lies (4 billion records) would hold the reader for hours; and it reads an EVLR's length
    at once (2**60 bytes: a MemoryError)."""
    try:
        head, size = _read_at(path, source, 0, 375), _size(path, source)
    except OSError:
        return  # laspy names the fault
    if len(head) < 104 or head[:4] != b"LASF":
        return  # not a LAS header: laspy says so
    if head[24] != 1 or head[25] > 4:  # laspy reads other versions as far as it can, and cannot write them back
        raise CloudFormatError(path, f"LAS version {head[24]}.{head[25]}: LAS 1.0 to 1.4 are read")
    header_size = int.from_bytes(head[94:96], "little")
    point_data = int.from_bytes(head[96:100], "little")
    n_vlrs = int.from_bytes(head[100:104], "little")
    room = max(min(point_data, size) - header_size, 0)  # the VLRs lie between the header and the points, in the file
    if n_vlrs * _VLR_HEADER_BYTES > room:
        raise CloudFormatError(path, f"the header counts {n_vlrs:,} VLRs, and {room:,} bytes lie between the header ({header_size} bytes) "
                                     f"and the point data (at byte {point_data:,} of {size:,}): not a readable LAS/LAZ file")
    if head[24:26] >= b"\x01\x04" and len(head) >= 247:  # LAS 1.4: extended VLRs at the end
        evlr_start = int.from_bytes(head[235:243], "little")
        n_evlrs = int.from_bytes(head[243:247], "little")
        if n_evlrs and n_evlrs * _EVLR_HEADER_BYTES > max(size - evlr_start, 0):
            raise CloudFormatError(path, f"the header counts {n_evlrs:,} extended VLRs from byte {evlr_start:,}, and the file has "
                                         f"{size:,} bytes: not a readable LAS/LAZ file")
        at = evlr_start
        for i in range(n_evlrs):  # each EVLR's length (8 bytes, read whole by laspy) within the file
            length = int.from_bytes(_read_at(path, source, at + 20, 8), "little")
            if at + _EVLR_HEADER_BYTES + length > size:
                raise CloudFormatError(path, f"extended VLR {i + 1} of {n_evlrs} at byte {at:,} says it holds {length:,} bytes, and the file "
                                             f"has {size:,}: not a readable LAS/LAZ file")
            at += _EVLR_HEADER_BYTES + length


class _SaidByUs(logging.Filter):
    """Drops laspy's reader's error lines while this thread reads through it here: laspy logs
    an error (a LAZ backend that cannot read the file, points cut short) and then raises it or
    hands back what it read, and the readers here turn either into a CloudFormatError that
    names the file. The line would only repeat it, and a client uploading broken files could
    fill a gateway's log with them."""

    local = threading.local()

    def filter(self, record: logging.LogRecord) -> bool:
        return not getattr(self.local, "reading", False)


_SAID_BY_US = _SaidByUs()
logging.getLogger("laspy.lasreader").addFilter(_SAID_BY_US)


@contextmanager
def _reading():
    """Within: laspy's reader logs nothing from this thread (:class:`_SaidByUs`)."""
    before = getattr(_SAID_BY_US.local, "reading", False)
    _SAID_BY_US.local.reading = True
    try:
        yield
    finally:
        _SAID_BY_US.local.reading = before


def _read_las_data(path: Path, source=None, *, max_points: int | None = None):
    """The whole file as a ``laspy.LasData``, every failure a CloudFormatError.

    ``source`` (a binary file object) is read in place of ``path``, which then only names
    it in messages; ``max_points`` refuses a larger header point count before any point is read.
    """
    import laspy

    lazrs_error = _lazrs_error()
    _check_record_counts(path, source)
    try:
        with _reading(), laspy.open(path if source is None else source, closefd=source is None) as reader:
            declared = int(reader.header.point_count)
            if max_points is not None and declared > max_points:
                raise TooManyPoints(path, declared, max_points)
            _check_point_count(path, source, reader.header)
            las = reader.read()
    except (laspy.errors.LazError, lazrs_error) as exc:
        raise CloudFormatError(path, f"cannot decompress the LAZ points ({exc})") from None
    except (laspy.errors.LaspyException, *PARSER_FAULTS) as exc:
        if isinstance(exc, CloudFormatError):
            raise
        raise CloudFormatError(path, f"not a readable LAS/LAZ file ({exc})") from None
    declared, found = int(las.header.point_count), len(las.points)
    if found != declared:  # laspy reads a file cut at a record boundary without a word
        raise CloudFormatError(path, f"point data truncated: the header says {declared} points, the file holds {found}")
    if found == 0:
        raise CloudFormatError(path, "no points (the header's point count is 0)")
    return las


#: the most bytes of points a byte of LAZ unpacks to, far above what LASzip reaches (5-10 on
#: real surveys): a header claiming more is a point count that lies
LAZ_MOST_RATIO = 1000


def _size(path: Path, source) -> int:
    """Bytes of the file (or of ``source``, whose position is kept: laspy reads on from it)."""
    if source is None:
        return path.stat().st_size
    at = source.tell()
    size = source.seek(0, 2)
    source.seek(at)
    return size


def _read_at(path: Path, source, offset: int, n: int) -> bytes:
    """``n`` bytes at ``offset`` of the file (or of ``source``, whose position is kept)."""
    if source is None:
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(n)
    at = source.tell()
    source.seek(offset)
    data = source.read(n)
    source.seek(at)
    return data


#: LASzip's chunk size of a file of variable chunks (its chunk table says where each ends)
_VARIABLE_CHUNKS = 0xFFFFFFFF


def _check_laz_tables(path: Path, source, header, size: int) -> None:
    """CloudFormatError for a LAZ file whose chunk table cannot be its own (an offset outside
    the file, more chunks than it has points or bytes), or whose fixed chunk size is over
    its point count and LASzip's default. lazrs allocates the table its header counts before
    it reads a chunk, so a count that lies (4 billion chunks, 64 GB) aborts the process,
    which no ``except`` can catch; and its seek takes time in proportion to the chunk size
    (20 s at 450 million points a chunk)."""
    laszip = next((v for v in header.vlrs if getattr(v, "record_id", None) == 22204 and getattr(v, "user_id", "") == "laszip encoded"), None)
    if laszip is not None and len(laszip.record_data) >= 16:
        chunk_size = int.from_bytes(laszip.record_data[12:16], "little")
        if chunk_size != _VARIABLE_CHUNKS and chunk_size > max(int(header.point_count), _LASZIP_CHUNK):
            raise CloudFormatError(path, f"a corrupt LAZ file: its chunks of {chunk_size:,} points are larger than its {int(header.point_count):,} points")
    start = int(header.offset_to_point_data)
    table_at = int.from_bytes(_read_at(path, source, start, 8), "little", signed=True)
    if table_at == -1:  # written as a stream: the table's offset is the file's last 8 bytes
        table_at = int.from_bytes(_read_at(path, source, size - 8, 8), "little", signed=True) if size >= 8 else -1
    if table_at > size - 8:
        raise CloudFormatError(path, f"LAZ truncated or corrupt: its chunk table lies at byte {table_at:,}, past the end of the file ({size:,} bytes)")
    if table_at < start + 8:
        raise CloudFormatError(path, f"a corrupt LAZ file: its chunk table's offset ({table_at:,}) lies before its point data (byte {start + 8:,})")
    table = _read_at(path, source, table_at, 8)
    chunks = int.from_bytes(table[4:8], "little")
    if chunks > max(1, min(int(header.point_count), size)):
        raise CloudFormatError(path, f"the LAZ chunk table counts {chunks:,} chunks, more than the file's {int(header.point_count):,} points "
                                     f"or {size:,} bytes: a corrupt LAZ file")


def _check_point_count(path: Path, source, header, *, whole: bool = True) -> None:
    """CloudFormatError, before any point is read, when the header's point count cannot be
    the file's: uncompressed point data that ends before it; LAZ whose chunk table or chunk
    size cannot be its own (:func:`_check_laz_tables`), or that would unpack over
    :data:`LAZ_MOST_RATIO` times its size; and, ``whole`` (the file read at once), points
    that would not fit in this machine's memory (laspy allocates them all at once: a count
    that lies would take the memory)."""
    declared, each = int(header.point_count), header.point_format.size
    size = _size(path, source)
    points_bytes = declared * each
    if not header.are_points_compressed:
        need = int(header.offset_to_point_data) + points_bytes
        if size < need:
            raise CloudFormatError(path, f"point data truncated: the header says {declared} points ({need:,} bytes with the header), the file has {size:,} bytes")
        return
    _check_laz_tables(path, source, header, size)
    if points_bytes > LAZ_MOST_RATIO * size:
        raise CloudFormatError(path, f"the header says {declared:,} points ({points_bytes:,} bytes unpacked) in {size:,} bytes of LAZ, "
                                     f"over {LAZ_MOST_RATIO} times its size: a point count that cannot be the file's")
    memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    if whole and points_bytes > memory:
        raise CloudFormatError(path, f"the header says {declared:,} points ({points_bytes / 2**30:.1f} GiB unpacked), more than this machine's "
                                     f"memory ({memory / 2**30:.1f} GiB) holds at once: read it in tiles (stacklsh classify and stacklsh train do)")


def withheld_flags(points) -> np.ndarray | None:
    """Which points of a LAS record (a ``laspy.LasData`` or a chunk of :class:`LasChunks`) are
    flagged withheld (ASPRS: not to be processed, synonymous with deleted), bool; None where
    none is."""
    if "withheld" not in points.point_format.dimension_names:
        return None
    flags = np.asarray(points.withheld).astype(bool)
    return flags if flags.any() else None


def las_codes(points) -> np.ndarray:
    """The code of every point of a LAS record (int64): its classification, and
    :data:`~stacklsh.classes.WITHHELD` (which no class reads) where it is flagged withheld,
    so that such a point is neither learned nor scored."""
    codes = np.asarray(points.classification).astype(np.int64)
    flags = withheld_flags(points)
    if flags is not None:
        codes[flags] = WITHHELD
    return codes


def _cloud_of_las(path: Path, las) -> PointCloud:
    with np.errstate(over="ignore", invalid="ignore"):  # a scale that overflows gives inf, refused just below
        points = np.column_stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                                  np.asarray(las.z, dtype=np.float64)])
    check_points(path, points, no_line)
    present = set(las.point_format.dimension_names)
    names = [nm for nm in _LAS_FIELDS if nm in present] + list(las.point_format.extra_dimension_names)
    fields = {nm: np.array(las[nm]) for nm in names}
    return PointCloud(
        points=points,
        labels=las_codes(las),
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
        int64; 0-31 in point formats 0-5, 0-255 in 6-10), -1 (:data:`~stacklsh.classes.WITHHELD`)
        for a point flagged withheld; ``offset``: the header's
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


def write_las(path, source, labels, *, table=None, point_format: int | None = None, chunk_points: int = 1_000_000, on_chunk=None) -> int | None:
    """Write a LAS/LAZ file's points back with their classification set from class indices.

    The source file is read again in chunks and written as it goes: every point record, the
    header (version, scales, offsets, system and software ids), the VLRs (CRS included) and
    EVLRs are kept; only the classification field changes, to the code each point's class
    writes in ``table`` (a :class:`~stacklsh.classes.ClassTable`; default Oakland's:
    vegetation 5, wire 14, pole 64, ground 2, facade 6); a point flagged withheld (ASPRS: not
    to be processed) keeps its own. Where the point format (0-5, codes
    0-31) cannot hold a code written, the file moves to the LAS 1.4 format of
    :data:`WIDE_POINT_FORMAT` that carries the same fields, or to ``point_format`` when given.
    The output is LAZ when ``path`` ends in ``.laz``, whatever the source was.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.las`` or ``.laz`` file to write (replaced atomically).
    source : str, os.PathLike or PointCloud
        The LAS/LAZ file the points came from, or a cloud read from one (its ``source``).
    labels : array_like
        One class index of ``table`` per point of the source, in file order, e.g.
        ``model.predict(...)``, or 255 (not labelled: written as the table writes it, and a
        withheld point's classification kept); read a chunk at a time (a ``numpy.memmap``
        of a file stays on disk).
    table : ClassTable, optional
        The model's classes (``model.classes_table()``); default Oakland's.
    point_format : int, optional
        The output's point format (0-10); by default the source's, or its LAS 1.4 counterpart.
    on_chunk : callable, optional
        Called with the number of points of each chunk written (a progress bar's ``update``).

    Returns
    -------
    int or None
        The point format moved to, None when the source's is kept.

    Raises
    ------
    CloudFormatError
        The source is not a readable LAS/LAZ file.
    ValueError
        Not one label per source point, a label that is no class index, or a
        ``point_format`` that cannot hold the codes.
    """
    table = OAKLAND_TABLE if table is None else table
    src = Path(source.source if isinstance(source, PointCloud) else source)
    if src.suffix.lower() not in (".las", ".laz"):
        raise CloudFormatError(src, "LAS output needs a LAS/LAZ source file to copy the points and header from")
    with LasChunks(src, chunk_points) as chunks:
        labels = _class_indices(src, labels, chunks.point_count, table)
        present = np.zeros(UNLABELLED + 1, np.int64)  # indices below len(table), and 255
        for start in range(0, len(labels), chunk_points):
            present += np.bincount(labels[start : start + chunk_points], minlength=UNLABELLED + 1)
        fmt = wide_point_format(chunks.header.point_format.id, table.codes_of(np.flatnonzero(present)), point_format)
        with LasChunkWriter(path, chunks.header, point_format=fmt) as writer:
            for start, points in chunks:
                writer.write(points, table.codes_of(labels[start : start + len(points)]))
                if on_chunk is not None:
                    on_chunk(len(points))
    return fmt if writer.moved else None


def _class_indices(src: Path, labels, n: int, table) -> np.ndarray:
    labels = np.asarray(labels)  # a memmap's view, not a copy
    if labels.shape != (n,):
        raise ValueError(f"{src.name} has {n} points but {labels.shape} labels were given")
    if labels.dtype.kind not in "iu" or labels.min() < 0 or (labels.max() >= len(table) and np.any((labels >= len(table)) & (labels != UNLABELLED))):
        raise ValueError(f"labels must be class indices 0..{len(table) - 1} ({', '.join(table.names)}), or {UNLABELLED} (not labelled)")
    return labels


def _kept_where_withheld(points, codes) -> np.ndarray:
    # a point flagged withheld is not to be processed: its classification is written as it was
    flags = withheld_flags(points)
    if flags is None:
        return codes
    codes = np.array(codes, copy=True)
    codes[flags] = np.asarray(points.classification)[flags]
    return codes


#: The point format of LAS 1.4 (classification 0-255) that carries what each of 0-5 does.
WIDE_POINT_FORMAT = {0: 6, 1: 6, 2: 7, 3: 7, 4: 9, 5: 10}


def _with_classes(src: Path, las, labels, *, table=None):
    """``las`` with its classification set to the codes ``table`` writes for ``labels``
    (class indices; Oakland's table by default), moved to the :data:`WIDE_POINT_FORMAT` of
    its point format where a code does not fit in 5 bits (a new LasData; else ``las``
    itself, changed in place)."""
    import laspy

    table = OAKLAND_TABLE if table is None else table
    codes = _kept_where_withheld(las, table.codes_of(_class_indices(src, labels, len(las.points), table)))
    fmt = wide_point_format(las.point_format.id, codes)
    if fmt != las.point_format.id:
        las = laspy.convert(las, point_format_id=fmt)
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
    point's class (in ``table``, default Oakland's; a withheld point keeps its own); LAZ when the input was. Where the point format (0-5) cannot hold a code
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
    CloudFormatError
        A file laspy read and cannot write as it came.
    """
    import io

    before = las.point_format.id
    las = _with_classes(Path(name), las, labels, table=table)
    import laspy

    out = io.BytesIO()
    # as LasData.write writes it, with the header's text written as it can be
    try:
        with laspy.LasWriter(out, las.header, do_compress=bool(las.header.are_points_compressed), closefd=False, encoding_errors=HEADER_TEXT_ERRORS) as writer:
            writer.write_points(las.points)
            if las.header.version.minor >= 4 and las.evlrs is not None:
                writer.write_evlrs(las.evlrs)
    except (laspy.errors.LaspyException, *PARSER_FAULTS) as exc:  # a header laspy read and cannot write
        raise CloudFormatError(Path(name), f"read, but cannot be written back as it came ({exc})") from None
    after = las.point_format.id
    return out.getvalue(), (after if after != before else None)


# --------------------------------------------------------------------------- in chunks

def _laz_backends():
    import laspy

    # lazrs on every core where it is there: LAZ decoding is the costliest part of reading
    return (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs)


class LasChunks:
    """A LAS/LAZ file read in chunks of at most ``chunk_points`` points, every failure a
    :class:`CloudFormatError` naming the file and the points that could not be read.

    ``header`` is the file's (``laspy.LasHeader``: point format, scales, offsets, VLRs and
    EVLRs); iterating gives ``(start, points)``, ``points`` a ``laspy.ScaleAwarePointRecord``
    of the points ``start`` to ``start + len(points)``. Use as a context manager, or
    :meth:`close`.
    """

    def __init__(self, path, chunk_points: int = 1_000_000):
        import laspy

        if chunk_points < 1:
            raise ValueError(f"chunk_points must be positive, got {chunk_points}")
        self.path = as_path(path)
        self.chunk_points = int(chunk_points)
        _check_record_counts(self.path)
        try:
            with _reading():
                self._reader = laspy.open(self.path, laz_backend=_laz_backends())
        except (laspy.errors.LaspyException, *PARSER_FAULTS) as exc:
            raise CloudFormatError(self.path, f"not a readable LAS/LAZ file ({exc})") from None
        self.header = self._reader.header
        self.point_count = int(self.header.point_count)
        try:
            _check_point_count(self.path, None, self.header, whole=False)
        except CloudFormatError:
            self.close()
            raise
        # a chunk of at most CHUNK_BYTES: the record length is the header's word (up to 64 kB a point)
        self.chunk_points = max(1, min(self.chunk_points, CHUNK_BYTES // max(1, self.header.point_format.size)))
        if self.point_count == 0:
            self.close()
            raise CloudFormatError(self.path, "no points (the header's point count is 0)")

    def __enter__(self) -> LasChunks:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._reader.close()

    def __iter__(self):
        import laspy

        start = 0
        while start < self.point_count:
            want = min(self.chunk_points, self.point_count - start)
            try:
                with _reading():
                    if start == 0:  # a second pass starts over (LAZ: this reads the chunk table)
                        self._reader.seek(0)
                    points = self._reader.read_points(want)
            except (laspy.errors.LazError, _lazrs_error()) as exc:
                raise CloudFormatError(self.path, f"cannot decompress the LAZ points {start:,} to {start + want:,} ({exc})") from None
            except (laspy.errors.LaspyException, *PARSER_FAULTS) as exc:
                raise CloudFormatError(self.path, f"cannot read the points {start:,} to {start + want:,} ({exc})") from None
            if len(points) < want:
                raise CloudFormatError(
                    self.path, f"point data truncated: the header says {self.point_count:,} points, the file holds {start + len(points):,}")
            yield start, points
            start += len(points)

    def xyz(self, points) -> np.ndarray:
        """The scaled coordinates of a chunk, float64 (n, 3); CloudFormatError for NaN/inf."""
        with np.errstate(over="ignore", invalid="ignore"):  # a scale that overflows gives inf, refused just below
            xyz = np.column_stack([np.asarray(points.x, np.float64), np.asarray(points.y, np.float64), np.asarray(points.z, np.float64)])
        check_points(self.path, xyz, no_line)
        return xyz


def wide_point_format(point_format: int, codes, requested: int | None = None) -> int:
    """The point format to write ``codes`` (ASPRS, the classes of one file) in: ``requested``
    when given (ValueError if it cannot hold them), else ``point_format`` where every code
    fits, else its LAS 1.4 counterpart (:data:`WIDE_POINT_FORMAT`), which holds 0-255; ValueError
    for a code over 255, which no point format holds."""
    codes = np.asarray(codes)
    top = int(codes.max()) if codes.size else 0
    if top > 255:  # a class table of SemanticKITTI's raw ids may write them
        raise ValueError(f"a LAS classification holds codes 0-255 and the model's class table writes code {top}; write .ply, .npy or .label")
    if requested is not None:
        if not 0 <= requested <= 10:
            raise ValueError(f"--point-format must be 0-10, got {requested}")
        if requested < 6 and top > 31:
            raise ValueError(f"point format {requested} keeps the classification in 5 bits (0-31) and cannot hold code {top}; choose 6-10")
        return requested
    if point_format < 6 and top > 31:
        return WIDE_POINT_FORMAT[point_format]
    return point_format


class LasChunkWriter:
    """A LAS/LAZ file written chunk by chunk as a copy of a source header: scales, offsets,
    VLRs, EVLRs, system and software ids kept, the point format moved to ``point_format`` when
    given (every dimension the two formats share carried over). The file replaces ``path``
    only when the block ends without an error (:func:`~stacklsh.io.files.atomic_writer`);
    LAZ when ``path`` ends in ``.laz``."""

    def __init__(self, path, header, *, point_format: int | None = None):
        self.path = Path(path)
        self.source_header = header
        self.point_format = header.point_format.id if point_format is None else int(point_format)
        self.moved = self.point_format != header.point_format.id

    def __enter__(self) -> LasChunkWriter:
        import copy

        import laspy
        from laspy.header import Version
        from laspy.point import dims

        header = copy.deepcopy(self.source_header)
        if self.moved:
            version = max(str(header.version), dims.preferred_file_version_for_point_format(self.point_format))
            fmt = laspy.PointFormat(self.point_format)
            fmt.dimensions.extend(self.source_header.point_format.extra_dimensions)
            header.set_version_and_point_format(Version.from_str(version), fmt)
        self.header = header
        self._atomic = atomic_writer(self.path)
        out = self._atomic.__enter__()
        try:
            self._writer = laspy.open(out, mode="w", header=header, closefd=False, do_compress=self.path.suffix.lower() == ".laz",
                                      laz_backend=_laz_backends(), encoding_errors=HEADER_TEXT_ERRORS)
        except BaseException:
            self._atomic.__exit__(*sys.exc_info())
            raise
        return self

    def write(self, points, codes) -> None:
        """Write a chunk of source points (``LasChunks``) with their classification set to
        ``codes``, but where a point is flagged withheld (not to be processed): it keeps its own."""
        from laspy import PackedPointRecord

        codes = _kept_where_withheld(points, codes)
        if self.moved:
            points = PackedPointRecord.from_point_record(points, self.header.point_format)
        points.classification = np.asarray(codes, np.uint8)
        self._writer.write_points(points)

    def __exit__(self, kind, value, tb) -> None:
        try:
            if kind is None:
                evlrs = getattr(self.source_header, "evlrs", None)
                if evlrs and self.header.version.minor >= 4:
                    self._writer.write_evlrs(evlrs)
            self._writer.close()
        except BaseException:
            self._atomic.__exit__(*sys.exc_info())
            raise
        self._atomic.__exit__(kind, value, tb)
