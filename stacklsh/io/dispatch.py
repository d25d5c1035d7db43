"""Reading any supported cloud: the reader chosen by the file's suffix."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

from stacklsh.io.common import CloudFormatError, PointCloud
from stacklsh.io.kitti import read_kitti
from stacklsh.io.las import read_las
from stacklsh.io.npy import read_npy
from stacklsh.io.pcd import read_pcd
from stacklsh.io.ply import read_ply

_READERS = {
    ".pcd": read_pcd,
    ".ply": read_ply,
    ".las": read_las,
    ".laz": read_las,
    ".npy": read_npy,
    ".bin": read_kitti,
}

#: File suffixes :func:`read_cloud` understands.
SUPPORTED_SUFFIXES = tuple(_READERS)


def read_cloud(path, readers: Mapping[str, Callable[..., PointCloud]] | None = None) -> PointCloud:
    """Read a point cloud, choosing the reader by the file's suffix.

    Parameters
    ----------
    path : str or os.PathLike
        A file whose suffix is one of :data:`SUPPORTED_SUFFIXES` or of ``readers``
        (case-insensitive).
    readers : mapping of str to callable, optional
        Readers of further formats by lower-case suffix (``".xyz"``), each taking the path
        and returning a :class:`PointCloud`: an application's own formats.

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
    known = {**(readers or {}), **_READERS}
    reader = known.get(suffix)
    if reader is None:
        raise CloudFormatError(path, f"unknown suffix {suffix or '(none)'!r}; supported: {', '.join(known)}")
    return reader(path)
