"""PLY files (ascii, binary little or big endian): read any, write binary little endian."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stacklsh.io.common import CloudFormatError, PointCloud, TooManyPoints, as_path, checked_labels, integral_column, no_line, points_with_returns
from stacklsh.io.files import atomic_writer
from stacklsh.io.text import load_table, text_line_mapper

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
    with its declared type in native byte order. A vertex whose x, y and z are all NaN
    (what PCL writes for an organised cloud's pixel without a return) is no point: it is
    left out, and ``rows`` gives the file's row of each point read.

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
        label, an infinite or partly NaN coordinate, or no points.
    """
    path = as_path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CloudFormatError(path, f"cannot read file ({exc.strerror or exc})") from None
    return _read_ply_data(path, data)


def read_ply_bytes(data: bytes, name: str = "cloud.ply", *, max_points: int | None = None) -> PointCloud:
    """Read a PLY file held in memory, as :func:`read_ply` reads one on disk (``source`` is
    ``name``, which names it in messages); ``max_points`` refuses (:class:`TooManyPoints`)
    a larger vertex count before the vertices are read."""
    return _read_ply_data(Path(name), bytes(data), max_points=max_points)


def _read_ply_data(path: Path, data: bytes, *, max_points: int | None = None) -> PointCloud:
    fmt, elements, n_header_lines, body_start = _parse_ply_header(path, data)
    index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if index is None:
        raise CloudFormatError(path, "PLY header has no 'element vertex' line")
    vertex = elements[index]
    if max_points is not None and vertex.count > max_points:
        raise TooManyPoints(path, vertex.count, max_points)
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
        table = load_table(path, names, skiprows=first, text=section)
        if table.shape[0] != n:
            raise CloudFormatError(path, f"header says element vertex {n} but the file holds {table.shape[0]} "
                                   "vertex lines")
        line_of_row = text_line_mapper(path, first, section)
        columns = {}
        for col, (name, code, _) in enumerate(vertex.props):
            if name in ("x", "y", "z"):
                columns[name] = table[:, col]  # keep the parsed float64: no float32 rounding
            elif code[0] == "f":
                columns[name] = table[:, col].astype(code)
            else:
                values = integral_column(path, table, col, name, line_of_row)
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
        line_of_row = no_line

    points = np.column_stack([columns[a].astype(np.float64) for a in "xyz"])
    points, rows, line_of_row = points_with_returns(path, points, line_of_row)
    if rows is not None:
        columns = {name: values[rows] for name, values in columns.items()}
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
    return PointCloud(points=points, labels=labels, fields=fields, source=str(path), rows=rows, file_rows=None if rows is None else n)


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
    data = ply_bytes(points, labels)
    with atomic_writer(path) as out:
        out.write(data)


def ply_bytes(points, labels) -> bytes:
    """The file :func:`write_ply` writes, as bytes."""
    from stacklsh.classes import OAKLAND_CLASSES

    points = np.asarray(points)
    labels = np.asarray(labels)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    labels = checked_labels(labels, len(points))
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
    return header.encode("ascii") + records.tobytes()

