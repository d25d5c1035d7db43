"""Point-cloud readers and writers: the only module of the core that touches files.

Every reader returns a :class:`PointCloud` and raises :class:`CloudFormatError` (a
``ValueError``) for anything it cannot read: missing file, wrong column count, a
token that is not a number, NaN/inf coordinates, an empty cloud, a truncated binary
PCD, PLY or LAS. The message names the file, the 1-based line where one applies, and
what was wrong, so that a user can fix the file without a debugger.

Text tables are parsed with ``np.loadtxt``: since NumPy 1.23 it is a C parser
that checks the column count of every line, and on the Oakland files it measured
faster (about 20 ms per 100k-line file) than stripping comments and calling
``np.fromstring``, which cannot tell a short line from a long one. When the fast
path fails, a slow pure-Python scan runs once to find the offending line.

Supported inputs (by suffix, see :func:`read_cloud`):

- ``.xyz_label_conf``: Oakland 3-D raw files, ``x y z label_id confidence``.
- ``.node_features``: the CMU 16-831 homework files, ``x y z node_id node_label f1..f10``.
- ``.pcd``: PCD v0.7, ``DATA ascii`` or ``DATA binary``.
- ``.ply``: PLY ``ascii``, ``binary_little_endian`` or ``binary_big_endian``; the
  ``vertex`` element's x, y, z and an optional integer ``label`` / ``classification``
  / ``class`` property.
- ``.las``, ``.laz``: LAS 1.0-1.4 (laspy; LAZ through lazrs); labels are the
  classification field (raw ASPRS codes).
- ``.npy``: a numeric ``(N, >=3)`` array.

Outputs: :func:`write_las` copies a LAS/LAZ file with the classification field set
from class indices (ASPRS codes of :data:`stacklsh.classes.ASPRS_CODE_OF_CLASS`:
vegetation 5, wire 14, pole 64, ground 2, facade 6); :func:`write_ply` writes a
binary PLY of double x, y, z and a uchar label.

Precision: coordinates are read as float64 and stay so in :attr:`PointCloud.points`.
Georeferenced coordinates (x ~ 1e5..1e6 m) lose decimetres in float32, whose spacing
at 2.4e6 m is 0.25 m; :func:`centred_float32` subtracts a whole-metre centre first,
so that a tile of up to 2 km keeps its coordinates to better than 0.1 mm.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "SUPPORTED_SUFFIXES",
    "CloudFormatError",
    "PointCloud",
    "centred_float32",
    "read_cloud",
    "read_las",
    "read_node_features",
    "read_npy",
    "read_oakland_raw",
    "read_pcd",
    "read_ply",
    "write_las",
    "write_ply",
]

#: File suffixes :func:`read_cloud` understands.
SUPPORTED_SUFFIXES = (".xyz_label_conf", ".node_features", ".pcd", ".ply", ".las", ".laz", ".npy")

_RAW_COLUMNS = ("x", "y", "z", "label", "confidence")
_NODE_COLUMNS = ("x", "y", "z", "node_id", "node_label") + tuple(f"f{i}" for i in range(1, 11))


class CloudFormatError(ValueError):
    """A point-cloud file that cannot be read.

    The message has the form ``"<file name>: line <n>: <what was wrong>"`` (the line
    part only where a line applies).

    Parameters
    ----------
    path : str or os.PathLike
        The file; its name (not its full path) starts the message.
    message : str
        What was wrong.
    line : int, optional
        1-based line number of the problem in the file.

    Attributes
    ----------
    path : str
        The file as given.
    line : int or None
        1-based line number, or None where no single line is at fault.
    """

    def __init__(self, path, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        where = f"line {line}: " if line is not None else ""
        super().__init__(f"{Path(path).name}: {where}{message}")


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A point cloud as read from a file.

    ``eq=False`` because element-wise array comparison has no single truth value;
    compare the arrays explicitly.

    Attributes
    ----------
    points : numpy.ndarray
        float64, shape (N, 3): x, y, z.
    labels : numpy.ndarray or None
        int64, shape (N,): raw label ids as stored in the file, or None when the
        format has no labels.
    fields : dict of str to numpy.ndarray
        Any other per-point columns (first axis N), e.g. ``"confidence"``, ``"rgb"``.
    source : str
        The path the cloud was read from.
    offset : numpy.ndarray
        float64, shape (3,): the origin the file declares for its coordinates (the
        LAS header's x, y, z offset), zeros for formats that declare none. ``points``
        are absolute: the offset is already added. :func:`centred_float32` uses it as
        the centre when it lies close enough to the points.
    """

    points: np.ndarray
    labels: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def centred_float32(self) -> tuple[np.ndarray, np.ndarray]:
        """``(points_f32, offset)``: see :func:`centred_float32`."""
        return centred_float32(self)


# --------------------------------------------------------------------------- precision

#: Largest distance (m) from a declared offset to any point for which that offset is
#: used as the centre: float32 spacing below 1024 is 2**-14 m, a rounding error of at
#: most 0.03 mm.
_F32_SAFE_HALF_EXTENT = 1024.0


def centred_float32(cloud) -> tuple[np.ndarray, np.ndarray]:
    """The points as float32 relative to a whole-metre centre, and that centre.

    float32 has 24 significant bits: at x = 2.4e6 m its spacing is 0.25 m, at 5e6 m
    0.5 m, so casting georeferenced coordinates loses decimetres. Subtracting a centre
    first keeps them: the centre is the cloud's declared :attr:`PointCloud.offset`
    when that is non-zero and within 1024 m of every point on every axis (tiles of a
    survey then share one frame), else the bounding-box midpoint rounded to a whole
    metre. ``points_f32 + offset`` (in float64) then reproduces the input to half the
    float32 spacing at the cloud's half extent: under 0.03 mm for a tile of up to
    2 km, under 1 mm for up to 60 km.

    The classifier's features are translation-invariant, so labels do not depend on
    the centre chosen.

    Parameters
    ----------
    cloud : PointCloud or array_like
        A cloud, or float (N, 3) points (no declared offset).

    Returns
    -------
    points_f32 : numpy.ndarray
        float32, shape (N, 3): ``points - offset``.
    offset : numpy.ndarray
        float64, shape (3,): the centre subtracted, whole metres or the declared offset.

    Examples
    --------
    >>> pts = np.array([[5_000_000.123, 10.0, 1.5], [5_000_100.456, 20.0, 2.5]])
    >>> f32, offset = centred_float32(pts)
    >>> offset.tolist()
    [5000050.0, 15.0, 2.0]
    >>> bool(np.abs(f32 + offset - pts).max() < 1e-5)
    True
    """
    if isinstance(cloud, PointCloud):
        points, declared = cloud.points, np.asarray(cloud.offset, dtype=np.float64)
    else:
        points, declared = np.asarray(cloud, dtype=np.float64), np.zeros(3)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must have shape (N>0, 3), got {points.shape}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    reach = np.maximum(np.abs(lo - declared), np.abs(hi - declared))
    if declared.shape == (3,) and declared.any() and (reach <= _F32_SAFE_HALF_EXTENT).all():
        offset = declared.copy()
    else:
        offset = np.round((lo + hi) / 2.0)
    return (points - offset).astype(np.float32), offset


# --------------------------------------------------------------------------- text tables


def _strip_comment(line: str) -> str:
    """Return ``line`` without a ``#`` comment (as ``np.loadtxt(comments='#')`` does)."""
    cut = line.find("#")
    return line if cut < 0 else line[:cut]


def _read_text(path: Path) -> str:
    """Read a whole file as text for the slow diagnostic scan."""
    # latin-1 maps every byte, so a stray binary byte becomes a bad token we can name.
    return path.read_text(encoding="latin-1")


def _data_lines(text: str, skiprows: int) -> np.ndarray:
    """1-based line numbers of the lines that hold data (not blank, not comment)."""
    lines = text.splitlines()
    return np.array(
        [i + 1 for i in range(skiprows, len(lines)) if _strip_comment(lines[i]).split()],
        dtype=np.int64,
    )


def _locate_bad_line(text: str, columns: Sequence[str], skiprows: int) -> tuple[int, str] | None:
    """Find the first line with the wrong column count or a non-numeric token.

    Slow on purpose (one Python pass over the lines); only called after the fast
    parser failed, to turn its failure into a message that names the line.
    """
    ncols = len(columns)
    names = " ".join(columns) if ncols <= 6 else f"{' '.join(columns[:5])} ..."
    for i, raw in enumerate(text.splitlines()[skiprows:], start=skiprows + 1):
        tokens = _strip_comment(raw).split()
        if not tokens:
            continue
        if len(tokens) != ncols:
            return i, f"expected {ncols} columns ({names}), found {len(tokens)}"
        for j, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                return i, f"column {j + 1} ({columns[j]}): {tok!r} is not a number"
    return None


def _load_table(
    path: Path, columns: Sequence[str], *, skiprows: int = 0, text: str | None = None
) -> np.ndarray:
    """Parse a whitespace-separated numeric table into float64 (N, len(columns)).

    Parameters
    ----------
    path : Path
        The file (named in errors; read unless ``text`` is given).
    columns : sequence of str
        Column names, used for the expected count and in messages.
    skiprows : int
        Lines to skip first (a PCD header); line numbers stay those of the file.
    text : str, optional
        The file's content, when the caller has already read it.
    """
    src = io.StringIO(text) if text is not None else path
    try:
        with warnings.catch_warnings():
            # An empty table only warns in numpy; we raise our own error below.
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(
                src, dtype=np.float64, comments="#", ndmin=2, skiprows=skiprows, encoding="latin-1"
            )
    except OSError as exc:
        raise CloudFormatError(path, f"cannot read file ({exc.strerror or exc})") from None
    except ValueError as exc:
        text = _read_text(path) if text is None else text
        found = _locate_bad_line(text, columns, skiprows)
        if found is None:  # the C parser refused something float() accepts
            raise CloudFormatError(path, f"cannot parse numbers: {exc}") from None
        raise CloudFormatError(path, found[1], line=found[0]) from None
    if table.shape[0] == 0:
        raise CloudFormatError(path, "no points (the file is empty or holds only comments)")
    if table.shape[1] != len(columns):  # every line has the same wrong count
        text = _read_text(path) if text is None else text
        line, what = _locate_bad_line(text, columns, skiprows)
        raise CloudFormatError(path, what, line=line)
    return table


def _check_points(path: Path, points: np.ndarray, line_of_row) -> None:
    """Raise for NaN/inf coordinates, naming the line of the first bad point.

    ``line_of_row`` maps a row index to its 1-based file line (or None); it is
    only called on the error path, where it may be slow.
    """
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        row = int(np.argmin(finite))
        raise CloudFormatError(
            path,
            f"coordinate is not finite ({', '.join(str(v) for v in points[row])}); "
            f"{int((~finite).sum())} such point(s) in the file",
            line=line_of_row(row),
        )


def _integral_column(path: Path, table: np.ndarray, col: int, name: str, line_of_row) -> np.ndarray:
    """Return ``table[:, col]`` as int64, raising if any value is not an integer."""
    values = table[:, col]
    bad = ~np.isfinite(values) | (values != np.round(values))
    if bad.any():
        row = int(np.argmax(bad))
        raise CloudFormatError(
            path, f"{name} must be an integer, found {values[row].item()!r}", line=line_of_row(row)
        )
    return values.astype(np.int64)


def _text_line_mapper(path: Path, skiprows: int = 0, text: str | None = None):
    """Return a lazy row -> file line mapping for error messages."""

    def line_of_row(row: int) -> int | None:
        lines = _data_lines(_read_text(path) if text is None else text, skiprows)
        return int(lines[row]) if row < len(lines) else None

    return line_of_row


def _as_path(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise CloudFormatError(p, "no such file")
    if p.is_dir():
        raise CloudFormatError(p, "is a directory, not a point-cloud file")
    return p


# --------------------------------------------------------------------------- readers


def read_oakland_raw(path) -> PointCloud:
    """Read an Oakland 3-D raw file (``x y z label_id confidence`` per line).

    Lines starting with ``#`` are skipped wherever they occur; trailing spaces are
    allowed.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.xyz_label_conf`` file.

    Returns
    -------
    PointCloud
        ``labels`` are the raw label ids (int64); ``fields["confidence"]`` (float64).

    Raises
    ------
    CloudFormatError
        Missing file, a line without exactly 5 numbers, a non-integer label,
        non-finite coordinates, or no points at all.
    """
    path = _as_path(path)
    table = _load_table(path, _RAW_COLUMNS)
    line_of_row = _text_line_mapper(path)
    points = np.ascontiguousarray(table[:, :3])
    _check_points(path, points, line_of_row)
    labels = _integral_column(path, table, 3, "label_id", line_of_row)
    return PointCloud(
        points=points,
        labels=labels,
        fields={"confidence": np.ascontiguousarray(table[:, 4])},
        source=str(path),
    )


def read_node_features(path) -> PointCloud:
    """Read a CMU 16-831 homework file (``x y z node_id node_label f1..f10``).

    The three header lines (``# date``, blank, ``# format: ...``) are comments and
    are skipped like any ``#`` line.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.node_features`` file.

    Returns
    -------
    PointCloud
        ``labels`` = node_label (int64, the homework ids 1004/1100/1103/1200/1400);
        ``fields["node_id"]`` (int64) and ``fields["features"]`` (float64, (N, 10)).

    Raises
    ------
    CloudFormatError
        As for :func:`read_oakland_raw`, with 15 columns per line.
    """
    path = _as_path(path)
    table = _load_table(path, _NODE_COLUMNS)
    line_of_row = _text_line_mapper(path)
    points = np.ascontiguousarray(table[:, :3])
    _check_points(path, points, line_of_row)
    node_id = _integral_column(path, table, 3, "node_id", line_of_row)
    labels = _integral_column(path, table, 4, "node_label", line_of_row)
    return PointCloud(
        points=points,
        labels=labels,
        fields={"node_id": node_id, "features": np.ascontiguousarray(table[:, 5:])},
        source=str(path),
    )


# --------------------------------------------------------------------------- PCD

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PCD_TYPES = {("F", 4), ("F", 8)} | {(k, s) for k in "IU" for s in (1, 2, 4, 8)}
_PCD_KIND = {"F": "f", "I": "i", "U": "u"}


def _parse_pcd_header(path: Path, data: bytes) -> tuple[dict, int, int]:
    """Parse a PCD header.

    Returns
    -------
    header : dict
        Keyword -> list of str values.
    n_lines : int
        Number of header lines, the DATA line included.
    body_start : int
        Byte offset of the first byte after the DATA line.
    """
    header: dict[str, list[str]] = {}
    pos, line_no = 0, 0
    while True:
        if pos >= len(data):
            raise CloudFormatError(path, "PCD header has no DATA line")
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        line_no += 1
        line = data[pos:end].decode("latin-1").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "COLUMNS":  # PCD v0.5 spelling of FIELDS
            key = "FIELDS"
        if key not in _PCD_KEYS:
            raise CloudFormatError(
                path, f"unexpected PCD header line {line[:40]!r} (expected one of {', '.join(_PCD_KEYS)})",
                line=line_no,
            )
        header[key] = values
        header.setdefault("_lines", {})[key] = line_no
        if key == "DATA":
            return header, line_no, min(pos, len(data))


def _pcd_layout(path: Path, header: dict) -> tuple[list[str], list[str], list[int], list[int], int]:
    """Check FIELDS/SIZE/TYPE/COUNT/POINTS; return names, types, sizes, counts, n_points."""
    lines = header["_lines"]
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise CloudFormatError(path, f"PCD header has no {key} line")
    names = header["FIELDS"]
    n = len(names)
    types = [t.upper() for t in header["TYPE"]]
    try:
        sizes = [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * n)]
    except ValueError:
        raise CloudFormatError(path, "SIZE and COUNT must be integers") from None
    for key, vals in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(vals) != n:
            raise CloudFormatError(
                path, f"{key} has {len(vals)} entries but FIELDS has {n}", line=lines.get(key)
            )
    for name, t, s, c in zip(names, types, sizes, counts):
        if (t, s) not in _PCD_TYPES:
            raise CloudFormatError(
                path, f"field {name!r}: unsupported TYPE {t} with SIZE {s}", line=lines["TYPE"]
            )
        if c < 1:
            raise CloudFormatError(path, f"field {name!r}: COUNT must be >= 1", line=lines.get("COUNT"))
    for axis in "xyz":
        if axis not in names:
            raise CloudFormatError(path, f"PCD has no {axis!r} field (FIELDS {' '.join(names)})",
                                   line=lines["FIELDS"])
        if counts[names.index(axis)] != 1:
            raise CloudFormatError(path, f"field {axis!r} must have COUNT 1", line=lines.get("COUNT"))
    try:
        width = int(header["WIDTH"][0]) if "WIDTH" in header else None
        height = int(header["HEIGHT"][0]) if "HEIGHT" in header else 1
        n_points = int(header["POINTS"][0]) if "POINTS" in header else None
    except (ValueError, IndexError):
        raise CloudFormatError(path, "WIDTH, HEIGHT and POINTS must be integers") from None
    if n_points is None:
        if width is None:
            raise CloudFormatError(path, "PCD header has neither POINTS nor WIDTH")
        n_points = width * height
    elif width is not None and width * height != n_points:
        raise CloudFormatError(
            path, f"WIDTH*HEIGHT = {width}*{height} does not match POINTS {n_points}",
            line=lines["POINTS"],
        )
    if n_points <= 0:
        raise CloudFormatError(path, "no points (POINTS is 0)", line=lines.get("POINTS"))
    return names, types, sizes, counts, n_points


def _decode_ascii_rgb(values: np.ndarray) -> np.ndarray:
    """Packed colour from ascii PCD numbers: an integer as is, else the float32 bits."""
    values = np.asarray(values, dtype=np.float64)
    as_int = (values == np.floor(values)) & (values >= 0) & (values < 2**24)
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range floats only feed `bits`
        bits = values.astype(np.float32).view(np.uint32)
    return np.where(as_int, np.where(as_int, values, 0).astype(np.uint32), bits)


def read_pcd(path) -> PointCloud:
    """Read a PCD v0.7 file with ``DATA ascii`` or ``DATA binary``.

    Binary data is little-endian, one packed record per point laid out as
    FIELDS/SIZE/TYPE/COUNT say. A field named ``rgb`` holds a packed colour and is
    decoded to uint32 in ``fields["rgb"]``: in binary files the float32 bits are
    the colour; in ascii files an integral value below 2**24 (e.g. ``65280``) is
    the colour itself, anything else is a float whose bits are the colour. Fields
    named ``_`` (padding) are dropped; all other fields go to ``fields`` by name,
    with their declared dtype, shape (N,) or (N, COUNT).

    Parameters
    ----------
    path : str or os.PathLike
        A ``.pcd`` file.

    Returns
    -------
    PointCloud
        ``labels`` is None.

    Raises
    ------
    CloudFormatError
        Malformed header, wrong column count or non-numeric token (ascii),
        truncated data (binary), ``DATA binary_compressed``, non-finite
        coordinates, or no points.
    """
    path = _as_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CloudFormatError(path, f"cannot read file ({exc.strerror or exc})") from None
    header, n_header_lines, body_start = _parse_pcd_header(path, data)
    names, types, sizes, counts, n_points = _pcd_layout(path, header)
    kind = (header["DATA"] or [""])[0].lower()
    data_line = header["_lines"]["DATA"]

    # Padding fields may repeat the name "_"; give them unique names to build a dtype.
    col_names = [f"_pad{i}" if nm == "_" else nm for i, nm in enumerate(names)]
    dtype = np.dtype(
        [
            (nm, f"<{_PCD_KIND[t]}{s}", (c,) if c > 1 else ())
            for nm, t, s, c in zip(col_names, types, sizes, counts)
        ]
    )

    if kind == "ascii":
        text = data.decode("latin-1")
        # One column name per scalar so messages can say which column is bad.
        columns = [nm if c == 1 else f"{nm}[{k}]" for nm, c in zip(col_names, counts) for k in range(c)]
        table = _load_table(path, columns, skiprows=n_header_lines, text=text)
        if table.shape[0] != n_points:
            raise CloudFormatError(
                path, f"header says POINTS {n_points} but the file holds {table.shape[0]} data lines"
            )
        line_of_row = _text_line_mapper(path, n_header_lines, text)
        starts = np.cumsum([0] + counts[:-1])
        record_cols = {}
        rgb = None
        for nm, t, st, c in zip(col_names, types, starts, counts):
            values = table[:, st] if c == 1 else table[:, st : st + c]
            if nm in ("x", "y", "z"):
                # Keep the parsed float64: casting "221.12" through float32 would lose digits.
                record_cols[nm] = np.ascontiguousarray(values)
            elif nm == "rgb" and c == 1:
                rgb = _decode_ascii_rgb(values) if t == "F" else values.astype(np.uint32)
            else:
                fractional = (values != np.round(values)).reshape(len(values), -1).any(axis=1)
                if t != "F" and fractional.any():
                    row = int(np.argmax(fractional))
                    raise CloudFormatError(path, f"field {nm!r} is declared TYPE {t} but holds a non-integer",
                                           line=line_of_row(row))
                record_cols[nm] = values.astype(dtype[nm].base)
    elif kind == "binary":
        body = memoryview(data)[body_start:]
        need = n_points * dtype.itemsize
        if len(body) < need:
            raise CloudFormatError(
                path,
                f"binary data truncated: POINTS {n_points} x {dtype.itemsize} bytes = {need} bytes "
                f"expected after the DATA line, found {len(body)}",
            )
        records = np.frombuffer(body, dtype=dtype, count=n_points)
        line_of_row = lambda row: None  # noqa: E731 - binary data has no lines
        rgb = None
        if "rgb" in col_names and counts[col_names.index("rgb")] == 1:
            raw = records["rgb"]
            # A float rgb stores the colour in its bit pattern; an integer one is the colour.
            rgb = raw.astype("<f4").view(np.uint32) if raw.dtype.kind == "f" else raw.astype(np.uint32)
            rgb = np.ascontiguousarray(rgb)
        record_cols = {
            nm: np.ascontiguousarray(records[nm]) for nm in col_names if nm != "rgb" or rgb is None
        }
    elif kind == "binary_compressed":
        raise CloudFormatError(path, "DATA binary_compressed is not supported (save as ascii or binary)",
                               line=data_line)
    else:
        raise CloudFormatError(path, f"unknown DATA kind {kind!r} (expected ascii or binary)", line=data_line)

    points = np.column_stack([record_cols[a].astype(np.float64) for a in "xyz"])
    _check_points(path, points, line_of_row)
    fields = {
        nm: arr for nm, arr in record_cols.items() if nm not in ("x", "y", "z") and not nm.startswith("_pad")
    }
    if rgb is not None:
        fields["rgb"] = rgb
    return PointCloud(points=points, labels=None, fields=fields, source=str(path))


# --------------------------------------------------------------------------- npy


def read_npy(path) -> PointCloud:
    """Read a numeric ``.npy`` array of shape (N, 3) or (N, k>3).

    Parameters
    ----------
    path : str or os.PathLike
        A ``.npy`` file (loaded with ``allow_pickle=False``).

    Returns
    -------
    PointCloud
        The first three columns as float64 points; further columns, if any, as
        float64 ``fields["extra"]`` of shape (N, k-3). ``labels`` is None.

    Raises
    ------
    CloudFormatError
        Not a plain numeric .npy array, wrong shape, non-finite coordinates, or no points.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     f = pathlib.Path(tmp) / "c.npy"
    ...     np.save(f, np.arange(8.0).reshape(2, 4))
    ...     cloud = read_npy(f)
    >>> cloud.points.shape, cloud.fields["extra"].ravel().tolist()
    ((2, 3), [3.0, 7.0])
    """
    path = _as_path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise CloudFormatError(path, f"not a readable .npy array ({exc})") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive renamed .npy
        arr.close()
        raise CloudFormatError(path, "holds an .npz archive, not a single array")
    if arr.dtype.kind not in "fiu":
        raise CloudFormatError(path, f"array dtype must be real numeric, found {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise CloudFormatError(path, f"array must have shape (N, 3) or (N, k>3), found {arr.shape}")
    if arr.shape[0] == 0:
        raise CloudFormatError(path, "no points (the array has 0 rows)")
    points = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    _check_points(path, points, lambda row: None)
    fields = {"extra": np.ascontiguousarray(arr[:, 3:], dtype=np.float64)} if arr.shape[1] > 3 else {}
    return PointCloud(points=points, labels=None, fields=fields, source=str(path))


# --------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
#: Vertex properties taken as labels, in order of preference.
_PLY_LABEL_NAMES = ("label", "classification", "class")


@dataclass
class _PlyElement:
    name: str
    count: int
    line: int
    #: (name, numpy type code, list count type code or None)
    props: list = field(default_factory=list)

    def has_lists(self) -> bool:
        return any(lt is not None for _, _, lt in self.props)


def _ply_type(path: Path, name: str, line: int) -> str:
    code = _PLY_TYPES.get(name)
    if code is None:
        raise CloudFormatError(
            path, f"unknown PLY property type {name!r} (expected one of {', '.join(_PLY_TYPES)})", line=line
        )
    return code


def _parse_ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int, int]:
    """Parse a PLY header.

    Returns
    -------
    fmt : str
        ``ascii``, ``binary_little_endian`` or ``binary_big_endian``.
    elements : list of _PlyElement
        In file order.
    n_lines : int
        Header lines, ``end_header`` included.
    body_start : int
        Byte offset of the first byte after the ``end_header`` line.
    """
    if not data.startswith(b"ply") or data[3:4] not in (b"\n", b"\r"):
        raise CloudFormatError(path, "not a PLY file (it does not start with a 'ply' line)", line=1)
    fmt = None
    elements: list[_PlyElement] = []
    pos, line_no = 0, 0
    while True:
        if pos >= len(data):
            raise CloudFormatError(path, "PLY header has no end_header line")
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        line_no += 1
        line = data[pos:end].decode("latin-1").strip()
        pos = end + 1
        if line_no == 1 or not line:
            continue
        key, *values = line.split()
        if key in ("comment", "obj_info"):
            continue
        if key == "end_header":
            break
        if key == "format":
            if len(values) != 2 or values[0] not in _PLY_FORMATS:
                raise CloudFormatError(
                    path, f"bad PLY format line {line!r} (expected 'format ascii|binary_little_endian|"
                    "binary_big_endian 1.0')", line=line_no,
                )
            fmt = values[0]
        elif key == "element":
            if len(values) != 2 or not values[1].isdigit():
                raise CloudFormatError(path, f"bad PLY element line {line!r} (expected 'element NAME COUNT')",
                                       line=line_no)
            elements.append(_PlyElement(values[0], int(values[1]), line_no))
        elif key == "property":
            if not elements:
                raise CloudFormatError(path, "PLY property before any element line", line=line_no)
            if len(values) == 4 and values[0] == "list":
                prop = (values[3], _ply_type(path, values[2], line_no), _ply_type(path, values[1], line_no))
            elif len(values) == 2:
                prop = (values[1], _ply_type(path, values[0], line_no), None)
            else:
                raise CloudFormatError(
                    path, f"bad PLY property line {line!r} (expected 'property TYPE NAME' or "
                    "'property list COUNT_TYPE TYPE NAME')", line=line_no,
                )
            if prop[2] is not None and prop[2][0] == "f":
                raise CloudFormatError(path, f"PLY list property {prop[0]!r}: count type must be an integer",
                                       line=line_no)
            if any(prop[0] == other for other, _, _ in elements[-1].props):
                raise CloudFormatError(path, f"PLY element {elements[-1].name!r} has property {prop[0]!r} twice",
                                       line=line_no)
            elements[-1].props.append(prop)
        else:
            raise CloudFormatError(path, f"unexpected PLY header line {line[:40]!r}", line=line_no)
    if fmt is None:
        raise CloudFormatError(path, "PLY header has no format line")
    return fmt, elements, line_no, min(pos, len(data))


def _skip_ply_lists(path: Path, body: memoryview, pos: int, element: _PlyElement, endian: str) -> int:
    """Byte offset after a binary element with list properties (one Python step a value)."""
    for _ in range(element.count):
        for _name, code, count_code in element.props:
            size = np.dtype(code).itemsize
            if count_code is not None:
                csize = np.dtype(count_code).itemsize
                if pos + csize > len(body):
                    pos = len(body) + 1
                    break
                n = int(np.frombuffer(body, dtype=endian + count_code, count=1, offset=pos)[0])
                pos += csize
                size *= n
            pos += size
        if pos > len(body):
            raise CloudFormatError(
                path, f"binary data truncated inside element {element.name!r} (before the vertices)"
            )
    return pos


def read_ply(path) -> PointCloud:
    """Read the vertices of a PLY file (ascii, binary little or big endian).

    Only the ``vertex`` element is read; other elements (faces, edges) are skipped
    wherever they stand. Its ``x``, ``y``, ``z`` may be of any numeric type (float,
    double or integer) and are returned as float64. The first of the integer
    properties ``label``, ``classification``, ``class`` that is present becomes
    ``labels`` (a float property is accepted when every value is integral); every
    other vertex property (``red``, ``intensity``, ...) goes to ``fields`` by name
    with its declared type in native byte order.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.ply`` file.

    Returns
    -------
    PointCloud
        ``labels`` as int64, or None when the vertices have no label property.

    Raises
    ------
    CloudFormatError
        Not a PLY file, a malformed header (no format, unknown type, no vertex
        element, no x/y/z), list properties in the vertex element, wrong column
        count or non-numeric token (ascii), truncated data (binary), a non-integer
        label, non-finite coordinates, or no points.
    """
    path = _as_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CloudFormatError(path, f"cannot read file ({exc.strerror or exc})") from None
    fmt, elements, n_header_lines, body_start = _parse_ply_header(path, data)
    index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if index is None:
        raise CloudFormatError(path, "PLY header has no 'element vertex' line")
    vertex = elements[index]
    names = [name for name, _, _ in vertex.props]
    for axis in "xyz":
        if axis not in names:
            raise CloudFormatError(path, f"PLY vertex element has no {axis!r} property ({' '.join(names)})",
                                   line=vertex.line)
    if vertex.has_lists():
        raise CloudFormatError(path, "list properties in the vertex element are not supported", line=vertex.line)
    if vertex.count == 0:
        raise CloudFormatError(path, "no points (element vertex 0)", line=vertex.line)
    n = vertex.count

    if fmt == "ascii":
        text = data.decode("latin-1")
        # One element record a line: the vertices follow the records of earlier elements.
        first = n_header_lines + sum(e.count for e in elements[:index])
        lines = text.splitlines(keepends=True)
        section = "".join(lines[: first + n])
        table = _load_table(path, names, skiprows=first, text=section)
        if table.shape[0] != n:
            raise CloudFormatError(path, f"header says element vertex {n} but the file holds {table.shape[0]} "
                                   "vertex lines")
        line_of_row = _text_line_mapper(path, first, section)
        columns = {}
        for col, (name, code, _) in enumerate(vertex.props):
            if name in ("x", "y", "z"):
                columns[name] = table[:, col]  # keep the parsed float64: no float32 rounding
            elif code[0] == "f":
                columns[name] = table[:, col].astype(code)
            else:
                values = _integral_column(path, table, col, name, line_of_row)
                info = np.iinfo(code)
                outside = (values < info.min) | (values > info.max)
                if outside.any():
                    row = int(np.argmax(outside))
                    raise CloudFormatError(
                        path, f"{name} = {values[row]} does not fit its declared type {info.dtype}",
                        line=line_of_row(row),
                    )
                columns[name] = values.astype(code)
    else:
        endian = _PLY_FORMATS[fmt]
        body = memoryview(data)[body_start:]
        pos = 0
        for element in elements[:index]:
            if element.has_lists():
                pos = _skip_ply_lists(path, body, pos, element, endian)
            else:
                pos += element.count * sum(np.dtype(code).itemsize for _, code, _ in element.props)
        dtype = np.dtype([(name, endian + code) for name, code, _ in vertex.props])
        need = n * dtype.itemsize
        if len(body) - pos < need:
            raise CloudFormatError(
                path,
                f"binary data truncated: element vertex {n} x {dtype.itemsize} bytes = {need} bytes expected"
                f"{f' after {pos} bytes of earlier elements' if pos else ''}, found {max(len(body) - pos, 0)}",
            )
        records = np.frombuffer(body, dtype=dtype, count=n, offset=pos)
        columns = {name: records[name].astype(np.dtype(code)) for name, code, _ in vertex.props}
        line_of_row = lambda row: None  # binary data has no lines

    points = np.column_stack([columns[a].astype(np.float64) for a in "xyz"])
    _check_points(path, points, line_of_row)
    label_name = next((nm for nm in _PLY_LABEL_NAMES if nm in columns), None)
    labels = None
    if label_name is not None:
        values = columns[label_name]
        if values.dtype.kind == "f":
            bad = ~np.isfinite(values) | (values != np.round(values))
            if bad.any():
                row = int(np.argmax(bad))
                raise CloudFormatError(path, f"{label_name} must be an integer, found {values[row].item()!r}",
                                       line=line_of_row(row))
        labels = values.astype(np.int64)
    fields = {nm: np.ascontiguousarray(v) for nm, v in columns.items() if nm not in ("x", "y", "z", label_name)}
    return PointCloud(points=points, labels=labels, fields=fields, source=str(path))


def write_ply(path, points, labels) -> None:
    """Write points and their class indices as a binary little-endian PLY.

    One ``vertex`` element of ``double x, y, z`` and ``uchar label``; the header's
    comments name the classes of :data:`stacklsh.classes.OAKLAND_CLASSES`.
    :func:`read_ply` reads it back exactly.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.ply`` file to write (replaced atomically).
    points : array_like
        float (N, 3), written as float64, e.g. ``PointCloud.points``.
    labels : array_like
        N integers in [0, 255], e.g. ``model.predict(...)``.

    Raises
    ------
    ValueError
        Points not (N, 3), labels not N integers in [0, 255].
    """
    from stacklsh.classes import OAKLAND_CLASSES

    points = np.asarray(points)
    labels = np.asarray(labels)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    labels = _check_labels(labels, len(points))
    records = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("label", "u1")])
    for i, axis in enumerate("xyz"):
        records[axis] = points[:, i]
    records["label"] = labels
    classes = ", ".join(f"{i} {name}" for i, name in enumerate(OAKLAND_CLASSES))
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by stacklsh\n"
        f"comment label: {classes}\nelement vertex {len(points)}\n"
        "property double x\nproperty double y\nproperty double z\nproperty uchar label\nend_header\n"
    )
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as out:
        out.write(header.encode("ascii"))
        out.write(records.tobytes())
    tmp.replace(path)


def _check_labels(labels: np.ndarray, n: int) -> np.ndarray:
    """Labels as uint8 after checking their shape, type and range."""
    if labels.shape != (n,):
        raise ValueError(f"labels must have shape ({n},) (one per point), got {labels.shape}")
    if n and (labels.dtype.kind not in "iu" or labels.min() < 0 or labels.max() > 255):
        raise ValueError("labels must be integers in [0, 255]")
    return labels.astype(np.uint8)


# --------------------------------------------------------------------------- LAS / LAZ

#: Point dimensions :func:`read_las` copies to ``fields`` when the point format has them.
_LAS_FIELDS = (
    "intensity", "return_number", "number_of_returns", "scan_angle", "scan_angle_rank",
    "user_data", "point_source_id", "gps_time", "red", "green", "blue", "nir",
)


def _read_las_data(path: Path):
    """The whole file as a ``laspy.LasData``, every failure a CloudFormatError."""
    import laspy

    try:
        # a corrupt LAZ stream raises lazrs' own error through laspy
        from lazrs import LazrsError as lazrs_error
    except ImportError:  # without lazrs, laspy reports LAZ input as a LazError
        lazrs_error = laspy.errors.LazError
    try:
        with laspy.open(path) as reader:
            las = reader.read()
    except (laspy.errors.LazError, lazrs_error) as exc:
        raise CloudFormatError(path, f"cannot decompress the LAZ points ({exc})") from None
    except (laspy.errors.LaspyException, ValueError, OSError, EOFError) as exc:
        raise CloudFormatError(path, f"not a readable LAS/LAZ file ({exc})") from None
    declared, found = int(las.header.point_count), len(las.points)
    if found != declared:  # laspy reads a file cut at a record boundary without a word
        raise CloudFormatError(path, f"point data truncated: the header says {declared} points, the file holds {found}")
    if found == 0:
        raise CloudFormatError(path, "no points (the header's point count is 0)")
    return las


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
    path = _as_path(path)
    las = _read_las_data(path)
    points = np.column_stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                              np.asarray(las.z, dtype=np.float64)])
    _check_points(path, points, lambda row: None)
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


def write_las(path, source, labels) -> None:
    """Write a LAS/LAZ file's points back with their classification set from class indices.

    The source file is read again and written whole: every point record, the header
    (version, point format, scales, offsets, bounds, system and software ids), the
    VLRs (CRS included) and EVLRs are kept; only the classification field changes,
    to the ASPRS code of each point's class (:data:`stacklsh.classes.ASPRS_CODE_OF_CLASS`:
    vegetation 5, wire 14, pole 64, ground 2, facade 6). The output is LAZ when
    ``path`` ends in ``.laz``, whatever the source was.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.las`` or ``.laz`` file to write (replaced atomically).
    source : str, os.PathLike or PointCloud
        The LAS/LAZ file the points came from, or a cloud read from one (its
        ``source``).
    labels : array_like
        One class index (0..4, of :data:`stacklsh.classes.OAKLAND_CLASSES`) per
        point of the source, in file order, e.g. ``model.predict(...)``.

    Raises
    ------
    CloudFormatError
        The source is not a readable LAS/LAZ file, or it has point format 0-5
        (classification in 5 bits, 0-31) and some label is a pole (code 64).
    ValueError
        Not one label per source point, or a label that is no class index.
    """
    from stacklsh.classes import ASPRS_CODE_OF_CLASS, OAKLAND_CLASSES

    src = Path(source.source if isinstance(source, PointCloud) else source)
    if src.suffix.lower() not in (".las", ".laz"):
        raise CloudFormatError(src, "LAS output needs a LAS/LAZ source file to copy the points and header from")
    las = _read_las_data(_as_path(src))
    labels = np.asarray(labels)
    if labels.shape != (len(las.points),):
        raise ValueError(f"{src.name} has {len(las.points)} points but {labels.shape} labels were given")
    if labels.dtype.kind not in "iu" or labels.min() < 0 or labels.max() >= len(ASPRS_CODE_OF_CLASS):
        raise ValueError(f"labels must be class indices 0..{len(ASPRS_CODE_OF_CLASS) - 1} ({', '.join(OAKLAND_CLASSES)})")
    codes = np.asarray(ASPRS_CODE_OF_CLASS, dtype=np.uint8)[labels]
    fmt = las.point_format.id
    if fmt < 6 and codes.max() > 31:
        too_big = sorted({int(c) for c in codes[codes > 31]})
        what = ", ".join(f"{OAKLAND_CLASSES[ASPRS_CODE_OF_CLASS.index(c)]} ({c})" for c in too_big)
        raise CloudFormatError(
            src,
            f"LAS point format {fmt} keeps the classification in 5 bits (0-31) and cannot hold the code of "
            f"{what}, given to {int((codes > 31).sum())} points; write .ply or .npy instead, or convert the "
            "file to point format 6-10 (LAS 1.4) first",
        )
    las.classification = codes
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as out:
            las.write(out, do_compress=path.suffix.lower() == ".laz")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------- dispatch

_READERS = {
    ".xyz_label_conf": read_oakland_raw,
    ".node_features": read_node_features,
    ".pcd": read_pcd,
    ".ply": read_ply,
    ".las": read_las,
    ".laz": read_las,
    ".npy": read_npy,
}


def read_cloud(path) -> PointCloud:
    """Read a point cloud, choosing the reader by the file's suffix.

    Parameters
    ----------
    path : str or os.PathLike
        A file whose suffix is one of :data:`SUPPORTED_SUFFIXES` (case-insensitive).

    Returns
    -------
    PointCloud

    Raises
    ------
    CloudFormatError
        For an unknown suffix, or whatever the chosen reader rejects.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    reader = _READERS.get(suffix)
    if reader is None:
        raise CloudFormatError(
            path, f"unknown suffix {suffix or '(none)'!r}; supported: {', '.join(SUPPORTED_SUFFIXES)}"
        )
    return reader(path)


def save_model(model, path) -> None:
    """Write a fitted model as a msgpack snapshot (see :mod:`stacklsh.snapshot`)."""
    from stacklsh.snapshot import model_to_bytes

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(model_to_bytes(model))
    tmp.replace(path)  # atomic: a crash never leaves half a model


def load_model(path):
    """A fitted model from a snapshot file; its ``predict(points)`` labels a whole cloud."""
    from stacklsh.snapshot import SnapshotError, model_from_bytes

    path = _as_path(path)
    try:
        return model_from_bytes(path.read_bytes())
    except SnapshotError as exc:
        raise SnapshotError(f"{path.name}: {exc}") from None
