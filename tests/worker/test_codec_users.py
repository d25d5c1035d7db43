"""The codec's users share its rules: a dtype outside stacklsh.codec.ALLOWED_DTYPES is refused
by model snapshots, model parts, bus messages and learner state files alike."""

import msgpack
import pytest

from stacklsh import parts
from stacklsh.codec import CodecError
from stacklsh.snapshot import FORMAT, SnapshotError, model_from_bytes
from worker.learner import STATE_FORMAT, decode_rows, read_state
from worker.messages import MessageError, decode_cloud

BAD_DTYPES = [">f4", "<f16", "|O", "<c8", "float32"]


def bad_array(dtype):
    return {"dtype": dtype, "shape": [2, 3], "data": b"\0" * 24}


@pytest.mark.parametrize("dtype", BAD_DTYPES)
def test_every_user_refuses_a_dtype_outside_the_set(dtype):
    tagged = {"__array__": bad_array(dtype)}
    with pytest.raises(SnapshotError, match="not allowed"):
        model_from_bytes(msgpack.packb({"format": FORMAT, "version": 1, "fitted": {"hyperplanes_": tagged}}))
    with pytest.raises(SnapshotError, match="not allowed"):
        parts.unpack_part(msgpack.packb({"part": "encoding", "hyperplanes": tagged}))
    with pytest.raises(SnapshotError, match="not allowed"):
        read_state(msgpack.packb({"format": STATE_FORMAT, "encoding": msgpack.packb({"part": "encoding", "h": tagged}), "part": b""}))
    with pytest.raises(MessageError, match="not allowed") as info:
        decode_cloud(msgpack.packb({"frame": "f", "seq": 1, "points": bad_array(dtype)}))
    assert info.value.reason == "dtype"
    with pytest.raises(MessageError, match="not allowed") as info:
        decode_rows(msgpack.packb({"encoding": 1, "rows": bad_array(dtype), "labels": bad_array("|u1")}), with_folds=False)
    assert info.value.reason == "dtype"


def test_one_error_type():
    assert SnapshotError is CodecError and issubclass(MessageError, CodecError)
    with pytest.raises(CodecError) as info:
        decode_cloud(b"\xc1")
    assert isinstance(info.value, MessageError) and info.value.reason == "not_msgpack"
