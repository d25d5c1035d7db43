"""stacklsh.codec: arrays and documents round-trip; bad dtypes, shapes and sizes are refused;
and the one atomic writer of stacklsh.io."""

import os

import msgpack
import numpy as np
import pytest

from stacklsh import codec, parts
from stacklsh.codec import ALLOWED_DTYPES, CodecError, decode_array, encode_array, pack, unpack
from stacklsh.io import atomic_writer, write_atomic
from stacklsh.snapshot import FORMAT, SnapshotError, model_from_bytes

BAD_DTYPES = [">f4", ">u2", "<f16", "|O", "<c8", "<U4", "|S4", "<M8[ns]", "float32", "f4", 4, None]


def reason(fn, *args, **kwargs) -> str:
    with pytest.raises(CodecError) as info:
        fn(*args, **kwargs)
    return info.value.reason


@pytest.mark.parametrize("dtype", sorted(ALLOWED_DTYPES))
def test_every_allowed_dtype_round_trips(dtype):
    a = np.arange(12).astype(dtype).reshape(3, 4)
    back = decode_array(encode_array(a))
    assert back.dtype == np.dtype(dtype) and np.array_equal(back, a) and back.flags.writeable
    view = decode_array(encode_array(a), copy=False)
    assert np.array_equal(view, a) and not view.flags.writeable


def test_encode_array_writes_little_endian_and_views_on_request():
    big = np.arange(3, dtype=">f4")
    m = encode_array(big)
    assert m["dtype"] == "<f4" and np.array_equal(decode_array(m), big)
    assert isinstance(encode_array(big, copy=False)["data"], memoryview)
    assert decode_array(encode_array(np.float64(2.5))).shape == ()


@pytest.mark.parametrize("dtype", BAD_DTYPES)
def test_decode_array_refuses_dtypes_outside_the_allowed_set(dtype):
    m = {"dtype": dtype, "shape": [2], "data": b"\0" * 8}
    with pytest.raises(CodecError, match="not allowed") as info:
        decode_array(m, "x")
    assert info.value.reason == "dtype"


def test_decode_array_kind_and_ndim():
    m = encode_array(np.zeros((2, 3), np.float32))
    assert decode_array(m, kind="f", ndim=2).shape == (2, 3)
    assert reason(decode_array, m, kind="u") == "dtype"
    assert reason(decode_array, m, ndim=1) == "shape"
    assert reason(decode_array, encode_array(np.zeros([1] * 9))) == "shape"  # over MAX_NDIM


def test_decode_array_refuses_malformed_maps():
    good = encode_array(np.zeros(4, np.uint8))
    assert reason(decode_array, {**good, "order": "C"}) == "schema"
    assert reason(decode_array, [1, 2]) == "schema"
    assert reason(decode_array, {**good, "data": "text"}) == "schema"
    assert reason(decode_array, {**good, "shape": [5]}) == "shape"
    assert reason(decode_array, {**good, "shape": [True, 4]}) == "shape"
    assert reason(decode_array, {**good, "shape": [-4]}) == "shape"


def test_decode_array_refuses_an_array_over_the_size_limit_before_reading_it():
    huge = {"dtype": "<f8", "shape": [codec.MAX_ARRAY_BYTES // 8 + 1], "data": b""}
    with pytest.raises(CodecError, match="byte limit") as info:
        decode_array(huge, "huge")
    assert info.value.reason == "too_large"


def test_pack_unpack_round_trip_at_any_depth():
    doc = {"a": np.arange(3), "n": np.int32(4), "x": np.float32(0.5), "t": (1, 2), "deep": [{"b": np.eye(2)}]}
    back = unpack(pack(doc))
    assert np.array_equal(back["a"], doc["a"]) and back["a"].flags.writeable
    assert back["n"] == 4 and back["x"] == 0.5 and back["t"] == [1, 2]
    assert np.array_equal(back["deep"][0]["b"], np.eye(2))


def test_unpack_of_deep_nesting_does_not_exhaust_the_stack():
    doc = {"__array__": encode_array(np.ones(2))}
    for _ in range(900):
        doc = {"k": doc}
    back = unpack(msgpack.packb({"root": doc}, use_bin_type=True))
    node = back["root"]
    while isinstance(node, dict):
        node = node["k"]
    assert np.array_equal(node, np.ones(2))


def test_unpack_enforces_its_size_limit():
    data = pack({"a": np.zeros(100)})
    with pytest.raises(CodecError, match=rf"document of {len(data)} bytes is over the {len(data) - 1} byte limit") as info:
        unpack(data, max_bytes=len(data) - 1)
    assert info.value.reason == "too_large"
    assert np.array_equal(unpack(data, max_bytes=len(data))["a"], np.zeros(100))


def test_unpack_refuses_what_is_not_a_msgpack_map():
    assert reason(unpack, b"\xc1") == "not_msgpack"
    assert reason(unpack, 5) == "not_msgpack"
    assert reason(unpack, msgpack.packb([1])) == "schema"
    assert reason(unpack, pack({"a": {"__array__": {"dtype": "|O", "shape": [1], "data": b"x"}}})) == "dtype"


def test_the_snapshot_and_part_readers_share_the_dtype_rule():
    bad = {"__array__": {"dtype": ">f4", "shape": [1], "data": b"\0" * 4}}
    with pytest.raises(SnapshotError, match="not allowed"):
        model_from_bytes(msgpack.packb({"format": FORMAT, "version": 1, "fitted": {"feature_mean_": bad}}))
    with pytest.raises(SnapshotError, match="not allowed"):
        parts.unpack_part(msgpack.packb({"part": "shard", "weights": bad}))


def test_a_model_path_that_is_a_folder_or_missing_says_so(tmp_path):
    from stacklsh.snapshot import load_model

    with pytest.raises(ValueError, match="is a directory, not a file"):
        load_model(tmp_path)
    with pytest.raises(ValueError, match="no such file"):
        load_model(tmp_path / "m.slh")


# -- the atomic writer ------------------------------------------------------------------------
def test_write_atomic_replaces_the_file_and_leaves_nothing_else(tmp_path):
    target = tmp_path / "sub" / "state.part"  # parent directories are made
    write_atomic(target, b"old")
    write_atomic(target, b"new")
    assert target.read_bytes() == b"new"
    assert [p.name for p in target.parent.iterdir()] == ["state.part"]


def test_a_failed_write_leaves_the_old_file_intact(tmp_path):
    target = tmp_path / "model.slh"
    target.write_bytes(b"the old model")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_writer(target) as f:
            f.write(b"half a new")
            raise RuntimeError("disk full")
    with pytest.raises(TypeError):
        write_atomic(target, "not bytes")
    assert target.read_bytes() == b"the old model"
    assert [p.name for p in tmp_path.iterdir()] == ["model.slh"]


def test_a_full_disk_is_an_oserror_naming_the_file_being_written(tmp_path, monkeypatch):
    import errno

    target = tmp_path / "model.slh"
    target.write_bytes(b"the old model")

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a filesystem that allocates late reports it

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match=f"cannot write {target}: No space left on device") as caught:
        write_atomic(target, b"the new model")
    assert caught.value.errno == errno.ENOSPC and isinstance(caught.value.__cause__, OSError)
    assert target.read_bytes() == b"the old model"
    assert [p.name for p in tmp_path.iterdir()] == ["model.slh"]
    # an error of something else the block reads keeps its own file's name
    monkeypatch.undo()
    with pytest.raises(FileNotFoundError) as other:
        with atomic_writer(target) as f:
            f.write((tmp_path / "missing.bin").read_bytes())
    assert other.value.filename == str(tmp_path / "missing.bin")
    assert [p.name for p in tmp_path.iterdir()] == ["model.slh"]


def test_the_writer_fsyncs_the_file_and_then_the_directory(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(os.path.isdir(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    write_atomic(tmp_path / "a", b"x")
    assert synced == [False, True]


def test_write_atomic_can_keep_a_file_to_its_owner(tmp_path):
    private, plain = tmp_path / "state.bin", tmp_path / "model.slh"
    old = os.umask(0o022)
    try:
        write_atomic(private, b"x", mode=0o600)
        write_atomic(plain, b"y")
    finally:
        os.umask(old)
    assert private.stat().st_mode & 0o777 == 0o600
    assert plain.stat().st_mode & 0o777 == 0o644


def test_an_empty_array_of_a_shape_numpy_cannot_make_is_refused():
    for shape in ([2**63, 0], [0, 2**62]):
        with pytest.raises(CodecError, match="cannot be made") as refused:
            decode_array({"dtype": "<f4", "shape": shape, "data": b""})
        assert refused.value.reason == "shape"
