"""The PCD reader (stacklsh.io.pcd): ascii, binary and binary_compressed files read back every
field; malformed or hostile files fail with a CloudFormatError that names the file."""

from __future__ import annotations

import struct

import lzf
import numpy as np
import pypcd4
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stacklsh.io import CloudFormatError, pcd_bytes, read_cloud, read_pcd


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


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
    path = write(tmp_path, "j.pcd", pcd_header(["x", "y", "z", "rgb"], [4] * 4, "FFFF", [1] * 4, 4) + body)
    cloud = read_pcd(path)
    np.testing.assert_array_equal(cloud.points[0], [221.12, 257.69, 8.31])  # no float32 rounding
    assert cloud.fields["rgb"].dtype == np.uint32
    assert cloud.fields["rgb"].tolist() == [65280, 16777215, 0xFF0000FF, 205]
    assert cloud.labels is None and set(cloud.fields) == {"rgb", "red", "green", "blue"}
    # the channels as PCL packs them (0x00RRGGBB), under the names the attributes read
    assert cloud.fields["red"].tolist() == [0, 255, 0, 0] and cloud.fields["green"].tolist() == [255, 255, 0, 0]
    assert cloud.fields["blue"].tolist() == [0, 255, 255, 205] and cloud.fields["red"].dtype == np.uint8


def test_pcd_ascii_other_fields(tmp_path):
    header = pcd_header(["x", "y", "z", "intensity", "normal"], [4, 4, 4, 2, 4], "FFFUF", [1, 1, 1, 1, 3], 2)
    body = "1 2 3 7 0 0 1\n4 5 6 9 1 0 0\n"
    cloud = read_cloud(write(tmp_path, "k.pcd", header + body))
    assert cloud.fields["intensity"].dtype == np.uint16 and cloud.fields["intensity"].tolist() == [7, 9]
    assert cloud.fields["normal"].shape == (2, 3) and cloud.fields["normal"].dtype == np.float32


def test_pcd_ascii_bad_line(tmp_path):
    header = pcd_header(["x", "y", "z", "rgb"], [4] * 4, "FFFF", [1] * 4, 3)
    path = write(tmp_path, "l.pcd", header + "1 2 3 205\n1 2 205\n1 2 3 205\n")
    with pytest.raises(CloudFormatError, match=r"l\.pcd: line 13: expected 4 columns \(x y z rgb\), found 3"):
        read_pcd(path)


def test_pcd_points_mismatch(tmp_path):
    header = pcd_header(["x", "y", "z"], [4] * 3, "FFF", [1] * 3, 3)
    with pytest.raises(CloudFormatError, match="POINTS 3 but the file holds 2"):
        read_pcd(write(tmp_path, "m.pcd", header + "1 2 3\n4 5 6\n"))


def test_pcd_nan_point(tmp_path):
    # a partly NaN or an infinite coordinate is refused, at its line (past the rows without a return too)
    header = pcd_header(["x", "y", "z"], [4] * 3, "FFF", [1] * 3, 3)
    with pytest.raises(CloudFormatError, match=r"line 14: coordinate is not finite"):
        read_pcd(write(tmp_path, "n.pcd", header + "nan nan nan\n1 2 3\n4 nan 6\n"))
    with pytest.raises(CloudFormatError, match=r"line 12: coordinate is not finite \(inf"):
        read_pcd(write(tmp_path, "i.pcd", header + "inf 2 3\n1 2 3\n4 5 6\n"))


def test_pcd_rows_without_a_return_are_no_points(tmp_path):
    # PCL's invalid point, x, y and z NaN: an organised cloud's pixel without a return
    header = pcd_header(["x", "y", "z", "intensity"], [4] * 4, "FFFF", [1] * 4, 4)
    cloud = read_pcd(write(tmp_path, "o.pcd", header + "nan nan nan 0\n1 2 3 10\nnan nan nan 0\n4 5 6 20\n"))
    assert cloud.points.tolist() == [[1, 2, 3], [4, 5, 6]] and cloud.fields["intensity"].tolist() == [10, 20]
    assert cloud.rows.tolist() == [1, 3] and cloud.file_rows == 4
    assert cloud.on_file_rows(np.array([7, 8], np.uint8), 255).tolist() == [255, 7, 255, 8]
    binary = tmp_path / "b.pcd"
    binary.write_bytes(pcd_bytes(np.array([[np.nan] * 3, [1.0, 2.0, 3.0]]), np.array([0, 5])))
    read = read_pcd(binary)
    assert read.points.tolist() == [[1, 2, 3]] and read.fields["label"].tolist() == [5] and read.rows.tolist() == [1]
    assert read_pcd(write(tmp_path, "d.pcd", header + "1 2 3 1\n4 5 6 2\n7 8 9 3\n1 1 1 4\n")).rows is None
    with pytest.raises(CloudFormatError, match=r"no point has coordinates: x, y and z are NaN \(no return\) in all 4 rows"):
        read_pcd(write(tmp_path, "e.pcd", header + "nan nan nan 0\n" * 4))


@pytest.mark.parametrize(
    ("header", "pattern"),
    [
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "SIZE has 2 entries"),
        ("VERSION .7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z' field"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "no DATA line"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "unsupported TYPE F with SIZE 3"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA ascii\n", "no points"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 1\nDATA ascii\n1 2 3\n", "does not match POINTS"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n", "8 bytes of sizes expected"),
        ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA zipped\n", "unknown DATA kind 'zipped'"),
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


# --------------------------------------------------------------------------- binary_compressed

_PCD_TYPE = {"f": "F", "i": "I", "u": "U"}


def compressed_body(columns) -> bytes:
    """What PCL writes after ``DATA binary_compressed``, from the PCD spec: the compressed and the
    uncompressed size (little-endian uint32), then LZF of each field's values of every point in
    turn (a field of COUNT c as its (N, c) rows)."""
    raw = b"".join(np.ascontiguousarray(values).tobytes() for values in columns.values())
    packed = lzf.compress(raw, len(raw) * 3 // 2 + 16) if raw else b""  # PCL's room: 1.5 times the data
    return struct.pack("<II", len(packed), len(raw)) + packed


def compressed_header(columns, n: int) -> bytes:
    """The header of ``columns`` (name -> (N,) or (N, COUNT) array) for ``DATA binary_compressed``."""
    arrays = [np.asarray(v) for v in columns.values()]
    return pcd_header(
        list(columns), [a.dtype.itemsize for a in arrays], [_PCD_TYPE[a.dtype.kind] for a in arrays],
        [1 if a.ndim == 1 else a.shape[1] for a in arrays], n, "binary_compressed",
    ).encode()


def random_columns(n: int, xyz: str, seed: int = 0) -> dict:
    """x y z of ``xyz``, a packed rgb (float32 bits), uint8 labels, uint32 ids, int16 offsets and a
    float64 normal of COUNT 3: every byte random but the finite coordinates and normals."""
    rng = np.random.default_rng(seed)

    def any_bits(dtype):
        return rng.integers(0, 256, size=n * np.dtype(dtype).itemsize, dtype=np.uint8).view(dtype)

    columns = {axis: (rng.normal(size=n) * 1000).astype(xyz) for axis in "xyz"}
    columns |= {"rgb": any_bits("<f4"), "label": any_bits("u1"), "id": any_bits("<u4"), "offset": any_bits("<i2")}
    columns["normal"] = rng.normal(size=(n, 3))
    return columns


def assert_read_back(cloud, columns):
    """Every field of ``columns`` in ``cloud`` as read_pcd gives it: x y z as float64 points,
    rgb as the uint32 bits of its float32, the rest with their declared dtype and shape; a row
    whose x, y and z are NaN (no return) is no point."""
    if cloud.rows is not None:
        columns = {name: np.asarray(values)[cloud.rows] for name, values in columns.items()}
    n = len(columns["x"])
    np.testing.assert_array_equal(cloud.points, np.column_stack([columns[a] for a in "xyz"]).astype(np.float64))
    assert cloud.points.dtype == np.float64 and cloud.labels is None
    packed = "rgb" in columns and np.ndim(columns["rgb"]) == 1
    # and a packed rgb's channels, as the attributes read them
    assert set(cloud.fields) == set(columns) - set("xyz") | ({"red", "green", "blue"} if packed else set())
    if packed:
        np.testing.assert_array_equal(cloud.fields["green"], (cloud.fields["rgb"] >> 8) & 0xFF)
    for name, values in columns.items():
        if name in ("x", "y", "z"):
            continue
        got = cloud.fields[name]
        want = np.asarray(values).view(np.uint32) if name == "rgb" else np.asarray(values)
        assert got.dtype == want.dtype and got.shape == want.shape == (n, *want.shape[1:]), name
        assert got.tobytes() == want.tobytes(), name  # bit for bit, NaNs too
        assert got.flags.writeable, name


@pytest.mark.parametrize("xyz", ["<f4", "<f8"])
@pytest.mark.parametrize("n", [1, 2, 3, 257, 5000])
def test_pcd_binary_compressed_reads_every_field(tmp_path, n, xyz):
    columns = random_columns(n, xyz, seed=n)
    path = tmp_path / "c.pcd"
    path.write_bytes(compressed_header(columns, n) + compressed_body(columns))
    assert_read_back(read_cloud(path), columns)


@pytest.mark.parametrize("n", [2, 64, 5000])
@pytest.mark.parametrize("label", ["u1", "<u4"])
@pytest.mark.parametrize("xyz", ["<f4", "<f8"])
def test_pcd_binary_compressed_of_pypcd4_reads_back(tmp_path, n, label, xyz):
    """pypcd4 writes the file (an independent writer; COUNT 1 fields only, as it lays a field of
    COUNT c out otherwise than PCL); data that LZF compresses, so that it does not fall back to binary."""
    i = np.arange(n)
    colour = np.array([0x00FF00, 0x808080, 0xFF0000FF], dtype=np.uint32)[i % 3]
    columns = {
        "x": (i * 0.25).astype(xyz), "y": (i % 7 - 3.5).astype(xyz), "z": np.full(n, 1e-3, dtype=xyz),
        "rgb": colour.view(np.float32), "label": (i % 5).astype(label), "intensity": np.sqrt(i).astype(np.float64),
    }
    path = tmp_path / "p.pcd"
    pypcd4.PointCloud.from_points(list(columns.values()), list(columns), [v.dtype for v in columns.values()]).save(
        path, encoding=pypcd4.Encoding.BINARY_COMPRESSED
    )
    assert b"\nDATA binary_compressed\n" in path.read_bytes()
    assert_read_back(read_pcd(path), columns)


def test_pcd_binary_compressed_padding_fields_are_not_stored(tmp_path):
    """As PCL writes and reads it, a padding field ``_`` of the header has no bytes in the data."""
    columns = {axis: np.array([1.0, 2.0], dtype="<f4") * k for k, axis in enumerate("xyz", 1)}
    header = pcd_header(["x", "_", "y", "z", "_"], [4, 1, 4, 4, 2], "FUFFU", [1, 4, 1, 1, 3], 2, "binary_compressed")
    path = tmp_path / "q.pcd"
    path.write_bytes(header.encode() + compressed_body(columns))
    cloud = read_pcd(path)
    assert cloud.points.tolist() == [[1, 2, 3], [2, 4, 6]] and cloud.fields == {}


def test_pcd_binary_compressed_without_points_is_refused_as_every_pcd_is(tmp_path):
    columns = {axis: np.zeros(0, dtype="<f4") for axis in "xyz"}
    path = tmp_path / "e.pcd"
    path.write_bytes(compressed_header(columns, 0) + compressed_body(columns))
    with pytest.raises(CloudFormatError, match=r"^e\.pcd: line 10: no points \(POINTS is 0\)"):
        read_pcd(path)


def test_pcd_binary_compressed_trailing_bytes_are_ignored_as_in_binary(tmp_path):
    columns = random_columns(10, "<f4")
    path = tmp_path / "t.pcd"
    path.write_bytes(compressed_header(columns, 10) + compressed_body(columns) + b"\n\0garbage")
    assert_read_back(read_pcd(path), columns)


def _sized(body: bytes, compressed: int | None = None, uncompressed: int | None = None) -> bytes:
    """``body`` with its size words replaced where given."""
    c, u = struct.unpack_from("<II", body)
    return struct.pack("<II", c if compressed is None else compressed, u if uncompressed is None else uncompressed) + body[8:]


XYZ3 = {axis: np.array([1.0, 2.0, 3.0], dtype="<f4") + k for k, axis in enumerate("xyz")}  # 36 bytes uncompressed
BODY3 = compressed_body(XYZ3)


@pytest.mark.parametrize(
    ("body", "pattern"),
    [
        pytest.param(b"", r" truncated: 8 bytes of sizes expected after the DATA line, found 0", id="empty"),
        pytest.param(BODY3[:5], r" truncated: 8 bytes of sizes expected after the DATA line, found 5", id="cut-sizes"),
        pytest.param(BODY3[:-3], rf" truncated: {len(BODY3) - 8} compressed bytes expected after the sizes, found {len(BODY3) - 11}", id="cut"),
        pytest.param(_sized(BODY3, uncompressed=37), r" says it holds 37 bytes, but POINTS 3 x 12 bytes \(the fields other than _\) = 36", id="more"),
        pytest.param(_sized(BODY3, uncompressed=35), r" says it holds 35 bytes", id="less"),
        pytest.param(_sized(BODY3, uncompressed=2**32 - 1), r" says it holds 4294967295 bytes", id="most"),
        pytest.param(_sized(BODY3, compressed=2**32 - 1), r" truncated: 4294967295 compressed bytes expected after the sizes", id="longer"),
        pytest.param(_sized(BODY3, compressed=0), r": 0 compressed bytes cannot hold 36 \(LZF gives back at most 88 bytes a byte\)", id="none"),
        pytest.param(_sized(BODY3, compressed=len(BODY3) - 12), r" is corrupt: its \d+ compressed bytes do not decompress to the 36 bytes", id="shorter"),
        pytest.param(BODY3[:8] + b"\xff" * (len(BODY3) - 8), r" is corrupt", id="back-reference-before-the-start"),
        pytest.param(struct.pack("<II", 3, 36) + b"\x1fab", r" is corrupt", id="literal-run-past-the-end"),
        pytest.param(struct.pack("<II", 5, 36) + b"\x03abcd", r" is corrupt", id="decodes-to-4-bytes"),
    ],
)
def test_pcd_binary_compressed_hostile_body(tmp_path, body, pattern):
    path = tmp_path / "h.pcd"
    path.write_bytes(compressed_header(XYZ3, 3) + body)
    with pytest.raises(CloudFormatError, match=rf"^h\.pcd: binary_compressed data{pattern}"):
        read_pcd(path)


def test_pcd_binary_compressed_lying_point_count_allocates_nothing_big(tmp_path):
    """300 million points of 12 bytes fit in the size word (3.6 GB), not in a 28-byte body: refused
    before anything is decompressed. A record numpy cannot lay out is refused too."""
    need = 300_000_000 * 12
    path = tmp_path / "big.pcd"
    path.write_bytes(compressed_header(XYZ3, 300_000_000) + _sized(BODY3, uncompressed=need))
    with pytest.raises(CloudFormatError, match=rf"^big\.pcd: binary_compressed data: {len(BODY3) - 8} compressed bytes cannot hold {need}"):
        read_pcd(path)
    header = pcd_header(["x", "y", "z", "n"], [4, 4, 4, 8], "FFFF", [1, 1, 1, 2**28], 1, "binary_compressed")
    path.write_bytes(header.encode() + BODY3)
    with pytest.raises(CloudFormatError, match=r"^big\.pcd: line 6: SIZE x COUNT of the fields make a point of 2\*\*31 bytes"):
        read_pcd(path)


@pytest.mark.filterwarnings("error")
def test_pcd_binary_compressed_nan_point(tmp_path):
    signalling_nan = np.array([0x7FA00000], dtype=np.uint32).view("<f4")[0]  # refused without a warning as it is cast
    columns = {"x": np.array([1.0, signalling_nan], dtype="<f4"), "y": np.zeros(2, "<f4"), "z": np.zeros(2, "<f4")}
    path = tmp_path / "n.pcd"
    path.write_bytes(compressed_header(columns, 2) + compressed_body(columns))
    with pytest.raises(CloudFormatError, match=r"^n\.pcd: coordinate is not finite \(nan, 0.0, 0.0\)"):
        read_pcd(path)


@st.composite
def compressed_files(draw):
    """A binary_compressed file of a random layout (COUNT 1 fields, which pypcd4 reads as PCL
    does), its columns, and what was done to it: nothing, trailing bytes, or a cut, changed
    bytes, other size words, another point count or a random body."""
    n = draw(st.integers(1, 40))
    xyz = draw(st.sampled_from(["<f4", "<f8"]))
    extra = draw(st.lists(st.sampled_from(["<f4", "<f8", "u1", "<u2", "<u4", "<u8", "i1", "<i2", "<i4", "<i8"]), max_size=3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    columns = {axis: rng.normal(size=n).astype(xyz) for axis in "xyz"}
    for k, dtype in enumerate(extra):
        columns[f"f{k}"] = rng.integers(0, 256, size=n * np.dtype(dtype).itemsize, dtype=np.uint8).view(dtype)
    header, body = compressed_header(columns, n), compressed_body(columns)
    change = draw(st.sampled_from(["none", "append", "cut", "bytes", "sizes", "points", "random"]))
    if change == "append":
        body += draw(st.binary(min_size=1, max_size=64))
    elif change == "cut":
        body = body[: draw(st.integers(0, len(body) - 1))]
    elif change == "bytes":
        body = bytearray(body)
        for _ in range(draw(st.integers(1, 4))):
            body[draw(st.integers(0, len(body) - 1))] = draw(st.integers(0, 255))
        body = bytes(body)
    elif change == "sizes":
        word = st.one_of(st.integers(0, 2**32 - 1), st.integers(0, len(body) + 64))
        body = _sized(body, draw(st.none() | word), draw(st.none() | word))
    elif change == "points":
        points = draw(st.integers(0, 2**40))
        header = header.replace(f"WIDTH {n}\n".encode(), f"WIDTH {points}\n".encode())
        header = header.replace(f"POINTS {n}\n".encode(), f"POINTS {points}\n".encode())
    elif change == "random":
        body = draw(st.binary(max_size=200))
    return header + body, columns, change


@settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(compressed_files())
def test_pcd_binary_compressed_random_files_read_right_or_raise_cloud_format_error(tmp_path_factory, case):
    """Whatever the body or the point count, a CloudFormatError naming the file or a right read:
    the columns written where the data is theirs, else what pypcd4 reads from the same bytes."""
    data, columns, change = case
    path = tmp_path_factory.mktemp("random") / "r.pcd"
    path.write_bytes(data)
    try:
        cloud = read_pcd(path)
    except CloudFormatError as exc:
        assert str(exc).startswith("r.pcd: ")
        return
    if change in ("none", "append"):
        assert_read_back(cloud, columns)
    else:
        theirs = pypcd4.PointCloud.from_path(path).pc_data
        assert_read_back(cloud, {name: theirs[name] for name in theirs.dtype.names})


def test_pcd_bytes_is_a_pcd_pypcd4_reads_with_its_labels_and_read_pcd_bytes_reads_it_back(tmp_path):
    from stacklsh.io import TooManyPoints, pcd_bytes, read_pcd_bytes

    rng = np.random.default_rng(5)
    points = rng.uniform(-50, 50, (300, 3)) + [512_000.0, 5_400_000.0, 100.0]
    labels = rng.integers(0, 19, 300)
    data = pcd_bytes(points, labels)
    (tmp_path / "out.pcd").write_bytes(data)
    theirs = pypcd4.PointCloud.from_path(tmp_path / "out.pcd").pc_data  # another reader: PCL's own layout
    assert np.array_equal(np.column_stack([theirs["x"], theirs["y"], theirs["z"]]), points)
    assert np.array_equal(theirs["label"], labels) and theirs["label"].dtype == np.uint32
    ours = read_pcd_bytes(data, "out.pcd")
    assert np.array_equal(ours.points, points) and np.array_equal(ours.fields["label"], labels)
    with pytest.raises(TooManyPoints):
        read_pcd_bytes(data, "out.pcd", max_points=299)
    with pytest.raises(ValueError, match="labels"):
        pcd_bytes(points, np.full(300, 256))
