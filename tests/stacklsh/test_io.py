"""Readers of stacklsh.io: good files round-trip, malformed files fail with clear messages."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh.io import (
    SUPPORTED_SUFFIXES,
    CloudFormatError,
    PointCloud,
    read_cloud,
    read_node_features,
    read_npy,
    read_oakland_raw,
    read_pcd,
)

RAW_HEADER = "#Mon Feb 18 02:22:29 2008 \n#File format: x y z label_id confidence \n#  1001 -- undet \n"


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def raw_lines(n, start=0):
    return "".join(f"{100 + i}.25 {200 + i}.5 {i * 0.01:.2f} 1203 2\n" for i in range(start, start + n))


# --------------------------------------------------------------------------- Oakland raw


def test_raw_reads_values_comments_and_trailing_spaces(tmp_path):
    text = RAW_HEADER + "1.5 2.25 3 1300 2 \n# a comment in the middle\n\n-4 5.75 6.01 1401 2\t\n"
    cloud = read_oakland_raw(write(tmp_path, "a.xyz_label_conf", text))
    assert isinstance(cloud, PointCloud)
    np.testing.assert_array_equal(cloud.points, [[1.5, 2.25, 3.0], [-4.0, 5.75, 6.01]])
    assert cloud.points.dtype == np.float64 and cloud.points.shape == (2, 3)
    assert cloud.labels.dtype == np.int64 and cloud.labels.tolist() == [1300, 1401]
    assert cloud.fields["confidence"].tolist() == [2.0, 2.0]
    assert cloud.source.endswith("a.xyz_label_conf") and len(cloud) == 2


def test_raw_single_point(tmp_path):
    cloud = read_oakland_raw(write(tmp_path, "one.xyz_label_conf", "1 2 3 1001 2\n"))
    assert cloud.points.shape == (1, 3)


def test_wrong_column_count_names_file_and_line(tmp_path):
    # 3 header lines, then data from line 4; line 4 + 57 = 61 lacks its confidence.
    lines = raw_lines(100).splitlines(keepends=True)
    lines[57] = "223.58 234.1 5.38 1001\n"
    path = write(tmp_path, "oakland_part3_am.xyz_label_conf", RAW_HEADER + "".join(lines))
    with pytest.raises(CloudFormatError) as info:
        read_oakland_raw(path)
    msg = str(info.value)
    assert msg == (
        "oakland_part3_am.xyz_label_conf: line 61: expected 5 columns (x y z label confidence), found 4"
    )
    assert info.value.line == 61 and isinstance(info.value, ValueError)


def test_too_many_columns(tmp_path):
    path = write(tmp_path, "b.xyz_label_conf", raw_lines(3) + "1 2 3 4 5 6\n")
    with pytest.raises(CloudFormatError, match=r"b\.xyz_label_conf: line 4: expected 5 columns .* found 6"):
        read_oakland_raw(path)


def test_every_line_short_reports_first_data_line(tmp_path):
    path = write(tmp_path, "c.xyz_label_conf", RAW_HEADER + "1 2 3 1001\n4 5 6 1001\n")
    with pytest.raises(CloudFormatError, match=r"line 4: expected 5 columns"):
        read_oakland_raw(path)


def test_non_numeric_token(tmp_path):
    path = write(tmp_path, "d.xyz_label_conf", raw_lines(5) + "1 2 abc 1001 2\n" + raw_lines(2))
    with pytest.raises(CloudFormatError, match=r"d\.xyz_label_conf: line 6: column 3 \(z\): 'abc' is not a number"):
        read_oakland_raw(path)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_coordinate(tmp_path, bad):
    path = write(tmp_path, "e.xyz_label_conf", RAW_HEADER + raw_lines(2) + f"1 {bad} 3 1001 2\n")
    with pytest.raises(CloudFormatError, match=r"e\.xyz_label_conf: line 6: coordinate is not finite"):
        read_oakland_raw(path)


def test_non_integer_label(tmp_path):
    path = write(tmp_path, "f.xyz_label_conf", raw_lines(2) + "1 2 3 1001.5 2\n")
    with pytest.raises(CloudFormatError, match=r"line 3: label_id must be an integer"):
        read_oakland_raw(path)


@pytest.mark.parametrize("text", ["", RAW_HEADER, "\n\n  \n"])
def test_empty_file(tmp_path, text):
    path = write(tmp_path, "g.xyz_label_conf", text)
    with pytest.raises(CloudFormatError, match=r"g\.xyz_label_conf: no points"):
        read_oakland_raw(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CloudFormatError, match=r"nope\.xyz_label_conf: no such file"):
        read_oakland_raw(tmp_path / "nope.xyz_label_conf")
    with pytest.raises(CloudFormatError, match=r"nope\.pcd: no such file"):
        read_cloud(tmp_path / "nope.pcd")
    (tmp_path / "dir.npy").mkdir()
    with pytest.raises(CloudFormatError, match="is a directory"):
        read_cloud(tmp_path / "dir.npy")


# --------------------------------------------------------------------------- node features


NODE_HEADER = "# Thu Nov  6 18:22:24 2008\n\n# format: x y z node_id node_label [features]\n"


def node_line(i, label):
    feats = " ".join(f"{0.1 * k + i:.3f}" for k in range(9))
    return f"{158 + i}.99 132 3.76 {i} {label} {feats} 1\n"


def test_node_features(tmp_path):
    text = NODE_HEADER + node_line(0, 1400) + node_line(1, 1004) + node_line(2, 1200)
    cloud = read_node_features(write(tmp_path, "h.node_features", text))
    assert cloud.labels.tolist() == [1400, 1004, 1200]
    assert cloud.fields["node_id"].tolist() == [0, 1, 2] and cloud.fields["node_id"].dtype == np.int64
    assert cloud.fields["features"].shape == (3, 10)
    np.testing.assert_allclose(cloud.fields["features"][1, :3], [1.0, 1.1, 1.2])
    assert (cloud.fields["features"][:, 9] == 1).all()
    np.testing.assert_array_equal(cloud.points[0], [158.99, 132.0, 3.76])


def test_node_features_wrong_columns(tmp_path):
    text = NODE_HEADER + node_line(0, 1400) + node_line(1, 1004).replace(" 1\n", "\n")
    with pytest.raises(CloudFormatError, match=r"i\.node_features: line 5: expected 15 columns .* found 14"):
        read_node_features(write(tmp_path, "i.node_features", text))


# --------------------------------------------------------------------------- PCD


def pcd_header(fields, size, type_, count, n, data="ascii"):
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION .7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, size))}\n"
        f"TYPE {' '.join(type_)}\nCOUNT {' '.join(map(str, count))}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )


def float_bits(colour):
    """The float32 whose bit pattern is the packed colour (what PCL writes)."""
    return float(np.array([colour], dtype=np.uint32).view(np.float32)[0])


def test_pcd_ascii_with_rgb(tmp_path):
    # rgb as an integer (am.pcd style) and as a float whose bits are the colour (PCL style).
    body = (
        "221.12 257.69 8.31 65280\n"
        f"220.95 257.2 7.67 {float_bits(16777215)!r}\n"
        f"1 2 3 {float_bits(0xFF0000FF)!r}\n"
        "4 5 6 205\n"
    )
    path = write(tmp_path, "j.pcd", pcd_header("x y z rgb".split(), [4] * 4, "FFFF", [1] * 4, 4) + body)
    cloud = read_pcd(path)
    np.testing.assert_array_equal(cloud.points[0], [221.12, 257.69, 8.31])  # no float32 rounding
    assert cloud.fields["rgb"].dtype == np.uint32
    assert cloud.fields["rgb"].tolist() == [65280, 16777215, 0xFF0000FF, 205]
    assert cloud.labels is None and set(cloud.fields) == {"rgb"}


def test_pcd_ascii_other_fields(tmp_path):
    header = pcd_header(["x", "y", "z", "intensity", "normal"], [4, 4, 4, 2, 4], "FFFUF", [1, 1, 1, 1, 3], 2)
    body = "1 2 3 7 0 0 1\n4 5 6 9 1 0 0\n"
    cloud = read_cloud(write(tmp_path, "k.pcd", header + body))
    assert cloud.fields["intensity"].dtype == np.uint16 and cloud.fields["intensity"].tolist() == [7, 9]
    assert cloud.fields["normal"].shape == (2, 3) and cloud.fields["normal"].dtype == np.float32


def test_pcd_ascii_bad_line(tmp_path):
    header = pcd_header("x y z rgb".split(), [4] * 4, "FFFF", [1] * 4, 3)
    path = write(tmp_path, "l.pcd", header + "1 2 3 205\n1 2 205\n1 2 3 205\n")
    with pytest.raises(CloudFormatError, match=r"l\.pcd: line 13: expected 4 columns \(x y z rgb\), found 3"):
        read_pcd(path)


def test_pcd_points_mismatch(tmp_path):
    header = pcd_header("x y z".split(), [4] * 3, "FFF", [1] * 3, 3)
    with pytest.raises(CloudFormatError, match="POINTS 3 but the file holds 2"):
        read_pcd(write(tmp_path, "m.pcd", header + "1 2 3\n4 5 6\n"))


def test_pcd_nan_point(tmp_path):
    header = pcd_header("x y z".split(), [4] * 3, "FFF", [1] * 3, 2)
    with pytest.raises(CloudFormatError, match=r"line 13: coordinate is not finite"):
        read_pcd(write(tmp_path, "n.pcd", header + "1 2 3\nnan nan nan\n"))


@pytest.mark.parametrize(
    ("header", "pattern"),
    [
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "SIZE has 2 entries"),
        ("VERSION .7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z' field"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "no DATA line"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "unsupported TYPE F with SIZE 3"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA ascii\n", "no points"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 1\nDATA ascii\n1 2 3\n", "does not match POINTS"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n", "not supported"),
        ("1 2 3\n", "unexpected PCD header line"),
    ],
)
def test_pcd_bad_header(tmp_path, header, pattern):
    with pytest.raises(CloudFormatError, match=pattern) as info:
        read_pcd(write(tmp_path, "o.pcd", header))
    assert str(info.value).startswith("o.pcd: ")


def binary_records():
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4"), ("label", "<u2"), ("n", "<f8", (2,))])
    rec = np.zeros(3, dtype=dtype)
    rec["x"], rec["y"], rec["z"] = [1.5, -2.25, 300.0], [4.0, 5.0, 6.0], [0.0, 0.5, 1e-3]
    rec["rgb"] = np.array([65280, 8421504, 0xFF0000FF], dtype=np.uint32).view(np.float32)
    rec["label"] = [1, 2, 65535]
    rec["n"] = [[0.5, 1.0], [2.0, 3.0], [-1.0, 1e10]]
    header = pcd_header(["x", "y", "z", "rgb", "label", "n"], [4, 4, 4, 4, 2, 8], "FFFFUF", [1, 1, 1, 1, 1, 2], 3, "binary")
    return rec, header.encode()


def test_pcd_binary_round_trip(tmp_path):
    rec, header = binary_records()
    assert rec.dtype.itemsize == 34  # packed, no alignment padding
    path = tmp_path / "p.pcd"
    path.write_bytes(header + rec.tobytes())
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float64))
    assert cloud.points.dtype == np.float64
    assert cloud.fields["rgb"].dtype == np.uint32
    assert cloud.fields["rgb"].tolist() == [65280, 8421504, 0xFF0000FF]
    assert cloud.fields["label"].dtype == np.uint16 and cloud.fields["label"].tolist() == [1, 2, 65535]
    np.testing.assert_array_equal(cloud.fields["n"], rec["n"])
    assert cloud.labels is None


def test_pcd_binary_padding_field_is_dropped(tmp_path):
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,))])
    rec = np.zeros(2, dtype=dtype)
    rec["x"] = [1, 2]
    header = pcd_header(["x", "y", "z", "_"], [4, 4, 4, 1], "FFFU", [1, 1, 1, 4], 2, "binary").encode()
    path = tmp_path / "q.pcd"
    path.write_bytes(header + rec.tobytes())
    cloud = read_pcd(path)
    assert cloud.points[:, 0].tolist() == [1.0, 2.0] and cloud.fields == {}


def test_pcd_binary_truncated(tmp_path):
    rec, header = binary_records()
    path = tmp_path / "r.pcd"
    path.write_bytes(header + rec.tobytes()[:-5])
    with pytest.raises(CloudFormatError, match=r"r\.pcd: binary data truncated: .* 102 bytes expected .* found 97"):
        read_pcd(path)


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


def test_read_cloud_dispatch(tmp_path):
    raw = read_cloud(write(tmp_path, "x.XYZ_LABEL_CONF", raw_lines(3)))
    assert raw.labels.tolist() == [1203] * 3
    nodes = read_cloud(write(tmp_path, "x.node_features", NODE_HEADER + node_line(0, 1100)))
    assert nodes.labels.tolist() == [1100]


@pytest.mark.parametrize("name", ["a.las", "b.LAZ"])
def test_las_not_supported(tmp_path, name):
    with pytest.raises(CloudFormatError, match="LAS/LAZ input is not supported yet"):
        read_cloud(tmp_path / name)


@pytest.mark.parametrize("name", ["cloud.ply", "cloud"])
def test_unknown_suffix_lists_supported(tmp_path, name):
    with pytest.raises(CloudFormatError, match="unknown suffix") as info:
        read_cloud(tmp_path / name)
    assert all(s in str(info.value) for s in SUPPORTED_SUFFIXES)
