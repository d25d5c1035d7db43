"""PCD v0.7 files, ``DATA ascii``, ``DATA binary`` or ``DATA binary_compressed``."""

from __future__ import annotations

import struct
from pathlib import Path

import lzf
import numpy as np

from stacklsh.io.common import CloudFormatError, PointCloud, TooManyPoints, as_path, checked_labels, no_line, points_with_returns
from stacklsh.io.text import load_table, text_line_mapper

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PCD_TYPES = {("F", 4), ("F", 8)} | {(k, s) for k in "IU" for s in (1, 2, 4, 8)}
_PCD_KIND = {"F": "f", "I": "i", "U": "u"}
#: The most bytes LZF gives back for each compressed byte: a back-reference of 3 bytes copies
#: at most 264 (liblzf's longest match), so a header that needs more from a body lies.
_LZF_MAX_EXPANSION = 88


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


def _binary_columns(path: Path, body: memoryview, dtype: np.dtype, n_points: int) -> dict:
    """The fields of a ``DATA binary`` body (one packed record a point), by name."""
    need = n_points * dtype.itemsize
    if len(body) < need:
        raise CloudFormatError(
            path,
            f"binary data truncated: POINTS {n_points} x {dtype.itemsize} bytes = {need} bytes "
            f"expected after the DATA line, found {len(body)}",
        )
    records = np.frombuffer(body, dtype=dtype, count=n_points)
    return {nm: records[nm] for nm in dtype.names}


def _compressed_columns(path: Path, body: memoryview, names: list[str], dtype: np.dtype, n_points: int) -> dict:
    """The fields of a ``DATA binary_compressed`` body, by name, as arrays of N rows.

    The body is two little-endian uint32 (the compressed and the uncompressed size), then
    that many LZF-compressed bytes: each field's values of every point in turn, in FIELDS
    order; padding fields (``_``) are not stored, as PCL writes and reads them. Every size
    is checked against the header before anything is decompressed, so a lying header
    costs no more memory than the body could hold.
    """
    stored = [(nm, dtype[i]) for i, nm in enumerate(names) if nm != "_"]
    need = n_points * sum(field.itemsize for _nm, field in stored)
    if len(body) < 8:
        raise CloudFormatError(
            path, f"binary_compressed data truncated: 8 bytes of sizes expected after the DATA line, found {len(body)}"
        )
    compressed_size, uncompressed_size = struct.unpack_from("<II", body)
    if uncompressed_size != need:
        raise CloudFormatError(
            path,
            f"binary_compressed data says it holds {uncompressed_size} bytes, but POINTS {n_points} x "
            f"{need // n_points} bytes (the fields other than _) = {need}",
        )
    if compressed_size > len(body) - 8:
        raise CloudFormatError(
            path,
            f"binary_compressed data truncated: {compressed_size} compressed bytes expected after the sizes, "
            f"found {len(body) - 8}",
        )
    if need > compressed_size * _LZF_MAX_EXPANSION:
        raise CloudFormatError(
            path, f"binary_compressed data: {compressed_size} compressed bytes cannot hold {need} (LZF gives back "
            f"at most {_LZF_MAX_EXPANSION} bytes a byte)",
        )
    try:
        raw = lzf.decompress(bytes(body[8 : 8 + compressed_size]), need)  # None where it would give back more
    except ValueError:  # liblzf's "error in compressed data"
        raw = None
    if raw is None or len(raw) != need:
        raise CloudFormatError(
            path, f"binary_compressed data is corrupt: its {compressed_size} compressed bytes do not decompress "
            f"to the {need} bytes the header needs",
        )
    columns, at = {}, 0
    for nm, field in stored:
        # a field of COUNT c comes as (N, c); copied, so writable as the binary fields are
        columns[nm] = np.frombuffer(raw, dtype=field, count=n_points, offset=at).copy()
        at += n_points * field.itemsize
    return columns


def read_pcd(path) -> PointCloud:
    """Read a PCD v0.7 file with ``DATA ascii``, ``DATA binary`` or ``DATA binary_compressed``.

    Binary data is little-endian, one packed record per point laid out as
    FIELDS/SIZE/TYPE/COUNT say; compressed data (what PCL saves by default) is the
    same values LZF-compressed, field by field (each field's values of every point
    in turn, padding fields not stored). A field named ``rgb`` holds a packed colour
    and is decoded to uint32 in ``fields["rgb"]``: in binary files the float32 bits
    are the colour; in ascii files an integral value below 2**24 (e.g. ``65280``) is
    the colour itself, anything else is a float whose bits are the colour. Its channels,
    as PCL packs them (0x00RRGGBB), also go to ``fields["red"]``, ``["green"]`` and
    ``["blue"]`` (uint8), unless the file has fields of those names. Fields
    named ``_`` (padding) are dropped; all other fields go to ``fields`` by name,
    with their declared dtype, shape (N,) or (N, COUNT). A row whose x, y and z are all
    NaN (PCL's invalid point: an organised cloud's pixel without a return) is no point:
    it is left out, and ``rows`` gives the file's row of each point read.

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
        truncated data (binary), truncated or corrupt LZF data or sizes that do
        not match the header (binary_compressed), an infinite or partly NaN
        coordinate, or no points.
    """
    path = as_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CloudFormatError(path, f"cannot read file ({exc.strerror or exc})") from None
    return _read_pcd_data(path, data)


def read_pcd_bytes(data: bytes, name: str = "cloud.pcd", *, max_points: int | None = None) -> PointCloud:
    """Read a PCD file held in memory, as :func:`read_pcd` reads one on disk (``source`` is
    ``name``, which names it in messages); ``max_points`` refuses (:class:`TooManyPoints`)
    a larger point count before the points are read."""
    return _read_pcd_data(Path(name), bytes(data), max_points=max_points)


def _read_pcd_data(path: Path, data: bytes, *, max_points: int | None = None) -> PointCloud:
    header, n_header_lines, body_start = _parse_pcd_header(path, data)
    names, types, sizes, counts, n_points = _pcd_layout(path, header)
    if max_points is not None and n_points > max_points:
        raise TooManyPoints(path, n_points, max_points)
    kind = (header["DATA"] or [""])[0].lower()
    data_line = header["_lines"]["DATA"]

    # Padding fields may repeat the name "_"; give them unique names to build a dtype.
    col_names = [f"_pad{i}" if nm == "_" else nm for i, nm in enumerate(names)]
    try:
        dtype = np.dtype(
            [
                (nm, f"<{_PCD_KIND[t]}{s}", (c,) if c > 1 else ())
                for nm, t, s, c in zip(col_names, types, sizes, counts)
            ]
        )
    except ValueError:  # numpy lays out records of under 2**31 bytes
        raise CloudFormatError(
            path, "SIZE x COUNT of the fields make a point of 2**31 bytes or more", line=header["_lines"].get("COUNT")
        ) from None

    if kind == "ascii":
        text = data.decode("latin-1")
        # One column name per scalar so messages can say which column is bad.
        columns = [nm if c == 1 else f"{nm}[{k}]" for nm, c in zip(col_names, counts) for k in range(c)]
        table = load_table(path, columns, skiprows=n_header_lines, text=text)
        if table.shape[0] != n_points:
            raise CloudFormatError(
                path, f"header says POINTS {n_points} but the file holds {table.shape[0]} data lines"
            )
        line_of_row = text_line_mapper(path, n_header_lines, text)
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
    elif kind in ("binary", "binary_compressed"):
        body = memoryview(data)[body_start:]
        if kind == "binary":
            columns = _binary_columns(path, body, dtype, n_points)
        else:
            columns = _compressed_columns(path, body, names, dtype, n_points)
        line_of_row = no_line
        rgb = None
        if "rgb" in columns and columns["rgb"].ndim == 1:
            raw = columns["rgb"]
            # A float rgb stores the colour in its bit pattern; an integer one is the colour.
            rgb = raw.astype("<f4").view(np.uint32) if raw.dtype.kind == "f" else raw.astype(np.uint32)
            rgb = np.ascontiguousarray(rgb)
        record_cols = {nm: np.ascontiguousarray(v) for nm, v in columns.items() if nm != "rgb" or rgb is None}
    else:
        raise CloudFormatError(
            path, f"unknown DATA kind {kind!r} (expected ascii, binary or binary_compressed)", line=data_line
        )

    with np.errstate(invalid="ignore"):  # a signalling NaN warns as it is cast; check_points refuses it
        points = np.column_stack([record_cols[a].astype(np.float64) for a in "xyz"])
    points, rows, line_of_row = points_with_returns(path, points, line_of_row)
    if rows is not None:
        record_cols = {nm: values[rows] for nm, values in record_cols.items()}
        rgb = None if rgb is None else rgb[rows]
    fields = {
        nm: arr for nm, arr in record_cols.items() if nm not in ("x", "y", "z") and not nm.startswith("_pad")
    }
    if rgb is not None:
        fields["rgb"] = rgb
        for name, shift in (("red", 16), ("green", 8), ("blue", 0)):
            fields.setdefault(name, ((rgb >> shift) & 0xFF).astype(np.uint8))
    return PointCloud(points=points, labels=None, fields=fields, source=str(path), rows=rows, file_rows=None if rows is None else n_points)


def pcd_bytes(points, labels) -> bytes:
    """A binary PCD v0.7 of ``points`` (float64 x, y, z) and their class indices in a
    ``label`` field (uint32, as PCL's ``PointXYZL`` holds it), one row of N points."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    labels = checked_labels(np.asarray(labels), len(points))
    records = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("label", "<u4")])
    for i, axis in enumerate("xyz"):
        records[axis] = points[:, i]
    records["label"] = labels
    n = len(points)
    header = (
        "# .PCD v0.7 - written by stacklsh\nVERSION 0.7\nFIELDS x y z label\nSIZE 8 8 8 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return header.encode("ascii") + records.tobytes()
