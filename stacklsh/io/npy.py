"""Numeric ``.npy`` arrays of points."""

from __future__ import annotations

import numpy as np

from stacklsh.io.common import CloudFormatError, PointCloud, as_path, no_line, points_with_returns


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
        float64 ``fields["extra"]`` of shape (N, k-3). ``labels`` is None. A row whose x,
        y and z are all NaN (an organised cloud's pixel without a return) is no point: it is
        left out, and ``rows`` gives the array's row of each point read.

    Raises
    ------
    CloudFormatError
        Not a plain numeric .npy array, wrong shape, an infinite or partly NaN coordinate,
        or no points.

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
    path = as_path(path)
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
    points, rows, _ = points_with_returns(path, np.ascontiguousarray(arr[:, :3], dtype=np.float64), no_line)
    kept = arr if rows is None else arr[rows]
    fields = {"extra": np.ascontiguousarray(kept[:, 3:], dtype=np.float64)} if arr.shape[1] > 3 else {}
    return PointCloud(points=points, labels=None, fields=fields, source=str(path), rows=rows, file_rows=None if rows is None else len(arr))
