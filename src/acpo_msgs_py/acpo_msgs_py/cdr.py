"""``std_msgs/Float32MultiArray`` as serialized CDR bytes, without the Python message object.

The lock-step topics (``sim/observation``, ``executor/action``) carry one small array message
per vector step each way. Through rclpy's message classes a message costs ~120 µs of Python
per hop: the sender builds ``MultiArrayDimension`` objects whose setters check every field,
rclpy converts them to C and serializes, and the receiver gets the same objects back, built
field by field. rclpy also publishes and takes **serialized** messages (``publish(bytes)``,
``create_subscription(..., raw=True)``); these functions write and read those bytes directly,
so the message on the wire, its type and what any other reader sees are unchanged.

The format is plain CDR (XCDR1), as ``rmw_fastrtps_cpp`` writes ROS 2 messages: a 4-byte
encapsulation header (``00 01 00 00``: little endian; ``00 00``: big endian, read too), then,
aligned relative to the end of that header,

* ``layout.dim``: a ``uint32`` count, then per dimension the ``label`` (``uint32`` length
  including the terminating NUL, the UTF-8 bytes, the NUL, padding to 4), ``size`` and
  ``stride`` (``uint32`` each);
* ``layout.data_offset`` (``uint32``);
* ``data``: a ``uint32`` count and the float32 values.

Padding is written as zeros (Fast CDR leaves it uninitialised; readers ignore it). The reader
checks every length against the buffer and raises :class:`~acpo_msgs_py.codec.MessageError`
(through the ``error`` argument) for a truncated or malformed message, never anything else.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

#: The encapsulation header this module writes (CDR, little endian, no options).
CDR_LE = b"\x00\x01\x00\x00"
_HEADER = 4
_U32 = struct.Struct("<I")
_U32X2 = struct.Struct("<II")
_U32_BE, _U32X2_BE = struct.Struct(">I"), struct.Struct(">II")
_ZEROS = (b"", b"\x00", b"\x00\x00", b"\x00\x00\x00")


class Dim(NamedTuple):
    """One ``std_msgs/MultiArrayDimension``."""

    label: str
    size: int
    stride: int


class RawArray(NamedTuple):
    """A decoded ``Float32MultiArray``: its dimensions, data offset and values (a read-only
    float32 view of the buffer, native byte order)."""

    dims: list[Dim]
    data_offset: int
    data: np.ndarray


def pack_float32_array(dims: Sequence[Dim | tuple[str, int, int]], data: np.ndarray) -> bytes:
    """The serialized ``Float32MultiArray`` with ``layout.dim = dims``, ``data_offset = 0`` and
    ``data`` (any shape; written as float32 in C order)."""
    return pack_with_dims(len(dims), pack_dims(dims), data)


def pack_dims(dims: Sequence[Dim | tuple[str, int, int]]) -> bytes:
    """The serialized entries of ``layout.dim`` (without their count). Each entry starts and
    ends 4-byte aligned (its label padded to 4), so these bytes are the same wherever in a
    message they go: :func:`pack_with_dims` takes them packed once for many messages."""
    return b"".join([pack_dim(label, size, stride) for label, size, stride in dims])


def pack_dim(label: str, size: int, stride: int) -> bytes:
    """One entry of ``layout.dim`` (:func:`pack_dims`)."""
    text = label.encode()
    length = len(text) + 1  # with the NUL
    return b"".join(
        (_U32.pack(length), text, _ZEROS[1], _ZEROS[-length % 4], _U32X2.pack(size, stride))
    )


def pack_with_dims(count: int, packed_dims: bytes, data: np.ndarray) -> bytes:
    """:func:`pack_float32_array` of ``count`` dimensions already packed by :func:`pack_dims`."""
    values = np.ascontiguousarray(data, dtype="<f4")
    sizes = _U32X2.pack(0, values.size)
    return b"".join((CDR_LE, _U32.pack(count), packed_dims, sizes, values.tobytes()))


def first_label(buf: bytes | bytearray | memoryview) -> str:
    """The label of ``layout.dim[0]`` of a serialized ``Float32MultiArray``, read without
    parsing the rest; '' if there is none or it cannot be read."""
    buf = buf if isinstance(buf, bytes) else bytes(buf)
    u32 = {b"\x00\x01": _U32, b"\x00\x00": _U32_BE}.get(buf[:2])
    if len(buf) < _HEADER + 8 or u32 is None:
        return ""
    (count,) = u32.unpack_from(buf, _HEADER)
    (length,) = u32.unpack_from(buf, _HEADER + 4)
    start = _HEADER + 8
    if not count or length < 1 or start + length > len(buf):
        return ""
    try:
        return buf[start : start + length - 1].decode()
    except UnicodeDecodeError:
        return ""


def unpack_float32_array(buf: bytes | bytearray | memoryview, error: type[Exception]) -> RawArray:
    """Read a serialized ``Float32MultiArray``; raise ``error`` naming what is wrong."""
    if not isinstance(buf, bytes):
        buf = bytes(buf)
    end = len(buf)
    if end < _HEADER + 12:
        raise error(f"serialized Float32MultiArray of {end} bytes is too short")
    kind = buf[:2]
    if kind == b"\x00\x01":
        order, u32, u32x2 = "<", _U32, _U32X2
    elif kind == b"\x00\x00":
        order, u32, u32x2 = ">", _U32_BE, _U32X2_BE
    else:
        raise error(f"not a plain CDR message (encapsulation {kind.hex()})")
    (count,) = u32.unpack_from(buf, _HEADER)
    pos = _HEADER + 4
    if count > (end - pos) // 12:  # a dimension takes 12 bytes at least
        raise error(f"layout.dim claims {count} entries in a {end}-byte message")
    dims = []
    for i in range(count):
        if pos + 4 > end:
            raise error(f"layout.dim[{i}] is truncated")
        (length,) = u32.unpack_from(buf, pos)
        pos += 4
        stop = pos + length - 1  # the NUL
        if length < 1 or stop >= end or buf[stop] != 0:
            raise error(f"layout.dim[{i}].label is truncated or not NUL-terminated")
        try:
            label = buf[pos:stop].decode()
        except UnicodeDecodeError:
            raise error(f"layout.dim[{i}].label is not UTF-8") from None
        pos = stop + 1
        pos += -(pos - _HEADER) % 4
        if pos + 8 > end:
            raise error(f"layout.dim[{i}] is truncated")
        size, stride = u32x2.unpack_from(buf, pos)
        pos += 8
        dims.append(Dim(label, size, stride))
    if pos + 8 > end:
        raise error("layout.data_offset or the data length is missing")
    data_offset, values = u32x2.unpack_from(buf, pos)
    pos += 8
    if values > (end - pos) // 4:
        raise error(f"data claims {values} values in a {end}-byte message")
    if not values:
        return RawArray(dims, data_offset, np.zeros(0, np.float32))
    data = np.frombuffer(buf, dtype=f"{order}f4", count=values, offset=pos)
    if order == ">":
        data = data.astype(np.float32)
    return RawArray(dims, data_offset, data)
