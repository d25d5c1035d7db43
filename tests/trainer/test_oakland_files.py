"""Readers of trainer.oakland_files: good files round-trip, malformed files fail with clear messages."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh.io import SUPPORTED_SUFFIXES as CLOUD_SUFFIXES
from stacklsh.io import CloudFormatError, PointCloud
from trainer.oakland_files import SUPPORTED_SUFFIXES, read_cloud, read_node_features, read_oakland_raw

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


def test_missing_file(tmp_path):
    with pytest.raises(CloudFormatError, match=r"nope\.xyz_label_conf: no such file"):
        read_oakland_raw(tmp_path / "nope.xyz_label_conf")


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


# --------------------------------------------------------------------------- dispatch
# (the core's suffixes, and its refusals, are stacklsh.io.read_cloud's: tests/stacklsh/test_io.py)


def test_read_cloud_adds_the_oakland_formats_to_the_cores(tmp_path):
    assert SUPPORTED_SUFFIXES == (".xyz_label_conf", ".node_features", *CLOUD_SUFFIXES)
    raw = read_cloud(write(tmp_path, "x.XYZ_LABEL_CONF", raw_lines(3)))  # in any case, as the core's
    assert raw.labels.tolist() == [1203] * 3
    nodes = read_cloud(write(tmp_path, "x.node_features", NODE_HEADER + node_line(0, 1100)))
    assert nodes.labels.tolist() == [1100]
    np.save(tmp_path / "c.npy", np.ones((2, 3)))
    assert read_cloud(tmp_path / "c.npy").points.tolist() == [[1.0] * 3] * 2  # and the core's formats still
    for suffix in (".xyz_label_conf", ".node_features"):
        with pytest.raises(CloudFormatError, match="no such file"):
            read_cloud(tmp_path / f"missing{suffix}")
    with pytest.raises(CloudFormatError, match="unknown suffix") as info:
        read_cloud(tmp_path / "cloud.obj")
    assert all(s in str(info.value) for s in SUPPORTED_SUFFIXES)  # its own listed with the core's
