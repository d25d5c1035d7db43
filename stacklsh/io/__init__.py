"""Point-cloud readers and writers, and whole files: the only package of the core that
touches files.

Every reader returns a :class:`PointCloud` and raises :class:`CloudFormatError` (a
``ValueError``) for anything it cannot read: missing file, wrong column count, a
token that is not a number, NaN/inf coordinates, an empty cloud, a truncated binary
PCD, PLY, LAS or KITTI scan. The message names the file, the 1-based line where one
applies, and what was wrong, so that a user can fix the file without a debugger.

Supported inputs (by suffix, see :func:`read_cloud`), one module each:

- ``.pcd`` (:mod:`~stacklsh.io.pcd`): PCD v0.7, ``DATA ascii``, ``binary`` or
  ``binary_compressed`` (LZF, what PCL saves by default).
- ``.ply`` (:mod:`~stacklsh.io.ply`): PLY ``ascii``, ``binary_little_endian`` or
  ``binary_big_endian``; the ``vertex`` element's x, y, z and an optional integer
  ``label`` / ``classification`` / ``class`` property.
- ``.las``, ``.laz`` (:mod:`~stacklsh.io.las`): LAS 1.0-1.4 (laspy; LAZ through lazrs);
  labels are the classification field (raw ASPRS codes).
- ``.npy`` (:mod:`~stacklsh.io.npy`): a numeric ``(N, >=3)`` array.
- ``.bin`` (:mod:`~stacklsh.io.kitti`): a SemanticKITTI (KITTI Velodyne) scan of float32 x, y,
  z, remission (``fields["intensity"]``), with its labels from ``../labels/NNNNNN.label``
  beside the ``velodyne`` folder when that file exists (the raw semantic ids: the lower 16
  bits of each uint32).

The Oakland benchmark's text files are read beside the benchmark (``trainer.oakland_files``).

Outputs: :func:`write_kitti_labels` writes a SemanticKITTI ``.label`` file of raw ids;
:func:`write_las` copies a LAS/LAZ file, chunk by chunk, with the classification
field set from class indices (the codes of a class table; Oakland's by default: vegetation 5,
wire 14, pole 64, ground 2, facade 6); :class:`~stacklsh.io.las.LasChunks` and :class:`~stacklsh.io.las.LasChunkWriter` read
and write a file of any size in chunks; :func:`write_ply` writes a
binary PLY of double x, y, z and a uchar label. Both, and every other file the project
writes, go through :func:`atomic_writer` (:mod:`~stacklsh.io.files`).

Files held in memory (an upload): :func:`read_las_bytes`, :func:`read_ply_bytes` and
:func:`read_pcd_bytes` read them as the path readers do, and refuse a declared point count
over ``max_points`` (:class:`TooManyPoints`) before reading the points;
:func:`las_bytes_with_classes`, :func:`ply_bytes` and :func:`pcd_bytes` (a binary PCD of
double x, y, z and a uint32 ``label``, PCL's ``PointXYZL`` field) give a labelled file as bytes. ``las_bytes_with_classes`` moves a file of
point format 0-5 to the LAS 1.4 format of :data:`WIDE_POINT_FORMAT` where a code does not
fit in 5 bits, as :func:`write_las` does.

Precision: coordinates are read as float64 and stay so in :attr:`PointCloud.points`.
Georeferenced coordinates (x ~ 1e5..1e6 m) lose decimetres in float32, whose spacing
at 2.4e6 m is 0.25 m; :func:`centred_float32` subtracts a centre on the lattice (a
multiple of 8 m, so labels do not depend on it) first, so that a tile of up to 2 km
keeps its coordinates to better than 0.1 mm.
"""

from stacklsh.io.classes import ClassTableError, read_class_table
from stacklsh.io.common import CloudFormatError, PointCloud, TooManyPoints, centred_float32
from stacklsh.io.dispatch import SUPPORTED_SUFFIXES, read_cloud
from stacklsh.io.files import atomic_writer, read_file, write_atomic
from stacklsh.io.kitti import read_kitti, write_kitti_labels
from stacklsh.io.las import WIDE_POINT_FORMAT, las_bytes_with_classes, read_las, read_las_bytes, write_las
from stacklsh.io.npy import read_npy
from stacklsh.io.pcd import pcd_bytes, read_pcd, read_pcd_bytes
from stacklsh.io.ply import ply_bytes, read_ply, read_ply_bytes, write_ply

__all__ = [
    "SUPPORTED_SUFFIXES",
    "WIDE_POINT_FORMAT",
    "ClassTableError",
    "CloudFormatError",
    "PointCloud",
    "TooManyPoints",
    "atomic_writer",
    "centred_float32",
    "read_class_table",
    "read_cloud",
    "las_bytes_with_classes",
    "pcd_bytes",
    "ply_bytes",
    "read_file",
    "read_kitti",
    "read_las",
    "read_las_bytes",
    "read_npy",
    "read_pcd",
    "read_pcd_bytes",
    "read_ply",
    "read_ply_bytes",
    "write_atomic",
    "write_kitti_labels",
    "write_las",
    "write_ply",
]
