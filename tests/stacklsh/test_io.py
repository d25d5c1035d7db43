"""Readers of stacklsh.io (npy, PLY, LAS/LAZ; PCD in test_pcd.py): good files round-trip, malformed files fail with clear messages."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh.classes import ASPRS_CODE_OF_CLASS, OAKLAND_CLASSES
from stacklsh.io import (
    SUPPORTED_SUFFIXES,
    CloudFormatError,
    PointCloud,
    TooManyPoints,
    centred_float32,
    las_bytes_with_classes,
    read_cloud,
    read_las,
    read_las_bytes,
    read_npy,
    read_ply,
    read_ply_bytes,
    write_las,
    write_ply,
)
from stacklsh.io import ply_bytes as io_ply_bytes  # beside this module's own ply_bytes, an independent writer


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- npy


def test_npy_xyz_and_extra(tmp_path):
    arr = np.arange(15, dtype=np.float32).reshape(3, 5)
    np.save(tmp_path / "s.npy", arr)
    cloud = read_cloud(tmp_path / "s.npy")
    assert cloud.points.dtype == np.float64 and cloud.points.tolist() == arr[:, :3].tolist()
    assert cloud.fields["extra"].shape == (3, 2) and cloud.fields["extra"][2].tolist() == [13.0, 14.0]
    np.save(tmp_path / "t.npy", np.ones((4, 3)))
    assert read_npy(tmp_path / "t.npy").fields == {}


@pytest.mark.parametrize(
    ("arr", "pattern"),
    [
        (np.ones(6), r"shape \(N, 3\)"),
        (np.ones((4, 2)), r"shape \(N, 3\)"),
        (np.ones((0, 3)), "no points"),
        (np.array([[1.0, np.nan, 2.0]]), "not finite"),
        (np.array([["a", "b", "c"]]), "dtype must be real numeric"),
    ],
)
def test_npy_bad_arrays(tmp_path, arr, pattern):
    np.save(tmp_path / "u.npy", arr)
    with pytest.raises(CloudFormatError, match=pattern):
        read_npy(tmp_path / "u.npy")


def test_npy_pickled_or_garbage(tmp_path):
    np.save(tmp_path / "v.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(CloudFormatError, match=r"v\.npy: not a readable \.npy array"):
        read_npy(tmp_path / "v.npy")
    (tmp_path / "w.npy").write_bytes(b"not numpy at all")
    with pytest.raises(CloudFormatError, match=r"w\.npy: not a readable"):
        read_npy(tmp_path / "w.npy")


# --------------------------------------------------------------------------- dispatch


@pytest.mark.parametrize("name", ["cloud.obj", "cloud"])
def test_unknown_suffix_lists_supported(tmp_path, name):
    with pytest.raises(CloudFormatError, match="unknown suffix") as info:
        read_cloud(tmp_path / name)
    assert all(s in str(info.value) for s in SUPPORTED_SUFFIXES)


def test_every_supported_suffix_has_a_reader_and_names_a_missing_file_or_a_directory(tmp_path):
    for suffix in SUPPORTED_SUFFIXES:
        with pytest.raises(CloudFormatError, match=rf"missing{suffix}: no such file"):
            read_cloud(tmp_path / f"missing{suffix}")
        (tmp_path / f"dir{suffix}").mkdir()
        with pytest.raises(CloudFormatError, match=rf"dir{suffix}: is a directory"):
            read_cloud(tmp_path / f"dir{suffix}")


# --------------------------------------------------------------------------- PLY

PLY_TYPES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
             "f4": "float", "f8": "double"}


def ply_bytes(records, fmt, *, before=b"", after=b"", before_header="", after_header="", comments=True):
    """An independent PLY writer for the tests: vertex records (a structured array) plus raw extra elements."""
    props = "".join(f"property {PLY_TYPES[records.dtype[n].str[1:]]} {n}\n" for n in records.dtype.names)
    header = "ply\n" + f"format {fmt} 1.0\n" + ("comment made by the tests\nobj_info none\n" if comments else "")
    header += before_header + f"element vertex {len(records)}\n" + props + after_header + "end_header\n"
    if fmt == "ascii":
        body = "".join(" ".join(repr(v.item()) for v in rec) + "\n" for rec in records).encode()
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        body = records.astype(records.dtype.newbyteorder(endian)).tobytes()
    return header.encode() + before + body + after


def vertex_records():
    dtype = np.dtype([("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4"), ("red", "u1"), ("label", "i4")])
    rec = np.zeros(4, dtype=dtype)
    rec["x"] = [2445180.123, -1.5, 0.0, 1e6 + 0.001]
    rec["y"] = [604300.987, 2.25, 3.0, -7.0]
    rec["z"] = [1352.7, 0.5, -0.25, 100.0]
    rec["intensity"] = [0.5, 1.0, 2.5, 100.0]
    rec["red"] = [0, 17, 255, 3]
    rec["label"] = [1004, 1100, 0, -2]
    return rec


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_round_trip(tmp_path, fmt):
    rec = vertex_records()
    path = tmp_path / f"{fmt}.ply"
    path.write_bytes(ply_bytes(rec, fmt))
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, np.column_stack([rec["x"], rec["y"], rec["z"]]))
    assert cloud.points.dtype == np.float64
    assert cloud.labels.dtype == np.int64 and cloud.labels.tolist() == [1004, 1100, 0, -2]
    assert set(cloud.fields) == {"intensity", "red"}
    assert cloud.fields["red"].dtype == np.uint8 and cloud.fields["red"].tolist() == [0, 17, 255, 3]
    assert cloud.fields["intensity"].dtype == np.float32
    assert cloud.fields["intensity"].tolist() == [0.5, 1.0, 2.5, 100.0]
    assert cloud.fields["intensity"].dtype.isnative and cloud.points.dtype.isnative
    assert cloud.source == str(path) and cloud.offset.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_other_elements_are_skipped(tmp_path, fmt):
    # A face element (with a list property) before the vertices and an edge element after them.
    xyz = np.array([[1.5, -2.0, 3.25], [4.0, 5.0, 6.0], [7.0, 8.0, 9.5]])
    header = (
        f"ply\nformat {fmt} 1.0\nelement face 2\nproperty list uchar int vertex_indices\nproperty uchar flag\n"
        "element vertex 3\nproperty double x\nproperty double y\nproperty double z\n"
        "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n"
    ).encode()
    faces = (([0, 1, 2], 7), ([0, 1, 2, 1], 8))
    if fmt == "ascii":
        body = b"3 0 1 2 7\n4 0 1 2 1 8\n" + "".join(f"{float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in xyz).encode() + b"0 1\n"
    else:
        e = "<" if fmt == "binary_little_endian" else ">"
        body = b"".join(
            np.array([len(f)], "u1").tobytes() + np.array(f, e + "i4").tobytes() + np.array([flag], "u1").tobytes()
            for f, flag in faces
        )
        body += xyz.astype(e + "f8").tobytes() + np.array([0, 1], e + "i4").tobytes()
    path = tmp_path / "faces.ply"
    path.write_bytes(header + body)
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud.points, xyz)
    assert cloud.labels is None and cloud.fields == {}


@pytest.mark.parametrize(("name", "type_"), [("classification", "uchar"), ("class", "ushort"), ("label", "float")])
def test_ply_float_xyz_and_label_names(tmp_path, name, type_):
    text = (
        f"ply\r\nformat ascii 1.0\r\nelement vertex 2\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n"
        f"property {type_} {name}\r\nend_header\r\n1.5 2.5 3.5 2\r\n4 5 6 5\r\n"
    )
    cloud = read_cloud(write(tmp_path, "f.ply", text))
    assert cloud.points.tolist() == [[1.5, 2.5, 3.5], [4.0, 5.0, 6.0]]
    assert cloud.labels.tolist() == [2, 5] and cloud.fields == {}


def test_write_ply_reads_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (1000, 3)) * [1e6, 1e5, 1e3] + [2445180.001, 604300.0, 0.0]
    labels = rng.integers(0, 5, 1000).astype(np.uint8)
    write_ply(tmp_path / "out.ply", points, labels)
    data = (tmp_path / "out.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + 11].decode()
    assert "format binary_little_endian 1.0" in header and "property double x" in header
    assert "property uchar label" in header and "element vertex 1000" in header
    assert len(data) == len(header) + 1000 * 25
    cloud = read_ply(tmp_path / "out.ply")
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.labels, labels)
    assert cloud.fields == {}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]  # no temporary file left


def test_write_ply_refuses_bad_labels(tmp_path):
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        write_ply(tmp_path / "a.ply", np.zeros((3, 3)), np.zeros(2, np.uint8))
    with pytest.raises(ValueError, match=r"integers in \[0, 255\]"):
        write_ply(tmp_path / "a.ply", np.zeros((2, 3)), np.array([0, 256]))
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        write_ply(tmp_path / "a.ply", np.zeros((2, 2)), np.zeros(2, np.uint8))
    assert not (tmp_path / "a.ply").exists()


VERTEX_XYZ = "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        (b"plyx\nformat ascii 1.0\n", r"line 1: not a PLY file"),
        (b"PCD\n", r"line 1: not a PLY file"),
        (b"", r"not a PLY file"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode(), r"no end_header line"),
        (b"ply\n" + VERTEX_XYZ.encode() + b"end_header\n1 2 3\n4 5 6\n", r"no format line"),
        (b"ply\nformat binary_middle_endian 1.0\nend_header\n", r"line 2: bad PLY format line"),
        (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", r"line 3: PLY property before any element"),
        (b"ply\nformat ascii 1.0\nelement vertex two\nend_header\n", r"line 3: bad PLY element line"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n",
         r"line 4: unknown PLY property type 'float128'"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n",
         r"line 5: PLY element 'vertex' has property 'x' twice"),
        (b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int i\nend_header\n3 0 1 2\n",
         r"no 'element vertex' line"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
         r"line 3: PLY vertex element has no 'z' property"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\n" + VERTEX_XYZ.encode()[17:] + b"end_header\n",
         r"line 3: no points"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"property list uchar int n\nend_header\n",
         r"list properties in the vertex element are not supported"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"end_header\n1 2 3\n4 5\n",
         r"line 9: expected 3 columns \(x y z\), found 2"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"end_header\n1 2 3\n4 five 6\n",
         r"line 9: column 2 \(y\): 'five' is not a number"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"end_header\n1 2 3\n",
         r"header says element vertex 2 but the file holds 1 vertex lines"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"end_header\n1 2 3\nnan 5 6\n",
         r"line 9: coordinate is not finite"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"property uchar label\nend_header\n1 2 3 1\n4 5 6 1.5\n",
         r"line 10: label must be an integer, found 1\.5$"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"property uchar label\nend_header\n1 2 3 1\n4 5 6 256\n",
         r"line 10: label = 256 does not fit its declared type uint8"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"property float label\nend_header\n1 2 3 1\n4 5 6 1.5\n",
         r"line 10: label must be an integer, found 1\.5$"),
        (b"ply\nformat binary_little_endian 1.0\n" + VERTEX_XYZ.encode() + b"end_header\n" + bytes(23),
         r"binary data truncated: element vertex 2 x 12 bytes = 24 bytes expected, found 23"),
        (b"ply\nformat binary_big_endian 1.0\nelement face 1\nproperty list uchar int i\n" + VERTEX_XYZ.encode()
         + b"end_header\n\x03" + bytes(8), r"binary data truncated inside element 'face'"),
        (b"ply\nformat binary_big_endian 1.0\nelement face 1\nproperty list uchar int i\n" + VERTEX_XYZ.encode()
         + b"end_header\n\x01" + bytes(4) + bytes(20),
         r"24 bytes expected after 5 bytes of earlier elements, found 20"),
        (b"ply\nformat ascii 1.0\n" + VERTEX_XYZ.encode() + b"end_header\n1 2 3 4\n5 6 7 8\n",
         r"line 8: expected 3 columns \(x y z\), found 4"),
    ],
)
def test_ply_malformed(tmp_path, content, pattern):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(CloudFormatError, match=pattern) as info:
        read_cloud(path)
    assert str(info.value).startswith("bad.ply: ")


def test_ply_vertices_without_a_return_are_no_points(tmp_path):
    body = "nan nan nan 0\n1 2 3 4\nnan nan nan 0\n5 6 7 2\n"
    path = tmp_path / "organised.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                     b"property uchar label\nend_header\n" + body.encode())
    cloud = read_ply(path)
    assert cloud.points.tolist() == [[1, 2, 3], [5, 6, 7]] and cloud.labels.tolist() == [4, 2]
    assert cloud.rows.tolist() == [1, 3] and cloud.file_rows == 4


def test_ply_unexpected_header_line(tmp_path):
    path = tmp_path / "odd.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nvertices follow\nend_header\n")
    with pytest.raises(CloudFormatError, match=r"^odd\.ply: line 5: unexpected PLY header line 'vertices follow'"):
        read_ply(path)


# --------------------------------------------------------------------------- LAS / LAZ

SAMPLE_COUNTS = {2: 9808, 3: 158, 4: 724, 5: 10956, 6: 3737, 7: 25}  # from the data's SOURCE.md




def test_las_sample(sample_las):
    laspy = pytest.importorskip("laspy")
    cloud = read_cloud(sample_las)
    assert len(cloud) == 25408 and cloud.points.dtype == np.float64
    assert dict(zip(*np.unique(cloud.labels, return_counts=True))) == SAMPLE_COUNTS
    assert cloud.labels.dtype == np.int64
    np.testing.assert_allclose(cloud.points.min(axis=0), [2445180.00, 604300.00, 1352.70], atol=1e-6)
    np.testing.assert_allclose(cloud.points.max(axis=0), [2445239.99, 604339.98, 1403.96], atol=1e-6)
    assert cloud.offset.tolist() == [2445000.0, 603000.0, 0.0]
    las = laspy.read(sample_las)
    np.testing.assert_array_equal(cloud.points[:, 0], las.X * 0.001 + 2445000.0)
    assert cloud.fields["intensity"].dtype == np.uint16
    np.testing.assert_array_equal(cloud.fields["intensity"], las.intensity)
    np.testing.assert_array_equal(cloud.fields["gps_time"], las.gps_time)
    assert {"return_number", "number_of_returns", "scan_angle", "point_source_id"} <= set(cloud.fields)
    assert "red" not in cloud.fields  # point format 6 has no colour


def test_laz_reads_like_las(sample_las, tmp_path):
    laspy = pytest.importorskip("laspy")
    laspy.read(sample_las).write(tmp_path / "tile.LAZ")
    assert (tmp_path / "tile.LAZ").stat().st_size < sample_las.stat().st_size / 2  # really compressed
    las, laz = read_las(sample_las), read_cloud(tmp_path / "tile.LAZ")
    np.testing.assert_array_equal(laz.points, las.points)
    np.testing.assert_array_equal(laz.labels, las.labels)


def test_las_malformed(sample_las, tmp_path):
    data = sample_las.read_bytes()
    header_size = 1402  # offset to the point data; 30-byte records
    cases = {
        "text.las": (b"x y z\n1 2 3\n", r"not a readable LAS/LAZ file \(Invalid file signature"),
        "empty.las": (b"", r"not a readable LAS/LAZ file"),
        "short.las": (data[:100], r"not a readable LAS/LAZ file"),
        # versions laspy would read as far as it can (and then fail to write back, or fail in struct)
        "version.las": (data[:24] + b"\x01\x05" + data[26:300], r"LAS version 1.5: LAS 1.0 to 1.4 are read"),
        "major.las": (data[:24] + b"\x71\x04" + data[26:], r"LAS version 113.4: LAS 1.0 to 1.4 are read"),
        "half.las": (data[: len(data) // 2 + 7], r"point data truncated: the header says 25408 points \(763,642 bytes with the header\), the file has 381,828"),
        "cut.las": (data[: header_size + 30 * 100], r"point data truncated: the header says 25408 points \(763,642 bytes with the header\), the file has 4,402"),
        "none.las": (data[:header_size], r"the header says 25408 points \(763,642 bytes with the header\), the file has 1,402"),
        "broken.las": (data[:header_size] + b"\x00" * 64, r"point data truncated: the header says 25408 points"),
    }
    laz = tmp_path / "whole.laz"
    pytest.importorskip("laspy").read(sample_las).write(laz)
    cases["cut.laz"] = (laz.read_bytes()[: laz.stat().st_size // 2], r"LAZ truncated or corrupt: its chunk table lies at byte")
    for name, (content, pattern) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CloudFormatError, match=pattern) as info:
            read_cloud(tmp_path / name)
        assert str(info.value).startswith(f"{name}: "), name


def _with_number(data: bytes, offset: int, size: int, value: int) -> bytes:
    out = bytearray(data)
    out[offset:offset + size] = value.to_bytes(size, "little")
    return bytes(out)


def test_las_headers_whose_counts_lie_are_refused_before_any_point_is_read(sample_las, tmp_path):
    # each of these once held the reader for hours (laspy reads 4 billion VLRs past the end of
    # the file), took all memory (a point count allocated at once) or aborted the process
    # (lazrs allocating a chunk table of 4 billion entries): now one clear error, at once
    import laspy

    from stacklsh.io.las import LasChunks

    las_data = sample_las.read_bytes()
    laz = tmp_path / "whole.laz"
    laspy.read(sample_las).write(laz)
    laz_data = laz.read_bytes()
    point_data = int.from_bytes(laz_data[96:100], "little")
    table_at = int.from_bytes(laz_data[point_data:point_data + 8], "little")
    cases = {
        "vlrs.las": (_with_number(las_data, 100, 4, 2**32 - 1), r"the header counts 4,294,967,295 VLRs, and 1,027 bytes lie between"),
        "vlrs.laz": (_with_number(laz_data, 100, 4, 2**32 - 1), r"the header counts 4,294,967,295 VLRs"),
        # a count that fits the header's point data offset, and that offset past the end of the file
        "offset.las": (_with_number(_with_number(las_data, 96, 4, 2**32 - 1), 100, 4, 15_925_248), r"the header counts 15,925,248 VLRs, and [\d,]+ bytes lie"),
        # LAS 1.4 (as the sample is): its point count is the 8 bytes at 247
        "count.las": (_with_number(las_data, 247, 8, 2**40), r"point data truncated: the header says 1099511627776 points"),
        "count.laz": (_with_number(laz_data, 247, 8, 2**40), r"the header says 1,099,511,627,776 points .* bytes of LAZ, over 1000 times its size"),
        "chunks.laz": (_with_number(laz_data, table_at + 4, 4, 2**32 - 16), r"the LAZ chunk table counts 4,294,967,280 chunks"),
        "evlr.las": (_with_number(_with_number(_with_number(las_data, 235, 8, len(las_data) - 60), 243, 4, 1), len(las_data) - 40, 8, 2**60),
                     r"extended VLR 1 of 1 at byte [\d,]+ says it holds 1,152,921,504,606,846,976 bytes"),
        "chunk.laz": (laz_data.replace(bytes.fromhex("50c30000"), (453_034_832).to_bytes(4, "little"), 1),
                      r"a corrupt LAZ file: its chunks of 453,034,832 points are larger than its 25,408 points"),
        "table.laz": (_with_number(laz_data, point_data, 8, 2**62), r"LAZ truncated or corrupt: its chunk table lies at byte 4,611,686,018,427,387,904, past the end of the file"),
    }
    for name, (content, pattern) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CloudFormatError, match=pattern):
            read_cloud(tmp_path / name)
        with pytest.raises(CloudFormatError, match=pattern):
            read_las_bytes(content, name)
        with pytest.raises(CloudFormatError, match=pattern), LasChunks(tmp_path / name) as chunks:  # a file of any size, in chunks
            for _ in chunks:
                pass


def test_a_las_header_text_ascii_lacks_is_written_back_replaced(sample_las):
    # a file may carry bytes ASCII lacks in its system identifier; the labelled file is still written
    data = bytearray(sample_las.read_bytes())
    data[26:30] = b"\xb9\xbb\xde\x80"
    cloud, las = read_las_bytes(bytes(data), "odd.las")
    written, _ = las_bytes_with_classes(las, np.zeros(len(cloud.points), np.uint8))
    again, _ = read_las_bytes(written, "again.las")
    np.testing.assert_array_equal(again.points, cloud.points)


def test_a_las_laspy_cannot_write_back_is_a_cloud_format_error(sample_las, monkeypatch):
    # what laspy reads and then cannot write (a header it half understands) is the file's
    # fault, named, not an error of the caller (the gateway answers it 400, not 500)
    import laspy

    cloud, las = read_las_bytes(sample_las.read_bytes(), "odd.las")

    def refuse(*args, **kwargs):
        raise laspy.errors.LaspyException("cannot write this header")

    monkeypatch.setattr(laspy, "LasWriter", refuse)
    with pytest.raises(CloudFormatError, match=r"^odd\.las: read, but cannot be written back as it came \(cannot write this header\)"):
        las_bytes_with_classes(las, np.zeros(len(cloud.points), np.uint8), name="odd.las")


# --------------------------------------------------------------------------- LAS out


def test_asprs_mapping_is_the_documented_one():
    assert dict(zip(OAKLAND_CLASSES, ASPRS_CODE_OF_CLASS)) == {
        "vegetation": 5, "wire": 14, "pole": 64, "ground": 2, "facade": 6,
    }


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_write_las_keeps_everything_but_the_classification(sample_las, tmp_path, suffix):
    laspy = pytest.importorskip("laspy")
    src = laspy.read(sample_las)
    n = len(src.points)
    labels = (np.arange(n) * 7 % 5).astype(np.uint8)
    out = tmp_path / f"out{suffix}"
    write_las(out, read_las(sample_las), labels)
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # no temporary file left
    got = laspy.read(out)
    assert len(got.points) == n and got.header.point_count == n
    assert got.header.point_format.id == 6 and str(got.header.version) == "1.4"
    assert got.header.scales.tolist() == src.header.scales.tolist()
    assert got.header.offsets.tolist() == src.header.offsets.tolist()
    assert [type(v).__name__ for v in got.header.vlrs] == [type(v).__name__ for v in src.header.vlrs]
    assert got.header.vlrs.get("WktCoordinateSystemVlr")[0].string == src.header.vlrs.get("WktCoordinateSystemVlr")[0].string
    np.testing.assert_array_equal(np.asarray(got.classification), np.array(ASPRS_CODE_OF_CLASS)[labels])
    for name in src.points.array.dtype.names:  # every record byte but the classification is unchanged
        if name != "classification":
            np.testing.assert_array_equal(got.points.array[name], src.points.array[name], err_msg=name)
    assert got.header.are_points_compressed == (suffix == ".laz")


def test_write_las_refuses_wrong_labels(sample_las, tmp_path):
    n = 25408
    with pytest.raises(ValueError, match=r"has 25408 points but \(10,\) labels"):
        write_las(tmp_path / "o.las", sample_las, np.zeros(10, np.uint8))
    with pytest.raises(ValueError, match=r"class indices 0\.\.4"):
        write_las(tmp_path / "o.las", sample_las, np.full(n, 5, np.uint8))
    with pytest.raises(ValueError, match=r"class indices 0\.\.4"):
        write_las(tmp_path / "o.las", sample_las, np.zeros(n, np.float32))
    with pytest.raises(CloudFormatError, match=r"^c\.pcd: LAS output needs a LAS/LAZ source"):
        write_las(tmp_path / "o.las", PointCloud(points=np.zeros((1, 3)), source="c.pcd"), np.zeros(1, np.uint8))
    assert list(tmp_path.iterdir()) == []


def legacy_las(path, point_format=3):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=point_format, version="1.2")
    header.scales, header.offsets = [0.01, 0.01, 0.01], [500000.0, 4000000.0, 0.0]
    las = laspy.LasData(header)
    las.x = np.array([500000.5, 500001.25, 500002.0, 500003.0, 500004.0])
    las.y = np.array([4000000.0, 4000001.0, 4000002.0, 4000003.0, 4000004.0])
    las.z = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    las.classification = np.array([1, 2, 5, 6, 9], np.uint8)
    las.write(path)
    return laspy


def test_write_las_legacy_point_format(tmp_path):
    laspy = legacy_las(tmp_path / "old.las")
    cloud = read_cloud(tmp_path / "old.las")
    assert cloud.labels.tolist() == [1, 2, 5, 6, 9] and cloud.offset.tolist() == [500000.0, 4000000.0, 0.0]
    write_las(tmp_path / "new.las", tmp_path / "old.las", np.array([0, 1, 3, 4, 0], np.uint8))
    got = laspy.read(tmp_path / "new.las")
    assert got.header.point_format.id == 3 and np.asarray(got.classification).tolist() == [5, 14, 2, 6, 5]
    # a pole (64) does not fit the 5-bit classification of point formats 0-5: the file moves
    # to format 7 (LAS 1.4), every other field carried over, or to the format asked for
    assert write_las(tmp_path / "poles.las", tmp_path / "old.las", np.array([2, 1, 2, 4, 0], np.uint8)) == 7
    got = laspy.read(tmp_path / "poles.las")
    assert got.header.point_format.id == 7 and str(got.header.version) == "1.4"
    assert np.asarray(got.classification).tolist() == [64, 14, 64, 6, 5]
    assert np.array_equal(got.X, laspy.read(tmp_path / "old.las").X) and got.header.offsets.tolist() == [500000.0, 4000000.0, 0.0]
    assert write_las(tmp_path / "p8.las", tmp_path / "old.las", np.array([2, 1, 2, 4, 0], np.uint8), point_format=8) == 8
    assert laspy.read(tmp_path / "p8.las").header.point_format.id == 8
    with pytest.raises(ValueError, match="point format 1 keeps the classification in 5 bits .* code 64"):
        write_las(tmp_path / "p1.las", tmp_path / "old.las", np.array([2, 1, 2, 4, 0], np.uint8), point_format=1)
    assert not (tmp_path / "p1.las").exists()


def test_las_bytes_read_like_the_file_and_move_to_format_7_for_poles(tmp_path):
    laspy = legacy_las(tmp_path / "old.las")
    data = (tmp_path / "old.las").read_bytes()
    cloud, las = read_las_bytes(data, "upload.las")
    on_disk = read_las(tmp_path / "old.las")
    assert np.array_equal(cloud.points, on_disk.points) and np.array_equal(cloud.labels, on_disk.labels)
    out, moved_to = las_bytes_with_classes(las, np.array([2, 1, 2, 4, 0], np.uint8))
    got = laspy.read(__import__("io").BytesIO(out))
    assert moved_to == 7 and got.header.point_format.id == 7 and str(got.header.version) == "1.4"
    assert np.asarray(got.classification).tolist() == [64, 14, 64, 6, 5]
    assert np.array_equal(got.X, laspy.read(tmp_path / "old.las").X)
    _, las = read_las_bytes(data)
    assert las_bytes_with_classes(las, np.array([0, 1, 3, 4, 0], np.uint8))[1] is None  # fits: format kept
    with pytest.raises(TooManyPoints, match="5 points is over the limit of 4"):
        read_las_bytes(data, max_points=4)
    with pytest.raises(CloudFormatError, match=r"^upload\.las: point data truncated"):
        read_las_bytes(data[:-20], "upload.las")  # cut inside a record
    with pytest.raises(CloudFormatError, match=r"^upload\.las: point data truncated"):
        read_las_bytes(data[:-34], "upload.las")  # cut at a record boundary (34 bytes a point in format 3)


def test_ply_bytes_are_what_write_ply_writes_and_read_back(tmp_path):
    points, labels = np.array([[1.5, 2.0, 3.0], [4.0, 5.0, 6.25]]), np.array([2, 4], np.uint8)
    write_ply(tmp_path / "a.ply", points, labels)
    data = io_ply_bytes(points, labels)
    assert data == (tmp_path / "a.ply").read_bytes()
    cloud = read_ply_bytes(data, "upload.ply")
    assert np.array_equal(cloud.points, points) and cloud.labels.tolist() == [2, 4] and cloud.source == "upload.ply"
    with pytest.raises(TooManyPoints):
        read_ply_bytes(data, max_points=1)
    with pytest.raises(CloudFormatError, match=r"^upload\.ply: binary data truncated"):
        read_ply_bytes(data[:-3], "upload.ply")


# --------------------------------------------------------------------------- centring


def test_centring_keeps_the_sample_tile_to_a_fraction_of_a_millimetre(sample_las):
    cloud = read_las(sample_las)
    f32, offset = centred_float32(cloud)
    assert f32.dtype == np.float32 and f32.shape == cloud.points.shape
    assert offset.dtype == np.float64 and offset.tolist() == (np.round(offset / 8) * 8).tolist()
    # the header offset (2445000, 603000, 0) is 1404 m from z, too far: the bbox centre is
    # used, to a multiple of the lattice unit (2445210, 604320, 1378 m to the metre)
    assert offset.tolist() == [2445208.0, 604320.0, 1376.0]
    assert np.abs(f32.astype(np.float64) + offset - cloud.points).max() < 1e-5  # 0.01 mm
    assert np.abs(cloud.points.astype(np.float32) - cloud.points).max() > 0.05  # plain float32 loses 5 cm or more
    np.testing.assert_array_equal(cloud.centred_float32()[0], f32)


def test_centring_at_five_thousand_kilometres():
    rng = np.random.default_rng(1)
    points = np.round(rng.uniform(0, 1, (20_000, 3)) * [800.0, 600.0, 50.0] + [5e6, 5e6, 200.0], 3)
    f32, offset = centred_float32(points)
    assert np.abs(f32.astype(np.float64) + offset - points).max() < 1e-4  # under 0.1 mm
    assert np.abs(points.astype(np.float32).astype(np.float64) - points).max() > 0.1  # float32 spacing is 0.5 m
    assert (np.abs(offset - [5_000_400.0, 5_000_300.0, 225.0]) <= 4.0).all() and (offset % 8 == 0).all()


def test_centring_prefers_a_declared_offset_near_the_points():
    points = np.array([[2445180.0, 604300.0, 1352.7], [2445239.99, 604339.98, 1403.96]])
    near = PointCloud(points=points, offset=np.array([2445000.0, 604000.0, 1000.0]))
    f32, offset = centred_float32(near)
    assert offset.tolist() == [2445000.0, 604000.0, 1000.0]
    assert np.abs(f32 + offset - points).max() < 1e-4
    far = PointCloud(points=points, offset=np.array([2445000.0, 603000.0, 0.0]))
    assert centred_float32(far)[1].tolist() == [2445208.0, 604320.0, 1376.0]
    assert centred_float32(PointCloud(points=points))[1].tolist() == [2445208.0, 604320.0, 1376.0]
    # a declared offset off the lattice is rounded to it; another unit, to its multiples
    odd = PointCloud(points=points, offset=np.array([2445003.0, 604001.0, 1001.0]))
    assert centred_float32(odd)[1].tolist() == [2445000.0, 604000.0, 1000.0]
    assert centred_float32(PointCloud(points=points), unit=40.0)[1].tolist() == [2445200.0, 604320.0, 1360.0]
    with pytest.raises(ValueError, match="shape"):
        centred_float32(np.zeros((0, 3)))


def test_a_broken_laz_gives_one_clear_error_and_no_laspy_error_line_while_laspy_elsewhere_still_logs(caplog):
    """laspy logs its LAZ backend's failure before it raises it: through our readers the
    CloudFormatError says it, once, and a client cannot fill a log with the lines."""
    import io
    import logging

    import laspy

    from stacklsh.io import CloudFormatError
    from stacklsh.io.las import read_las_bytes

    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x, las.y, las.z = np.arange(2000.0), np.arange(2000.0), np.zeros(2000)
    out = io.BytesIO()
    las.write(out, do_compress=True)
    good = out.getvalue()
    assert good.count(b"laszip encoded") == 1
    broken = good.replace(b"laszip encoded", b"laszip_encoded")  # its LasZip VLR no longer found
    with caplog.at_level(logging.DEBUG, logger="laspy"):
        with pytest.raises(CloudFormatError, match="broken.laz"):
            read_las_bytes(broken, "broken.laz")
        assert not [r for r in caplog.records if r.name.startswith("laspy") and r.levelno >= logging.ERROR], caplog.text
        with pytest.raises(Exception):  # noqa: B017 - laspy's own error, whatever its kind
            laspy.read(io.BytesIO(broken)).points  # noqa: B018
    assert [r for r in caplog.records if r.name.startswith("laspy") and r.levelno >= logging.ERROR], "laspy read directly should still log"
