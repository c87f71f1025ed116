"""acpo_msgs_py.cdr against rclpy's own serializer, and the codec's serialized (raw) path.

The oracle is ``rclpy.serialization``: bytes we write must deserialize to the message we
meant, with the length rclpy's serializer gives it; bytes rclpy writes must read back as the
message's fields. Malformed bytes (every truncation of a valid message, arbitrary bytes) raise
the caller's error class and nothing else.
"""

from __future__ import annotations

import array
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from acpo_msgs_py import cdr, codec
from acpo_msgs_py.codec import MessageError

U32 = st.integers(0, 2**32 - 1)
LABELS = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40
)
DIMS = st.lists(st.tuples(LABELS, U32, U32), max_size=5)
VALUES = st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), max_size=50)


def as_message(dims, values, data_offset: int = 0) -> Float32MultiArray:
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=a, size=b, stride=c) for a, b, c in dims]
    msg.layout.data_offset = data_offset
    msg.data = array.array("f", values)
    return msg


def same_bits(a: np.ndarray, b) -> bool:
    return np.asarray(a, np.float32).tobytes() == np.asarray(b, np.float32).tobytes()


@settings(max_examples=150, deadline=None)
@given(dims=DIMS, values=VALUES)
def test_what_we_write_is_what_rclpy_reads(dims, values) -> None:
    ours = cdr.pack_float32_array(dims, np.array(values, np.float32))
    reference = serialize_message(as_message(dims, values))
    assert len(ours) == len(reference)
    back = deserialize_message(ours, Float32MultiArray)
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == dims
    assert back.layout.data_offset == 0
    assert same_bits(np.frombuffer(back.data, np.float32), values)


@settings(max_examples=150, deadline=None)
@given(dims=DIMS, values=VALUES, data_offset=U32)
def test_what_rclpy_writes_is_what_we_read(dims, values, data_offset) -> None:
    raw = serialize_message(as_message(dims, values, data_offset))
    decoded = cdr.unpack_float32_array(raw, MessageError)
    assert [tuple(d) for d in decoded.dims] == dims
    assert decoded.data_offset == data_offset
    assert decoded.data.dtype == np.float32
    assert same_bits(decoded.data, values)
    # bytearray and memoryview inputs read the same
    for other in (bytearray(raw), memoryview(raw)):
        again = cdr.unpack_float32_array(other, MessageError)
        assert again.dims == decoded.dims and again.data_offset == data_offset
        assert same_bits(again.data, values)


def test_every_truncation_is_refused() -> None:
    dims = [("acpo/2 kind=observation seq=1", 1, 6), ("env", 2, 6), ("obs", 3, 3)]
    raw = serialize_message(as_message(dims, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    for length in range(len(raw)):
        with pytest.raises(MessageError):
            cdr.unpack_float32_array(raw[:length], MessageError)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_read_or_raise_the_given_error(data: bytes) -> None:
    try:
        decoded = cdr.unpack_float32_array(b"\x00\x01\x00\x00" + data, MessageError)
    except MessageError:
        return
    assert decoded.data.dtype == np.float32


def test_big_endian_messages_are_read() -> None:
    label = b"ab\x00"
    body = struct.pack(">I", 1) + struct.pack(">I", len(label)) + label + b"\x00"
    body += struct.pack(">II", 2, 2) + struct.pack(">II", 0, 2) + struct.pack(">ff", 1.5, -2.0)
    decoded = cdr.unpack_float32_array(b"\x00\x00\x00\x00" + body, MessageError)
    assert [tuple(d) for d in decoded.dims] == [("ab", 2, 2)]
    assert decoded.data.tolist() == [1.5, -2.0]


@pytest.mark.parametrize(
    "raw",
    [
        b"\x01\x01\x00\x00" + bytes(12),  # not plain CDR
        b"\x00\x01\x00\x00" + struct.pack("<I", 10**6) + bytes(8),  # too many dims
        b"\x00\x01\x00\x00" + struct.pack("<II", 1, 3) + b"ab" + b"\x01" + bytes(16),  # no NUL
        b"\x00\x01\x00\x00" + struct.pack("<II", 1, 3) + b"\xff\xfe\x00" + bytes(20),  # not UTF-8
        b"\x00\x01\x00\x00" + struct.pack("<III", 0, 0, 5) + bytes(8),  # data longer than buffer
    ],
)
def test_malformed_messages_name_the_problem(raw: bytes) -> None:
    with pytest.raises(MessageError):
        cdr.unpack_float32_array(raw, MessageError)


# ------------------------------------------------------------ the codec's serialized path
KINDS = [
    (
        "observation",
        lambda raw: codec.encode_observation(
            np.arange(12.0).reshape(3, 4), 9, 2, 1, 5, raw=raw, learner=7, attempt=11, node=13
        ),
        lambda m: codec.decode_observation(m, 3, 4),
    ),
    (
        "action",
        lambda raw: codec.encode_action(
            np.ones((3, 2)), np.zeros(3), 9, 2, 1, 5, raw=raw, node=3, crc=99
        ),
        lambda m: codec.decode_action(m, 3, 2),
    ),
    (
        "resync",
        lambda raw: codec.encode_resync(9, 2, 1, 5, raw=raw, attempt=4),
        codec.decode_resync,
    ),
]


@pytest.mark.parametrize(("kind", "encode", "decode"), KINDS, ids=[k[0] for k in KINDS])
def test_raw_and_message_forms_are_the_same_message(kind, encode, decode) -> None:
    msg, raw = encode(False), encode(True)
    assert isinstance(raw, bytes)
    assert deserialize_message(raw, Float32MultiArray) == msg
    assert codec.header_kind(raw) == codec.header_kind(msg) == kind
    via_raw, via_msg = decode(raw), decode(msg)
    if isinstance(via_msg, codec.Header):
        assert via_raw == via_msg
    else:
        assert via_raw[0] == via_msg[0]
        for a, b in zip(via_raw[1:], via_msg[1:], strict=True):
            assert same_bits(a, b)


def test_a_raw_message_of_another_kind_or_shape_is_refused() -> None:
    raw = codec.encode_observation(np.zeros((3, 4)), 1, 0, raw=True)
    with pytest.raises(MessageError, match="kind"):
        codec.decode_action(raw, 3, 3)
    with pytest.raises(MessageError, match="size"):
        codec.decode_observation(raw, 2, 4)
    assert codec.header_kind(b"garbage") == ""
