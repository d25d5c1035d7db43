"""What every reader shares: :class:`PointCloud`, :class:`CloudFormatError`, the float32
centring of :func:`centred_float32`, and the checks of a file and of its points."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stacklsh.featureset import LATTICE_UNIT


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


class TooManyPoints(CloudFormatError):
    """A file whose header declares more points than the reader was asked to take.

    Attributes
    ----------
    count, limit : int
        The declared point count and the limit.
    """

    def __init__(self, path, count: int, limit: int):
        super().__init__(path, f"{count:,} points is over the limit of {limit:,} per cloud")
        self.count, self.limit = count, limit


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
        int64, shape (N,): raw label ids as stored in the file (-1,
        :data:`~stacklsh.classes.WITHHELD`, for a LAS point flagged withheld), or None when
        the format has no labels.
    fields : dict of str to numpy.ndarray
        Any other per-point columns (first axis N), e.g. ``"confidence"``, ``"rgb"``.
    source : str
        The path the cloud was read from.
    offset : numpy.ndarray
        float64, shape (3,): the origin the file declares for its coordinates (the
        LAS header's x, y, z offset), zeros for formats that declare none. ``points``
        are absolute: the offset is already added. :func:`centred_float32` uses it as
        the centre when it lies close enough to the points.
    rows : numpy.ndarray or None
        int64, shape (N,): the file's row of each point, where the file also holds rows
        that are no point (x, y and z all NaN in a PCD, PLY or npy: an organised cloud's
        pixel without a return, :func:`points_with_returns`), which are left out; None when
        every row is a point.
    file_rows : int or None
        With ``rows``, how many rows the file holds.
    """

    points: np.ndarray
    labels: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rows: np.ndarray | None = None
    file_rows: int | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def on_file_rows(self, values: np.ndarray, fill) -> np.ndarray:
        """``values`` (one a point, first axis N) at the file's rows, ``fill`` at the rows that
        are no point; ``values`` itself when every row is a point.

        >>> cloud = PointCloud(np.zeros((2, 3)), rows=np.array([0, 2]), file_rows=3)
        >>> cloud.on_file_rows(np.array([4, 5], np.uint8), 255).tolist()
        [4, 255, 5]
        """
        if self.rows is None:
            return values
        out = np.full((self.file_rows, *values.shape[1:]), fill, dtype=values.dtype)
        out[self.rows] = values
        return out

    def centred_float32(self, unit: float = LATTICE_UNIT) -> tuple[np.ndarray, np.ndarray]:
        """``(points_f32, offset)``: see :func:`centred_float32`."""
        return centred_float32(self, unit)


# --------------------------------------------------------------------------- precision

#: Largest distance (m) from a declared offset to any point for which that offset is
#: used as the centre: float32 spacing below 1024 is 2**-14 m, a rounding error of at
#: most 0.03 mm.
_F32_SAFE_HALF_EXTENT = 1024.0


def centred_float32(cloud, unit: float = LATTICE_UNIT) -> tuple[np.ndarray, np.ndarray]:
    """The points as float32 relative to a centre on the lattice, and that centre.

    float32 has 24 significant bits: at x = 2.4e6 m its spacing is 0.25 m, at 5e6 m
    0.5 m, so casting georeferenced coordinates loses decimetres. Subtracting a centre
    first keeps them: the centre is the cloud's declared :attr:`PointCloud.offset`,
    rounded to a multiple of ``unit``, when that is non-zero and within 1024 m of every
    point on every axis (tiles of a survey then share one frame), else the
    bounding-box midpoint rounded to a multiple of ``unit``. ``points_f32 + offset``
    (in float64) then reproduces the input to half the float32 spacing at the cloud's
    half extent: under 0.03 mm for a tile of up to 2 km, under 1 mm for up to 60 km.

    The centre is a multiple of ``unit``, the lattice unit (8 m: the named feature
    sets' with the default context, :attr:`StackedLSHClassifier.lattice_unit`), so
    the classifier's grids do not move with it and labels do not depend on the centre
    chosen (for coordinates on whole lattice quanta, such as a LAS file's of 1 mm or
    1 cm, which float32 keeps to a tenth of a quantum within 1024 m).

    Parameters
    ----------
    cloud : PointCloud or array_like
        A cloud, or float (N, 3) points (no declared offset).
    unit : float, default 8.0
        The centre is a multiple of it (m).

    Returns
    -------
    points_f32 : numpy.ndarray
        float32, shape (N, 3): ``points - offset``.
    offset : numpy.ndarray
        float64, shape (3,): the centre subtracted, a multiple of ``unit``.

    Examples
    --------
    >>> pts = np.array([[5_000_000.123, 10.0, 1.5], [5_000_100.456, 20.0, 2.5]])
    >>> f32, offset = centred_float32(pts)
    >>> offset.tolist()
    [5000048.0, 16.0, 0.0]
    >>> bool(np.abs(f32 + offset - pts).max() < 1e-5)
    True
    """
    if isinstance(cloud, PointCloud):
        points, declared = cloud.points, np.asarray(cloud.offset, dtype=np.float64)
    else:
        points, declared = np.asarray(cloud, dtype=np.float64), np.zeros(3)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must have shape (N>0, 3), got {points.shape}")
    if not unit > 0:
        raise ValueError(f"the lattice unit must be positive, got {unit!r}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    if declared.shape == (3,) and declared.any():
        declared = np.round(declared / unit) * unit
    reach = np.maximum(np.abs(lo - declared), np.abs(hi - declared))
    if declared.shape == (3,) and declared.any() and (reach <= _F32_SAFE_HALF_EXTENT).all():
        offset = declared.copy()
    else:
        offset = np.round((lo + hi) / 2.0 / unit) * unit
    with np.errstate(over="ignore"):  # a cloud wider than float32 spans: inf, which the model's grid refuses ("cloud too large")
        return (points - offset).astype(np.float32), offset


def no_line(row: int) -> None:
    """The ``line_of_row`` of a file without lines (binary data): no row has one."""


def check_points(path: Path, points: np.ndarray, line_of_row) -> None:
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


def points_with_returns(path: Path, points: np.ndarray, line_of_row):
    """A file's rows that are points: ``(points, rows, line_of_row)``. A row whose x, y and z
    are all NaN (PCL's invalid point: an organised cloud's pixel without a return) is no
    point and is left out; ``rows`` is the file's row of each point kept (None when every row
    is one), ``line_of_row`` numbers the points kept. The rest go through
    :func:`check_points` (an infinite or partly NaN coordinate is refused).
    """
    no_return = np.isnan(points).all(axis=1)
    if not no_return.any():
        check_points(path, points, line_of_row)
        return points, None, line_of_row
    rows = np.flatnonzero(~no_return)
    if len(rows) == 0:
        raise CloudFormatError(path, f"no point has coordinates: x, y and z are NaN (no return) in all {len(points):,} rows")
    kept_line = (lambda file_line: lambda row: file_line(int(rows[row])))(line_of_row)
    check_points(path, points[rows], kept_line)
    return points[rows], rows, kept_line


def integral_column(path: Path, table: np.ndarray, col: int, name: str, line_of_row) -> np.ndarray:
    """Return ``table[:, col]`` as int64, raising if any value is not an integer."""
    values = table[:, col]
    bad = ~np.isfinite(values) | (values != np.round(values))
    if bad.any():
        row = int(np.argmax(bad))
        raise CloudFormatError(
            path, f"{name} must be an integer, found {values[row].item()!r}", line=line_of_row(row)
        )
    return values.astype(np.int64)



def checked_labels(labels: np.ndarray, n: int) -> np.ndarray:
    """Labels to write, as uint8, after checking their shape, type and range."""
    if labels.shape != (n,):
        raise ValueError(f"labels must have shape ({n},) (one per point), got {labels.shape}")
    if n and (labels.dtype.kind not in "iu" or labels.min() < 0 or labels.max() > 255):
        raise ValueError("labels must be integers in [0, 255]")
    return labels.astype(np.uint8)


def as_path(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise CloudFormatError(p, "no such file")
    if p.is_dir():
        raise CloudFormatError(p, "is a directory, not a file")  # a cloud's path or a model's
    return p
