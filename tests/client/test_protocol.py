"""Wire protocol: the msgpack codec (openpi convention) and the field readers the server relies on."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from uss_client import codec, protocol
from uss_client.codec import CodecError
from uss_client.protocol import ProtocolError

WIRE_DTYPES = ["|b1", "|u1", "|i1", "<u2", "<i2", "<i4", "<u4", "<i8", "<u8", "<f2", "<f4", "<f8", ">f4", ">i4"]


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from(WIRE_DTYPES).map(np.dtype),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    )
)
def test_array_round_trip_keeps_dtype_shape_and_bytes(arr):
    out = codec.unpackb(codec.packb({"a": arr, "nested": [arr, {"b": arr}]}))
    for got in (out["a"], out["nested"][0], out["nested"][1]["b"]):
        assert got.dtype == arr.dtype and got.shape == arr.shape
        assert got.tobytes() == arr.tobytes()


def test_wire_layout_is_openpi():
    """What we write is exactly the openpi map: bytes keys, dtype.str, shape list, raw C-order bytes."""
    arr = np.arange(6, dtype=np.float32).reshape(2, 3).T  # non-contiguous on purpose
    # np.float64 subclasses float and packs as a plain float (as with openpi); np.float32 takes the map.
    raw = msgpack.unpackb(codec.packb({"x": arr, "s": np.float32(2.5)}), strict_map_key=False)
    assert raw["x"] == {
        b"__ndarray__": True,
        b"data": np.ascontiguousarray(arr).tobytes(),
        b"dtype": "<f4",
        b"shape": [3, 2],
    }
    assert raw["s"] == {b"__npgeneric__": True, b"data": 2.5, b"dtype": "<f4"}


def test_reads_openpi_written_maps():
    """A peer using openpi-client's msgpack_numpy writes these maps (shape as a tuple, packed as an array)."""
    arr = np.arange(12, dtype=np.uint8).reshape(3, 4)
    peer = msgpack.packb(
        {
            "frame": {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": arr.shape},
            "t": {b"__npgeneric__": True, b"data": 7, b"dtype": "<i8"},
        }
    )
    out = codec.unpackb(peer)
    np.testing.assert_array_equal(out["frame"], arr)
    assert out["t"] == np.int64(7) and isinstance(out["t"], np.int64)


@pytest.mark.parametrize(
    "arr",
    [
        np.array([1 + 2j]),
        np.array([object()], dtype=object),
        np.zeros(2, dtype="V4"),
        np.array(["a"]),
        np.array(["2020-01-01"], dtype="datetime64[D]"),
    ],
)
def test_refuses_to_encode_unsafe_dtypes(arr):
    with pytest.raises(CodecError, match="dtype"):
        codec.packb({"x": arr})


def _ndarray_map(dtype: str, shape, data: bytes) -> bytes:
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}})


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (_ndarray_map("|O", [1], b"\0" * 8), "not allowed"),
        (_ndarray_map("<c8", [1], b"\0" * 8), "not allowed"),
        (_ndarray_map("|V4", [1], b"\0" * 4), "not allowed"),
        (_ndarray_map("[('a', '<i4')]", [1], b"\0" * 4), "plain numpy dtype"),
        (_ndarray_map("zz", [1], b"\0"), "not a numpy dtype"),
        (_ndarray_map("<f4", [2, 2], b"\0" * 12), "needs 16"),
        (_ndarray_map("<f4", [-1], b""), "non-negative"),
        (_ndarray_map("<f4", "3", b"\0" * 12), "shape"),
        (_ndarray_map("<f4", [1] * 9, b"\0" * 4), "at most 8"),
        (msgpack.packb({"x": msgpack.ExtType(5, b"ab")}), "extension"),
        (b"\xc1", "not a valid msgpack"),
        (msgpack.packb({"a": 1}) + b"\x00", "trailing"),
        (b"", "not a valid msgpack"),
    ],
)
def test_refuses_malformed_or_unsafe_payloads(payload, match):
    with pytest.raises(CodecError, match=match):
        codec.unpackb(payload)


def test_size_cap():
    with pytest.raises(CodecError, match="over the limit"):
        codec.unpackb(codec.packb({"x": np.zeros(100, np.uint8)}), max_bytes=50)


def test_decoded_arrays_are_read_only_views():
    out = codec.unpackb(codec.packb({"x": np.zeros(4, np.float32)}))["x"]
    with pytest.raises(ValueError):
        out[0] = 1.0


def test_message_builders_round_trip():
    frame = np.zeros((4, 6, 3), np.uint8)
    msg = protocol.start_message(
        protocol.box_prompt(1, 2, 3, 4, view=0),
        [frame, b"\xff\xd8jpeg"],
        1.5,
        intrinsics=np.ones((2, 4)),
        request_id="r1",
    )
    out = codec.unpackb(codec.packb(msg))
    assert out["type"] == protocol.START and out["id"] == "r1" and out["timestamp"] == 1.5
    assert out["prompt"] == {"type": "box", "box": [1.0, 2.0, 3.0, 4.0], "view": 0}
    assert out["frames"][1] == b"\xff\xd8jpeg" and out["frames"][0].shape == (4, 6, 3)
    assert out["intrinsics"].dtype == np.float32
    step = protocol.step_message([frame], 2.0, seq=3, epoch=1)
    assert {k: step[k] for k in ("type", "seq", "epoch")} == {"type": "step", "seq": 3, "epoch": 1}


def test_field_readers_name_the_field_and_the_expectation():
    with pytest.raises(ProtocolError, match="needs field 'seq'") as info:
        protocol.require({}, "seq", int, where="step")
    assert info.value.code == "missing_field" and info.value.http_status == 400
    with pytest.raises(ProtocolError, match="'seq' must be int, got bool"):
        protocol.require({"seq": True}, "seq", int)
    with pytest.raises(ProtocolError, match=r"shape \[\*, 4\], got \[2, 3\]") as info:
        protocol.as_array(np.zeros((2, 3), np.float32), "intrinsics", np.float32, (None, 4))
    assert info.value.code == "bad_shape"
    with pytest.raises(ProtocolError, match="dtype float32, got float64") as info:
        protocol.as_array(np.zeros((2, 4)), "intrinsics", np.float32, (None, 4))
    assert info.value.code == "bad_dtype"
    assert protocol.as_array(np.zeros((2, 4)), "intrinsics", np.float32, (None, 4), allow_cast=True).dtype == np.float32
    with pytest.raises(ProtocolError, match="finite"):
        protocol.as_array([[np.nan, 0, 0, 0]], "intrinsics", np.float32, (None, 4))
    np.testing.assert_array_equal(protocol.as_array([[1, 2]], "p", np.float32, (1, 2)), [[1.0, 2.0]])


def test_error_codes_are_closed_and_carry_http_status():
    with pytest.raises(ValueError, match="unknown protocol error code"):
        ProtocolError("nope", "x")
    err = ProtocolError("stale_epoch", "epoch 0 < 1")
    assert err.to_message(seq=4) == {"type": "error", "code": "stale_epoch", "message": "epoch 0 < 1", "seq": 4}
    assert all(400 <= status < 600 for status, _ in protocol.ERROR_CODES.values())
    with pytest.raises(ProtocolError, match="bad_box"):
        protocol.raise_if_error({"type": "error", "code": "bad_box", "message": "empty"})
