"""SemanticKITTI scans: a Velodyne ``.bin`` of float32 x, y, z, remission per point, and its
``.label`` of uint32 per point (the lower 16 bits the raw semantic id, the upper 16 the
instance), in the benchmark's layout ``sequences/SS/velodyne/NNNNNN.bin`` and
``sequences/SS/labels/NNNNNN.label``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stacklsh.io.common import CloudFormatError, PointCloud, as_path, check_points, no_line
from stacklsh.io.files import atomic_writer

#: bytes of one point of a scan: little-endian float32 x, y, z, remission
POINT_BYTES = 16
#: bytes of one point's label: a little-endian uint32
LABEL_BYTES = 4
#: the suffix of a scan's labels
LABEL_SUFFIX = ".label"
#: the bits of a label that hold its semantic id (the rest: the instance)
SEMANTIC_MASK = 0xFFFF


def labels_path(path) -> Path:
    """Where the labels of scan ``path`` are: ``../labels/NNNNNN.label`` beside its velodyne folder.

    Examples
    --------
    >>> labels_path("sequences/00/velodyne/000001.bin").as_posix()
    'sequences/00/labels/000001.label'
    """
    path = Path(path)
    return path.parent.parent / "labels" / (path.stem + LABEL_SUFFIX)


def _whole_records(path: Path, size: int, record: int, what: str) -> int:
    """The number of records of ``record`` bytes in a file of ``size`` bytes; CloudFormatError
    for an empty file or one cut inside a record."""
    if size == 0:
        raise CloudFormatError(path, "no points (the file is empty)")
    if size % record:
        raise CloudFormatError(path, f"{size:,} bytes is not a whole number of points ({record} bytes each: {what}); "
                                     f"{size % record} bytes after {size // record:,} points (a truncated file?)")
    return size // record


def read_kitti(path) -> PointCloud:
    """Read a SemanticKITTI (KITTI Velodyne) scan and, where it exists, its labels.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.bin`` scan: float32 x, y, z, remission per point, little-endian. Its labels are
        read from :func:`labels_path` (``sequences/SS/labels/NNNNNN.label`` for
        ``sequences/SS/velodyne/NNNNNN.bin``) when that file exists.

    Returns
    -------
    PointCloud
        ``points`` (float64, in the sensor's frame, m); ``fields["intensity"]``: the remission
        (float32); with labels, ``labels``: the raw semantic ids (int64, the lower 16 bits:
        10 car, 40 road, ...) and ``fields["instance"]`` (uint16, the upper 16 bits); without,
        ``labels`` is None.

    Raises
    ------
    CloudFormatError
        Missing or empty file, a size that is not a multiple of 16 bytes, a NaN or infinite
        coordinate or remission; a labels file whose size is not a multiple of 4 bytes or
        whose label count is not the scan's point count (the message names the labels file).

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     scan = Path(tmp) / "velodyne" / "000000.bin"
    ...     scan.parent.mkdir()
    ...     np.array([[1, 2, 3, 0.5], [4, 5, 6, 0.25]], "<f4").tofile(scan)
    ...     labels_path(scan).parent.mkdir()
    ...     np.array([40, (7 << 16) | 10], "<u4").tofile(labels_path(scan))
    ...     cloud = read_kitti(scan)
    >>> cloud.labels.tolist(), cloud.fields["instance"].tolist(), cloud.fields["intensity"].tolist()
    ([40, 10], [0, 7], [0.5, 0.25])
    """
    path = as_path(path)
    n = _whole_records(path, path.stat().st_size, POINT_BYTES, "float32 x, y, z, remission")
    data = np.fromfile(path, dtype="<f4").reshape(n, 4)
    points = data[:, :3].astype(np.float64)
    check_points(path, points, no_line)
    remission = np.ascontiguousarray(data[:, 3], dtype=np.float32)
    bad = ~np.isfinite(remission)
    if bad.any():
        raise CloudFormatError(path, f"the remission of point {int(np.argmax(bad)) + 1:,} is not finite; {int(bad.sum()):,} such point(s) in the file")
    fields = {"intensity": remission}
    labels = None
    beside = labels_path(path)
    if beside.is_file():
        count = _whole_records(beside, beside.stat().st_size, LABEL_BYTES, "a uint32 label")
        if count != n:
            raise CloudFormatError(beside, f"holds {count:,} labels and {path.name} {n:,} points: one label a point")
        raw = np.fromfile(beside, dtype="<u4")
        labels = (raw & SEMANTIC_MASK).astype(np.int64)
        fields["instance"] = (raw >> 16).astype(np.uint16)
    return PointCloud(points=points, labels=labels, fields=fields, source=str(path))


def write_kitti_labels(path, codes) -> None:
    """Write a SemanticKITTI ``.label`` file: one uint32 a point, the semantic id ``codes``
    (integers 0..65535: the raw ids a class table writes) in the lower 16 bits, instance 0.
    Whole or not at all (:func:`~stacklsh.io.files.atomic_writer`); ValueError for codes
    out of range."""
    codes = np.asarray(codes)
    if codes.ndim != 1 or codes.dtype.kind not in "iu":
        raise ValueError(f"codes must be one integer a point, got {codes.dtype} of shape {codes.shape}")
    if codes.size and (codes.min() < 0 or codes.max() > SEMANTIC_MASK):
        raise ValueError(f"a label's semantic id is 0..{SEMANTIC_MASK}, got {int(codes.min())}..{int(codes.max())}")
    with atomic_writer(path) as out:
        out.write(codes.astype("<u4").tobytes())
