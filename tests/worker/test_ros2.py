"""ROS 2 PointCloud2 scans (CDR, as zenoh-bridge-ros2dds and rmw_zenoh carry them): decoded
through the fields the message names, told apart from msgpack clouds, refused with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from worker.messages import (
    MessageError,
    decode_cloud,
    decode_pointcloud2,
    decode_scan,
    encode_cloud,
    encode_pointcloud2_labels,
    is_cdr,
    ros_header,
    typestore,
)

PC2 = "sensor_msgs/msg/PointCloud2"
FLOAT32, FLOAT64, UINT8 = 7, 8, 2
RNG = np.random.default_rng(3)
POINTS = (RNG.random((24, 3)) * 10).astype(np.float32)


def pointcloud2(points, *, layout, height=1, bigendian=False, cdr_little=True, frame="lidar", stamp=(5, 250_000_000), data_cut=0, row_pad=0, claim=None):
    """A CDR PointCloud2 of ``points`` in one of the layouts of the tests: ``layout`` is a list of
    (name, offset, datatype) and the point_step; ``claim``, fields the message names instead."""
    ts = typestore()
    T = ts.types
    fields, step = layout
    order = ">" if bigendian else "<"
    kinds = {FLOAT32: "f4", FLOAT64: "f8", UINT8: "u1", 99: "u1"}
    dt = np.dtype({"names": [f[0] for f in fields], "formats": [order + kinds[f[2]] for f in fields], "offsets": [f[1] for f in fields], "itemsize": step})
    rows = np.zeros(len(points), dt)
    for i, name in enumerate("xyz"):
        if name in dt.names:
            rows[name] = points[:, i]
    if "intensity" in dt.names:
        rows["intensity"] = np.arange(len(points))
    width = len(points) // height
    raw = rows.view(np.uint8).reshape(height, width * step)
    raw = np.hstack([raw, np.full((height, row_pad), 0xAB, np.uint8)]).reshape(-1)
    if data_cut:
        raw = raw[:-data_cut]
    msg = T[PC2](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1]), frame_id=frame),
        height=height, width=width,
        fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in (claim or fields)],
        is_bigendian=bigendian, point_step=step, row_step=width * step + row_pad, data=raw, is_dense=True,
    )
    return bytes(ts.serialize_cdr(msg, PC2, little_endian=cdr_little))


PACKED = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], 12)
# the layout of many lidar drivers: padding after z, an intensity, point_step 32
SPREAD = ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32), ("ring", 20, UINT8)], 32)
SHUFFLED64 = ([("z", 0, FLOAT64), ("intensity", 8, FLOAT32), ("x", 16, FLOAT64), ("y", 24, FLOAT64)], 32)


@pytest.mark.parametrize(
    ("layout", "kw"),
    [
        (PACKED, {}),
        (SPREAD, {"height": 4, "row_pad": 8}),
        (SPREAD, {"bigendian": True, "cdr_little": False}),
        (SHUFFLED64, {"height": 2}),
    ],
    ids=["packed", "offsets-intensity-organised", "big-endian", "float64-shuffled"],
)
def test_a_pointcloud2_gives_the_points_of_the_msgpack_path(layout, kw):
    data = pointcloud2(POINTS, layout=layout, **kw)
    assert data[:2] == (b"\x00\x01" if kw.get("cdr_little", True) else b"\x00\x00")
    cloud = decode_scan(data)
    same = decode_scan(encode_cloud("lidar", cloud.seq, POINTS, stamp=cloud.stamp))
    assert cloud.points.dtype == np.float32 and np.array_equal(cloud.points, same.points)
    assert (cloud.frame, cloud.seq, cloud.stamp) == ("lidar", 5_250_000_000, 5.25)
    assert cloud.ros.height * cloud.ros.width == len(POINTS)


def test_cdr_and_msgpack_are_told_apart():
    assert is_cdr(pointcloud2(POINTS, layout=PACKED))
    assert not is_cdr(encode_cloud("a", 1, POINTS))
    assert decode_scan(encode_cloud("a", 1, POINTS)).ros is None
    with pytest.raises(MessageError) as e:
        decode_scan(b"\x00\x01\x00\x00garbage")
    assert e.value.reason == "cdr"
    with pytest.raises(MessageError) as e:
        decode_scan(b"\x93\x01\x02\x03")  # a msgpack array, not a map
    assert e.value.reason == "schema"


def test_nan_points_are_not_labelled_but_keep_their_place():
    pts = POINTS.copy()
    pts[[2, 7, 19]] = np.nan
    cloud = decode_pointcloud2(pointcloud2(pts, layout=SPREAD, height=4))
    assert len(cloud.points) == len(pts) - 3 and np.isfinite(cloud.points).all()
    full = cloud.ros.full_labels(np.arange(len(cloud.points), dtype=np.uint8))
    assert len(full) == len(pts) and (full[[2, 7, 19]] == 255).all()
    assert np.array_equal(full[cloud.ros.keep], np.arange(len(cloud.points)))
    # the answer as a PointCloud2: every point in its place, with a uint8 label field
    answer = typestore().deserialize_cdr(encode_pointcloud2_labels(cloud, full), PC2)
    assert (answer.height, answer.width) == (4, 6)
    label = next(f for f in answer.fields if f.name == "label")
    assert label.datatype == UINT8
    got = np.frombuffer(answer.data.tobytes(), np.uint8).reshape(-1, answer.point_step)[:, label.offset]
    assert np.array_equal(got, full)
    with pytest.raises(MessageError) as e:
        decode_pointcloud2(pointcloud2(np.full_like(pts, np.nan), layout=PACKED))
    assert e.value.reason == "nan"


@pytest.mark.parametrize(
    ("make", "reason", "words"),
    [
        (lambda: pointcloud2(POINTS, layout=SPREAD, data_cut=5), "truncated", "needs"),
        (lambda: pointcloud2(POINTS, layout=([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("intensity", 8, FLOAT32)], 12)), "fields", "lacks z"),
        (lambda: pointcloud2(POINTS, layout=([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, 99)], 12)), "datatype", "unknown datatype 99"),
        (lambda: pointcloud2(POINTS, layout=([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, UINT8)], 12)), "datatype", "FLOAT32"),
        (lambda: pointcloud2(POINTS, layout=PACKED, claim=[("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 10, FLOAT32)]), "fields", "point_step"),
    ],
    ids=["truncated", "missing-z", "unknown-datatype", "integer-z", "field-past-point-step"],
)
def test_bad_pointcloud2_is_refused_with_its_reason(make, reason, words):
    with pytest.raises(MessageError) as e:
        decode_scan(make())
    assert e.value.reason == reason and words in str(e.value)


def test_a_zero_stamp_gives_the_same_seq_to_every_hasher():
    a = pointcloud2(POINTS, layout=PACKED, stamp=(0, 0), frame="")
    assert decode_pointcloud2(a).seq == decode_pointcloud2(a).seq
    assert decode_pointcloud2(a).frame == "pointcloud2"
    assert decode_pointcloud2(pointcloud2(POINTS[:12], layout=PACKED, stamp=(0, 0))).seq != decode_pointcloud2(a).seq


def test_a_msgpack_scan_can_be_answered_as_a_pointcloud2():
    cloud = decode_cloud(encode_cloud("a", 3, POINTS, stamp=2.5))
    back = decode_pointcloud2(encode_pointcloud2_labels(cloud, np.zeros(len(POINTS), np.uint8)))
    assert np.array_equal(back.points, POINTS) and back.frame == "a" and back.stamp == 2.5
    assert ros_header("a", 2.5).stamp.nanosec == 500_000_000


def test_the_hasher_counts_a_bad_pointcloud2_and_queues_a_good_one():
    from types import SimpleNamespace

    from worker.bus import Keys
    from worker.hasher import Hasher

    def sample(data):
        return SimpleNamespace(key_expr="unit/scan/lidar", payload=SimpleNamespace(to_bytes=lambda: data))

    hasher = Hasher(None, Keys("unit"), workers=1)
    hasher._on_scan(sample(pointcloud2(POINTS, layout=SPREAD, data_cut=1)))
    hasher._on_scan(sample(pointcloud2(POINTS, layout=([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, 99)], 12))))
    assert hasher.stats.rejected == {"scan:truncated": 1, "scan:datatype": 1}
    hasher._on_scan(sample(pointcloud2(POINTS, layout=SPREAD)))
    sensor, cloud, _ = hasher._scans.get_nowait()
    assert sensor == "lidar" and np.array_equal(cloud.points, POINTS)


def test_a_pointcloud2s_intensity_comes_as_a_field_of_its_finite_points():
    points = POINTS.copy()
    points[3] = np.nan
    cloud = decode_pointcloud2(pointcloud2(points, layout=SPREAD))
    # the helper writes intensity 0, 1, 2, ...: the NaN point's is left out with it; "ring" is no attribute
    assert set(cloud.fields) == {"intensity"}
    np.testing.assert_array_equal(cloud.fields["intensity"], np.delete(np.arange(len(points)), 3).astype(np.float32))
    assert decode_pointcloud2(pointcloud2(POINTS, layout=PACKED)).fields == {}
