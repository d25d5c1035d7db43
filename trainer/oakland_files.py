"""The Oakland benchmark's own text files: the raw clouds (``.xyz_label_conf``) and the CMU
16-831 homework's node features (``.node_features``); and :func:`read_cloud`, which reads
them beside every format of :mod:`stacklsh.io`."""

from __future__ import annotations

import numpy as np

from stacklsh.io import SUPPORTED_SUFFIXES as CLOUD_SUFFIXES
from stacklsh.io import PointCloud
from stacklsh.io import read_cloud as read_any_cloud
from stacklsh.io.common import as_path, check_points, integral_column
from stacklsh.io.text import load_table, text_line_mapper

_RAW_COLUMNS = ("x", "y", "z", "label", "confidence")
_NODE_COLUMNS = ("x", "y", "z", "node_id", "node_label") + tuple(f"f{i}" for i in range(1, 11))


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
    path = as_path(path)
    table = load_table(path, _RAW_COLUMNS)
    line_of_row = text_line_mapper(path)
    points = np.ascontiguousarray(table[:, :3])
    check_points(path, points, line_of_row)
    labels = integral_column(path, table, 3, "label_id", line_of_row)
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
    path = as_path(path)
    table = load_table(path, _NODE_COLUMNS)
    line_of_row = text_line_mapper(path)
    points = np.ascontiguousarray(table[:, :3])
    check_points(path, points, line_of_row)
    node_id = integral_column(path, table, 3, "node_id", line_of_row)
    labels = integral_column(path, table, 4, "node_label", line_of_row)
    return PointCloud(
        points=points,
        labels=labels,
        fields={"node_id": node_id, "features": np.ascontiguousarray(table[:, 5:])},
        source=str(path),
    )


#: The readers of this module, by suffix.
READERS = {".xyz_label_conf": read_oakland_raw, ".node_features": read_node_features}
#: File suffixes :func:`read_cloud` understands: these and those of :mod:`stacklsh.io`.
SUPPORTED_SUFFIXES = tuple(READERS) + CLOUD_SUFFIXES


def read_cloud(path) -> PointCloud:
    """Read a point cloud of any suffix of :data:`SUPPORTED_SUFFIXES` (case-insensitive);
    :class:`~stacklsh.io.CloudFormatError` for another suffix or a bad file."""
    return read_any_cloud(path, READERS)
