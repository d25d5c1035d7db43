"""Unit tests of the bus codec (worker.messages): round trips and every rejection reason.

No network: messages are built in memory and decoded directly.
"""

import msgpack
import numpy as np
import pytest

from stacklsh.codec import encode_array
from worker.messages import (
    MAX_MESSAGE_BYTES,
    MessageError,
    decode_cloud,
    decode_labels,
    encode_cloud,
    encode_labels,
    pack,
    unpack,
)

RNG = np.random.default_rng(7)
POINTS = RNG.normal(scale=10.0, size=(50, 3)).astype(np.float32)
LABELS = RNG.integers(0, 5, 50).astype(np.uint8)
LABELS[::9] = 255  # geometry-only points travel too


def cloud_doc(**changes):
    """A valid cloud map (arrays encoded), with ``changes`` applied (None removes a key)."""
    doc = {"frame": "scan-1", "seq": 3, "stamp": 12.5, "points": encode_array(POINTS), "labels": encode_array(LABELS)}
    for k, v in changes.items():
        if v is None:
            doc.pop(k, None)
        else:
            doc[k] = v
    return doc


def reason_of(data, **kwargs) -> str:
    with pytest.raises(MessageError) as info:
        decode_cloud(data, **kwargs)
    assert isinstance(info.value, ValueError)  # callers may catch ValueError
    return info.value.reason


# -- round trips ------------------------------------------------------------------------------
def test_cloud_round_trip_with_labels():
    points64 = POINTS.astype(np.float64)  # encode_cloud casts to float32
    data = encode_cloud("scan-1", 42, points64, LABELS, stamp=1234.25)
    assert isinstance(data, bytes)
    cloud = decode_cloud(data, require_labels=True)
    assert cloud.frame == "scan-1" and cloud.seq == 42 and cloud.stamp == 1234.25
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (50, 3)
    assert np.array_equal(cloud.points, POINTS)
    assert cloud.labels.dtype == np.uint8
    assert np.array_equal(cloud.labels, LABELS)


def test_cloud_round_trip_without_labels_and_default_stamp():
    cloud = decode_cloud(encode_cloud("f", 0, POINTS))
    assert cloud.labels is None
    assert cloud.stamp == 0.0 and isinstance(cloud.stamp, float)
    assert np.array_equal(cloud.points, POINTS)


def test_decode_cloud_takes_an_unpacked_map_and_casts_float64_points():
    doc = cloud_doc(points=encode_array(POINTS.astype(np.float64)), stamp=None)
    cloud = decode_cloud(doc)
    assert cloud.points.dtype == np.float32
    assert np.array_equal(cloud.points, POINTS)
    assert cloud.stamp == 0.0


def test_decode_cloud_accepts_memoryview_and_bytearray():
    data = encode_cloud("f", 1, POINTS)
    for view in (bytearray(data), memoryview(data)):
        assert np.array_equal(decode_cloud(view).points, POINTS)


def test_labels_round_trip_with_and_without_proba():
    proba = RNG.random((50, 5)).astype(np.float32)
    doc = decode_labels(encode_labels("scan-1", 9, LABELS, model_version=17, latency_ms=3.5, proba=proba))
    assert doc["frame"] == "scan-1" and doc["seq"] == 9
    assert doc["model_version"] == 17 and doc["latency_ms"] == 3.5
    assert doc["labels"].dtype == np.uint8 and np.array_equal(doc["labels"], LABELS)
    assert doc["proba"].dtype == np.float16 and doc["proba"].shape == (50, 5)
    assert np.array_equal(doc["proba"], proba.astype(np.float16))
    assert np.allclose(doc["proba"], proba, atol=1e-3)

    plain = decode_labels(encode_labels("scan-1", 9, LABELS, 17, 3.5))
    assert "proba" not in plain
    assert np.array_equal(plain["labels"], LABELS)


# -- rejections -------------------------------------------------------------------------------
def test_rejects_bytes_that_are_not_msgpack():
    assert reason_of(b"\xc1 not msgpack") == "not_msgpack"  # 0xc1 is never used by msgpack
    assert reason_of(b"") == "not_msgpack"
    assert reason_of(pack(cloud_doc())[:-5]) == "not_msgpack"  # truncated


def test_rejects_msgpack_that_is_not_a_map():
    assert reason_of(msgpack.packb([1, 2, 3])) == "schema"
    assert reason_of(msgpack.packb("points")) == "schema"
    with pytest.raises(MessageError) as info:
        unpack(msgpack.packb(5))
    assert info.value.reason == "schema"


def test_rejects_unknown_fields():
    assert reason_of(pack(cloud_doc(colour=3))) == "unknown_field"


@pytest.mark.parametrize("field", ["frame", "seq", "points"])
def test_rejects_missing_required_fields(field):
    assert reason_of(pack(cloud_doc(**{field: None}))) == "schema"


@pytest.mark.parametrize("dtype", ["|O", "<c8", "<U4", "|S4", "<M8[ns]", "f4,f4", "<f16", "no such dtype", 4])
def test_rejects_disallowed_dtypes(dtype):
    points = {"dtype": dtype, "shape": [50, 3], "data": POINTS.tobytes()}
    assert reason_of(pack(cloud_doc(points=points))) == "dtype"


def test_rejects_integer_points():
    # read_array takes floats only for points
    assert reason_of(pack(cloud_doc(points=encode_array(POINTS.astype(np.int32))))) == "dtype"


def test_rejects_wrong_shapes_and_byte_counts():
    short = {"dtype": "<f4", "shape": [50, 3], "data": POINTS.tobytes()[:-4]}
    assert reason_of(pack(cloud_doc(points=short))) == "shape"
    long = {"dtype": "<f4", "shape": [50, 3], "data": POINTS.tobytes() + b"\0\0\0\0"}
    assert reason_of(pack(cloud_doc(points=long))) == "shape"
    flat = encode_array(POINTS.ravel())  # right bytes, one dimension
    assert reason_of(pack(cloud_doc(points=flat, labels=None))) == "shape"
    two_columns = encode_array(POINTS.reshape(75, 2))  # right bytes, two columns
    assert reason_of(pack(cloud_doc(points=two_columns, labels=None))) == "shape"
    negative = {"dtype": "<f4", "shape": [-50, -3], "data": POINTS.tobytes()}
    assert reason_of(pack(cloud_doc(points=negative))) == "shape"
    bools = {"dtype": "<f4", "shape": [True, 3], "data": POINTS[:1].tobytes()}
    assert reason_of(pack(cloud_doc(points=bools, labels=None))) == "shape"


def test_rejects_an_array_map_with_extra_or_missing_keys():
    bad = {**encode_array(POINTS), "order": "C"}
    assert reason_of(pack(cloud_doc(points=bad))) == "schema"
    assert reason_of(pack(cloud_doc(points={"dtype": "<f4", "shape": [50, 3]}))) == "schema"
    assert reason_of(pack(cloud_doc(points={"dtype": "<f4", "shape": [50, 3], "data": "text"}))) == "schema"


def test_rejects_an_empty_cloud():
    empty = encode_array(np.zeros((0, 3), np.float32))
    assert reason_of(pack(cloud_doc(points=empty, labels=None))) == "shape"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_rejects_non_finite_coordinates(bad):
    points = POINTS.copy()
    points[7, 2] = bad
    assert reason_of(encode_cloud("f", 1, points)) == "nan"


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_rejects_float64_coordinates_that_overflow_float32():
    points = POINTS.astype(np.float64)
    points[0, 0] = 1e300  # finite in float64, infinite once cast to the float32 of a Cloud
    assert reason_of(pack(cloud_doc(points=encode_array(points), labels=None))) == "nan"


def test_rejects_more_points_than_max_points():
    data = encode_cloud("f", 1, POINTS)
    assert reason_of(data, max_points=len(POINTS) - 1) == "too_large"
    assert len(decode_cloud(data, max_points=len(POINTS)).points) == len(POINTS)  # the limit is inclusive


def test_unpack_rejects_oversized_messages_before_decoding():
    data = encode_cloud("f", 1, POINTS)
    with pytest.raises(MessageError) as info:
        unpack(data, max_bytes=len(data) - 1)
    assert info.value.reason == "too_large"
    doc = unpack(data, max_bytes=len(data))  # at the limit: decoded whole
    assert doc["frame"] == "f" and doc["seq"] == 1 and doc["points"]["shape"] == [len(POINTS), 3]
    assert len(data) < MAX_MESSAGE_BYTES


def test_rejects_labels_of_the_wrong_length():
    assert reason_of(pack(cloud_doc(labels=encode_array(LABELS[:-1])))) == "shape"
    assert reason_of(pack(cloud_doc(labels=encode_array(np.append(LABELS, np.uint8(0)))))) == "shape"
    assert reason_of(pack(cloud_doc(labels=encode_array(LABELS.reshape(5, 10))))) == "shape"


def test_rejects_labels_that_are_not_unsigned_integers():
    assert reason_of(pack(cloud_doc(labels=encode_array(LABELS.astype(np.float32))))) == "dtype"
    assert reason_of(pack(cloud_doc(labels=encode_array(LABELS.astype(np.int8))))) == "dtype"


def test_wide_labels_are_accepted_in_range_and_rejected_beyond_255():
    wide = LABELS.astype(np.uint16)
    cloud = decode_cloud(pack(cloud_doc(labels=encode_array(wide))))
    assert cloud.labels.dtype == np.uint8 and np.array_equal(cloud.labels, LABELS)
    wide[3] = 256  # would wrap to class 0 if cast blindly
    assert reason_of(pack(cloud_doc(labels=encode_array(wide)))) == "shape"


def test_require_labels_without_labels_is_a_schema_error():
    data = encode_cloud("f", 1, POINTS)
    assert reason_of(data, require_labels=True) == "schema"
    assert decode_cloud(data).labels is None  # fine for a scan


@pytest.mark.parametrize(
    "changes",
    [
        {"seq": True},
        {"seq": 1.5},
        {"seq": "3"},
        {"frame": ""},
        {"frame": 7},
        {"frame": "x" * 257},
        {"stamp": "now"},
        {"stamp": False},
        {"stamp": float("nan")},
        {"stamp": float("inf")},
    ],
)
def test_rejects_bad_scalar_fields(changes):
    assert reason_of(pack(cloud_doc(**changes))) == "schema"


def test_encode_cloud_casts_seq_and_stamp():
    cloud = decode_cloud(encode_cloud("f", np.int64(5), POINTS, stamp=np.float32(2.0)))
    assert cloud.seq == 5 and type(cloud.seq) is int
    assert cloud.stamp == 2.0
