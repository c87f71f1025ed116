"""Encode/decode pairs for every message kind of the graph (``docs/architecture.md`` §3).

All messages are stock ``std_msgs`` / ``diagnostic_msgs`` / ``sensor_msgs`` types. An array
message is self-describing:

* ``layout.dim[0]`` is a **label header**, a size-1 outer axis whose label carries the integers
  that must not be rounded through float32, e.g.
  ``acpo/2 kind=observation seq=42 policy=3 sim=0 step=17 learner=81.. sha=39.. attempt=77..
  node=52.. crc=30..``. Because its size is 1 and its
  stride is the total element count, a generic MultiArray reader still gets the right shape.
* the other dimensions name the axes (``env``, ``obs``, ``step``, …); an axis of mixed columns
  is labelled with its fields and widths, e.g. ``action:6,logp:1``.
* ``data`` is the C-order float32 payload, moved in and out with one buffer copy (no Python loop
  per element). The layout after the label header is the same for every message of one
  shape, so its CDR bytes are packed once per (axes, shape) (:data:`_LAYOUTS`), and a field
  list is parsed once per label (:data:`_FIELD_LISTS`); both memos are bounded.

Header integers: ``seq`` is the sim's vector-step counter (never reset, so loss and duplication
show as gaps and repeats), ``policy`` the policy version (= learner epoch) the data belongs to,
``sim`` the sim node's id and ``step`` the vector-step index within the epoch. The protocol's
identities (``docs/protocol.md``) follow; each is omitted from the label when it is 0:
``learner`` the incarnation of the learner that announced the policy, ``sha`` the first 60 bits
of that policy's sha256 (:func:`sha_key`), ``attempt`` the sim's id of this try of the epoch,
``node`` the incarnation of the sending node, and ``crc`` the CRC-32 of an observation's data
(an action echoes the one of the observation it answers).

Every ``decode_*`` either returns numpy arrays of the documented shapes or raises
:class:`MessageError` naming the field: wrong schema version or kind, unknown or missing header
keys, inconsistent layout, shapes other than the expected ones, non-finite values, flags other
than 0/1, payloads that fail their sha256.

**Messages this process just encoded.** A node linked in-process
(:meth:`acpo_msgs_py.executor.LeanExecutor.deliver_in_process`) receives the very ``bytes``
object its peer's ``encode_*(..., raw=True)`` returned. For each kind the last such
message is remembered with what its parse would give, worked out once when it is encoded
(:data:`_RECENT`: the header, or that the parser would refuse it; the axes' labels and
sizes), and decoding that same object (``is``, not equality) takes them from there instead
of parsing the bytes again (the parse of bytes our own packer wrote can only give them
back); the data
is then the same read-only view of the bytes' payload that the parser returns. Every check
that depends on what the caller expects (the kind, the axes' labels and sizes, the field
widths) or on the values (finite, the observation's ``crc``) runs on both paths, and a header
the parser would refuse (a negative or too large integer) takes the full path, which says
so. Bytes that came through DDS are another object and take the full path too.
"""

from __future__ import annotations

import array
import hashlib
import json
import math
import re
import zlib
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import Image
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, UInt8MultiArray

from acpo_msgs_py import cdr
from acpo_msgs_py.transition import FIELDS, FLAGS, SCALARS, VALUES, TransitionSpec

SCHEMA = "acpo/2"
MAX_LABEL = 512
MAX_POLICY_BYTES = 256 * 1024 * 1024
INT_KEYS = ("seq", "policy", "sim", "step")
#: Identity keys of the recovery protocol (docs/protocol.md), written only when not 0.
ID_KEYS = ("learner", "sha", "attempt", "node", "crc")
_INT_LIMIT = 2**63


class MessageError(ValueError):
    """A message that does not follow the contract; the text names the offending field."""


class Header(NamedTuple):
    """The integers of an array message (see the module docstring)."""

    kind: str
    seq: int = 0
    policy: int = 0
    sim: int = 0
    step: int = 0
    learner: int = 0
    sha: int = 0
    attempt: int = 0
    node: int = 0
    crc: int = 0

    def label(self) -> str:
        kind, seq, policy, sim, step, learner, sha, attempt, node, crc = self
        text = f"{SCHEMA} kind={kind} seq={int(seq)} policy={int(policy)} sim={int(sim)} "
        text += f"step={int(step)}"
        # The identities (ID_KEYS, in their order), each only when not 0.
        if learner:
            text += f" learner={int(learner)}"
        if sha:
            text += f" sha={int(sha)}"
        if attempt:
            text += f" attempt={int(attempt)}"
        if node:
            text += f" node={int(node)}"
        if crc:
            text += f" crc={int(crc)}"
        return text


def sha_key(sha256_hex: str) -> int:
    """The ``sha`` header integer of a policy: the first 60 bits of its sha256 digest."""
    return int(sha256_hex[:15], 16)


def data_crc(values: np.ndarray) -> int:
    """CRC-32 of an array's float32 C-order bytes (the ``crc`` of an observation)."""
    return zlib.crc32(np.ascontiguousarray(values, dtype=np.float32))


_MESSAGE_CLASSES = {
    "std_msgs/msg/Float32MultiArray": Float32MultiArray,
    "std_msgs/msg/UInt8MultiArray": UInt8MultiArray,
    "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray,
    "sensor_msgs/msg/Image": Image,
}


def message_class(type_name: str) -> type:
    """The Python class of a contract message type (``pkg/msg/Type``)."""
    return _MESSAGE_CLASSES[type_name]


# ------------------------------------------------------------------ label parsing
def _is_decimal(text: str) -> bool:
    """ASCII digits only: ``str.isdigit`` alone also accepts e.g. '²', on which ``int`` fails."""
    return text.isascii() and text.isdigit()


def _check_int(name: str, value: int) -> int:
    value = int(value)
    if not 0 <= value < _INT_LIMIT:
        raise MessageError(f"{name}={value} is outside [0, 2**63)")
    return value


def _parse_pairs(label: Any, field: str) -> dict[str, str]:
    """``'acpo/2 k=v k=v'`` -> ``{k: v}`` after checking the schema token."""
    if not isinstance(label, str):
        raise MessageError(f"{field}: expected a string label")
    if len(label) > MAX_LABEL:
        raise MessageError(f"{field}: label longer than {MAX_LABEL} characters")
    tokens = label.split(" ")
    if not tokens or not tokens[0].startswith("acpo/"):
        raise MessageError(f"{field}: not an ACPO header (expected it to start with {SCHEMA!r})")
    if tokens[0] != SCHEMA:
        raise MessageError(f"{field}: unsupported schema version {tokens[0]!r}, expected {SCHEMA}")
    pairs: dict[str, str] = {}
    for token in tokens[1:]:
        key, sep, value = token.partition("=")
        if not sep or not key:
            raise MessageError(f"{field}: malformed header entry {token[:40]!r}")
        if key in pairs:
            raise MessageError(f"{field}: duplicate header key {key!r}")
        pairs[key] = value
    return pairs


def _parse_int(pairs: dict[str, str], key: str, field: str) -> int:
    text = pairs[key]
    if not _is_decimal(text) or len(text) > 19:
        raise MessageError(f"{field}: header {key}={text[:40]!r} is not a non-negative integer")
    try:
        return _check_int(f"{field}: header {key}", int(text))
    except MessageError as err:
        raise MessageError(str(err)) from None


_NUMBER = "([0-9]{1,19})"
#: The label as :meth:`Header.label` writes it (every message of the stack's own nodes): parsed
#: in one match. Anything else (other key orders, errors) takes the general path, which says
#: what is wrong.
_CANONICAL = re.compile(
    f"{re.escape(SCHEMA)} kind=([^ ]*) "
    + " ".join(f"{key}={_NUMBER}" for key in INT_KEYS)
    + "".join(f"(?: {key}={_NUMBER})?" for key in ID_KEYS)
)


def parse_header(label: Any, kind: str, field: str = "layout.dim[0].label") -> Header:
    """Parse and check an array message's label header of ``kind``."""
    if isinstance(label, str) and len(label) <= MAX_LABEL:
        match = _CANONICAL.fullmatch(label)
        if match is not None and match.group(1) == kind:
            values = [int(g) if g is not None else 0 for g in match.groups()[1:]]
            if max(values) < _INT_LIMIT:
                return Header(kind, *values)
    pairs = _parse_pairs(label, field)
    required = {"kind", *INT_KEYS}
    missing, unknown = required - set(pairs), set(pairs) - required - set(ID_KEYS)
    if missing or unknown:
        raise MessageError(
            f"{field}: header keys wrong (missing {sorted(missing)}, unknown {sorted(unknown)})"
        )
    if pairs["kind"] != kind:
        raise MessageError(f"{field}: message kind {pairs['kind']!r}, expected {kind!r}")
    values = {key: _parse_int(pairs, key, field) for key in (*INT_KEYS, *ID_KEYS) if key in pairs}
    return Header(kind, **values)


def header_kind(msg: Any) -> str:
    """The ``kind=`` of an array message's label header (a message or its serialized bytes),
    unchecked ('' if there is none); the matching ``decode_*`` checks everything."""
    for recent in tuple(_RECENT.values()):  # encoded here (module docstring)
        if recent.buf is msg:
            return recent.kind
    if isinstance(msg, _RAW):  # only the first label: the decoder parses the rest once
        label = cdr.first_label(msg)
    else:
        dims = getattr(getattr(msg, "layout", None), "dim", None)
        label = dims[0].label if dims else ""
    if not isinstance(label, str) or not label.startswith(f"{SCHEMA} kind="):
        return ""
    return label[len(SCHEMA) + 6 :].partition(" ")[0]


def fields_label(fields: Sequence[tuple[str, int]]) -> str:
    """``[("action", 6), ("logp", 1)]`` -> ``'action:6,logp:1'``."""
    return ",".join(f"{name}:{width}" for name, width in fields)


# ------------------------------------------------------------------ float32 arrays
#: What a subscription created with ``raw=True`` delivers: the serialized message.
_RAW = (bytes, bytearray, memoryview)


def _encode_array(
    header: Header, axes: Sequence[str], values: np.ndarray, raw: bool = False
) -> Float32MultiArray | bytes:
    """The message, or with ``raw`` its serialized bytes (:mod:`acpo_msgs_py.cdr`, the same
    message on the wire, for ``publish(bytes)``)."""
    data = np.ascontiguousarray(values, dtype=np.float32)
    if data.ndim != len(axes):
        raise ValueError(f"{header.kind}: expected {len(axes)} axes, got shape {data.shape}")
    label = header.label()
    key = (tuple(axes), data.shape)
    layout = _LAYOUTS.get(key)
    if layout is None:
        layout = _Layout.of(axes, data.shape)
        if len(_LAYOUTS) >= _MAX_LAYOUTS:  # a bounded memo: a stream has one or two shapes
            _LAYOUTS.clear()
        _LAYOUTS[key] = layout
    if raw:
        head = cdr.pack_dim(label, 1, data.size)
        buf = cdr.pack_with_dims(1 + len(layout.labels), head + layout.packed, data)
        _RECENT[header.kind] = _Encoded.of(buf, header, label, layout)  # module docstring
        return buf
    dims = [cdr.Dim(label, 1, data.size), *layout.dims]
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=d[0], size=d[1], stride=d[2]) for d in dims]
    msg.layout.data_offset = 0
    msg.data = array.array("f", data.tobytes())
    return msg


class _Layout(NamedTuple):
    """The dimensions after the label header of one (axes, shape): their entries, labels and
    sizes, and their CDR bytes (:func:`acpo_msgs_py.cdr.pack_dims`)."""

    dims: list[cdr.Dim]
    labels: list[str]
    sizes: list[int]
    packed: bytes
    nul_free: bool  # no label has a NUL (which the parser would refuse)

    @classmethod
    def of(cls, axes: Sequence[str], shape: Sequence[int]) -> _Layout:
        sizes = [int(size) for size in shape]
        dims = []
        for i, (label, size) in enumerate(zip(axes, sizes, strict=True)):
            dims.append(cdr.Dim(label, size, math.prod(sizes[i:])))  # C order
        labels = [str(label) for label in axes]
        nul_free = not any("\0" in label for label in labels)
        return cls(dims, labels, sizes, cdr.pack_dims(dims), nul_free)


#: (axes, shape) -> its :class:`_Layout`, for every encode of that shape.
_LAYOUTS: dict[tuple[tuple[str, ...], tuple[int, ...]], _Layout] = {}
_MAX_LAYOUTS = 64


class _Encoded(NamedTuple):
    """The raw message this process last encoded of one kind (module docstring), with what its
    parse would give: the header (None if the parser refuses it, so that a decode takes the
    full path, which says why), the axes' labels and sizes."""

    buf: bytes
    kind: str
    header: Header | None
    labels: list[str]
    sizes: list[int]

    @classmethod
    def of(cls, buf: bytes, header: Header, label: str, layout: _Layout) -> _Encoded:
        values = [int(v) for v in header[1:]]
        parsed = None
        if (
            len(label) <= MAX_LABEL
            and " " not in header.kind
            and min(values) >= 0
            and max(values) < _INT_LIMIT
            and layout.nul_free
            and "\0" not in label
        ):
            parsed = Header(header.kind, *values)
        return cls(buf, header.kind, parsed, layout.labels, layout.sizes)


#: kind -> the raw message last encoded of that kind, and what its parse would give
_RECENT: dict[str, _Encoded] = {}


def _recalled(
    msg: Any, kind: str, axes: Sequence[str | None], shape: Sequence[int | None]
) -> tuple[Header, np.ndarray, list[str]] | None:
    """``_decode_array`` of the last ``kind`` this process encoded, if ``msg`` is that very
    object and its header is one the parser accepts (else None: the full path)."""
    recent = _RECENT.get(kind)
    if recent is None or recent.buf is not msg or recent.header is None:
        return None
    buf, labels, sizes = recent.buf, recent.labels, recent.sizes
    if len(labels) != len(axes):
        raise MessageError(
            f"{kind}: layout.dim has {1 + len(labels)} entries, expected {1 + len(axes)}"
        )
    _check_axes(kind, labels, sizes, axes, shape)
    total = math.prod(sizes)  # the payload ends the message (cdr.pack_float32_array)
    data = np.frombuffer(buf, dtype="<f4", count=total, offset=len(buf) - 4 * total)
    return recent.header, data.reshape(sizes), list(labels)


def _check_axes(
    kind: str,
    labels: Sequence[str],
    sizes: Sequence[int],
    axes: Sequence[str | None],
    shape: Sequence[int | None],
) -> None:
    for i, (label, size, want_label, want_size) in enumerate(
        zip(labels, sizes, axes, shape, strict=True), start=1
    ):
        if want_label is not None and label != want_label:
            raise MessageError(
                f"{kind}: layout.dim[{i}].label is {label[:40]!r}, not {want_label!r}"
            )
        if want_size is not None and size != want_size:
            raise MessageError(
                f"{kind}: layout.dim[{i}] ({label[:40]}) has size {size}, expected {want_size}"
            )


def _decode_array(
    msg: Any, kind: str, axes: Sequence[str | None], shape: Sequence[int | None]
) -> tuple[Header, np.ndarray, list[str]]:
    """Check the layout against ``axes`` (None: any label, checked by the caller) and
    ``shape`` (None: any size); return the header, the array and the axis labels. ``msg`` is a
    ``Float32MultiArray`` or its serialized bytes (a ``raw=True`` subscription's)."""
    recalled = _recalled(msg, kind, axes, shape)  # encoded here (module docstring)
    if recalled is not None:
        return recalled
    if isinstance(msg, _RAW):
        decoded = cdr.unpack_float32_array(msg, MessageError)
        dims, data_offset, data = decoded.dims, decoded.data_offset, decoded.data
    elif isinstance(msg, Float32MultiArray):
        dims, data_offset = list(msg.layout.dim), msg.layout.data_offset
        data = np.frombuffer(msg.data, dtype=np.float32)
    else:
        raise MessageError(
            f"{kind}: expected std_msgs/Float32MultiArray, got {type(msg).__name__}"
        )
    if len(dims) != 1 + len(axes):
        raise MessageError(f"{kind}: layout.dim has {len(dims)} entries, expected {1 + len(axes)}")
    header = parse_header(dims[0].label, kind)
    if data_offset != 0:
        raise MessageError(f"{kind}: layout.data_offset is {data_offset}, expected 0")
    sizes = [int(d.size) for d in dims[1:]]
    labels = [str(d.label) for d in dims[1:]]
    total = math.prod(sizes)
    if dims[0].size != 1 or dims[0].stride != total:
        raise MessageError(f"{kind}: layout.dim[0] must have size 1 and stride {total}")
    _check_axes(kind, labels, sizes, axes, shape)
    for i, d in enumerate(dims[1:], start=1):
        if d.stride != math.prod(sizes[i - 1 :]):
            raise MessageError(f"{kind}: layout.dim[{i}].stride {d.stride} is not C-order")
    if data.size != total:
        raise MessageError(f"{kind}: data has {data.size} values, layout says {total}")
    return header, data.reshape(sizes), labels


def _require_finite(kind: str, name: str, values: np.ndarray) -> None:
    # One reduction: a float64 sum of float32 values is finite exactly when every value is.
    if not math.isfinite(values.sum(dtype=np.float64)):
        raise MessageError(f"{kind}: field {name!r} has non-finite values")


def _parse_fields(kind: str, label: str, index: int) -> tuple[tuple[str, int], ...]:
    fields = _FIELD_LISTS.get(label)
    if fields is None:
        fields = _parse_field_list(kind, label, index)
        if len(label) <= MAX_LABEL:  # a bounded memo of the (short) labels that parsed
            if len(_FIELD_LISTS) >= _MAX_LAYOUTS:
                _FIELD_LISTS.clear()
            _FIELD_LISTS[label] = fields
    return fields


#: field-list label -> its fields (only labels that parsed)
_FIELD_LISTS: dict[str, tuple[tuple[str, int], ...]] = {}


def _parse_field_list(kind: str, label: str, index: int) -> tuple[tuple[str, int], ...]:
    fields = []
    for part in label.split(","):
        name, sep, width = part.partition(":")
        if not sep or not name or not _is_decimal(width) or len(width) > 9:
            raise MessageError(
                f"{kind}: layout.dim[{index}].label {label[:60]!r} is not a field list"
            )
        fields.append((name, int(width)))
    return tuple(fields)


def _split_fields(
    kind: str,
    values: np.ndarray,
    label: str,
    index: int,
    expected: Sequence[tuple[str, int | None]],
) -> dict[str, np.ndarray]:
    """Split the last axis of ``values`` by its field-list label, checked against ``expected``
    (names in order, widths where known)."""
    fields = _parse_fields(kind, label, index)
    names = [name for name, _ in fields]
    if names != [name for name, _ in expected]:
        raise MessageError(
            f"{kind}: layout.dim[{index}] fields are {names}, expected {[n for n, _ in expected]}"
        )
    for (name, width), (_, want) in zip(fields, expected, strict=True):
        if want is not None and width != want:
            raise MessageError(f"{kind}: field {name!r} has width {width}, expected {want}")
    if sum(width for _, width in fields) != values.shape[-1]:
        raise MessageError(f"{kind}: field widths do not add up to layout.dim[{index}].size")
    out, start = {}, 0
    for name, width in fields:
        out[name] = values[..., start : start + width]
        start += width
    return out


def _flags(kind: str, name: str, values: np.ndarray) -> np.ndarray:
    if not np.isin(values, (0.0, 1.0)).all():
        raise MessageError(f"{kind}: field {name!r} must be 0 or 1")
    return values.astype(bool)


# ------------------------------------------------------------------ observation
def encode_observation(
    obs: np.ndarray,
    seq: int,
    policy: int,
    sim: int = 0,
    step: int = 0,
    raw: bool = False,
    **ids: int,
):
    """Observations ``(N, obs_dim)`` of one vector step; ``ids``: the protocol identities
    (``learner``, ``sha``, ``attempt``, ``node``); the ``crc`` of the data is added here.
    ``raw``: the serialized message (bytes) instead of the message object."""
    data = np.ascontiguousarray(obs, dtype=np.float32)
    header = Header("observation", seq, policy, sim, step, crc=data_crc(data), **ids)
    return _encode_array(header, ("env", "obs"), data, raw)


def decode_observation(
    msg: Any, num_envs: int | None = None, obs_dim: int | None = None
) -> tuple[Header, np.ndarray]:
    """-> header, obs ``(N, obs_dim)``; the data must match the header's ``crc``."""
    header, obs, _ = _decode_array(msg, "observation", ("env", "obs"), (num_envs, obs_dim))
    _require_finite("observation", "obs", obs)
    if data_crc(obs) != header.crc:
        raise MessageError("observation: data do not match the header's crc")
    return header, obs


# ------------------------------------------------------------------ action
def encode_action(
    action: np.ndarray,
    logp: np.ndarray,
    seq: int,
    policy: int,
    sim: int = 0,
    step: int = 0,
    raw: bool = False,
    **ids: int,
):
    """Actions ``(N, act_dim)`` and their log-probs ``(N,)``, echoing the observation's seq
    (and its identities and ``crc``; ``node`` is the executor's incarnation). ``raw``: the
    serialized message (bytes)."""
    action = np.asarray(action, np.float32)
    values = np.concatenate([action, np.asarray(logp, np.float32).reshape(-1, 1)], axis=1)
    label = fields_label([("action", action.shape[1]), ("logp", 1)])
    header = Header("action", seq, policy, sim, step, **ids)
    return _encode_array(header, ("env", label), values, raw)


def decode_action(
    msg: Any, num_envs: int | None = None, act_dim: int | None = None
) -> tuple[Header, np.ndarray, np.ndarray]:
    """-> header, action ``(N, act_dim)``, logp ``(N,)``."""
    width = None if act_dim is None else act_dim + 1
    header, values, labels = _decode_array(msg, "action", ("env", None), (num_envs, width))
    parts = _split_fields("action", values, labels[1], 2, [("action", act_dim), ("logp", 1)])
    if not math.isfinite(values.sum(dtype=np.float64)):  # the two fields are all the columns
        _require_finite("action", "action", parts["action"])  # which one, in this order
        _require_finite("action", "logp", parts["logp"])
    return header, parts["action"], parts["logp"][:, 0]


# ------------------------------------------------------------------ resync
def encode_resync(
    seq: int, policy: int, sim: int = 0, step: int = 0, raw: bool = False, **ids: int
):
    """The executor's answer to an observation of an epoch attempt it cannot continue (it
    restarted, or lost its sampling stream): "restart this epoch from its boundary". Sent on
    ``executor/action``; echoes the observation's header; carries no data. ``raw``: the
    serialized message (bytes)."""
    header = Header("resync", seq, policy, sim, step, **ids)
    return _encode_array(header, ("none",), np.zeros(0, np.float32), raw)


def decode_resync(msg: Any) -> Header:
    header, _, _ = _decode_array(msg, "resync", ("none",), (0,))
    return header


# ------------------------------------------------------------------ reward and cost
def encode_reward(
    reward: np.ndarray, seq: int, policy: int, sim: int = 0, step: int = 0, **ids: int
):
    """Per-step rewards ``(N,)`` (inspection stream)."""
    return _encode_array(Header("reward", seq, policy, sim, step, **ids), ("env",), reward)


def decode_reward(msg: Any, num_envs: int | None = None) -> tuple[Header, np.ndarray]:
    header, reward, _ = _decode_array(msg, "reward", ("env",), (num_envs,))
    _require_finite("reward", "reward", reward)
    return header, reward


def encode_cost(cost: np.ndarray, seq: int, policy: int, sim: int = 0, step: int = 0, **ids: int):
    """Per-step costs ``(N, K)`` (inspection stream)."""
    return _encode_array(Header("cost", seq, policy, sim, step, **ids), ("env", "cost"), cost)


def decode_cost(
    msg: Any, num_envs: int | None = None, num_costs: int | None = None
) -> tuple[Header, np.ndarray]:
    header, cost, _ = _decode_array(msg, "cost", ("env", "cost"), (num_envs, num_costs))
    _require_finite("cost", "cost", cost)
    return header, cost


# ------------------------------------------------------------------ transitions
class TransitionChunk(
    NamedTuple("_TransitionChunk", [("header", Header), *((name, np.ndarray) for name in FIELDS)])
):
    """``T`` consecutive vector steps of one sim: the header, then the fields of
    :mod:`acpo_msgs_py.transition` with a leading ``T`` axis (obs/next_obs ``(T, N, obs_dim)``,
    action ``(T, N, act_dim)``, logp/reward ``(T, N)``, cost ``(T, N, K)``,
    terminated/truncated ``(T, N)`` bool). The header's ``seq`` and ``step`` are those of the
    first step."""

    __slots__ = ()

    @property
    def steps(self) -> int:
        return self.obs.shape[0]


def encode_transitions(
    obs: np.ndarray,
    next_obs: np.ndarray,
    action: np.ndarray,
    logp: np.ndarray,
    reward: np.ndarray,
    cost: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    seq: int,
    policy: int,
    sim: int = 0,
    step: int = 0,
    **ids: int,
):
    """Pack ``T`` vector steps (shapes as :class:`TransitionChunk`) into one message, one
    column group per field in :data:`~acpo_msgs_py.transition.FIELDS` order; ``ids``: the
    protocol identities of the epoch attempt (``learner``, ``sha``, ``attempt``, ``node``)."""
    arrays = (obs, next_obs, action, logp, reward, cost, terminated, truncated)
    t, n = np.shape(logp)
    columns = []
    for name, array_ in zip(FIELDS, arrays, strict=True):
        column = np.asarray(array_, np.float32)
        if name in SCALARS:
            column = column.reshape(t, n, 1)
        elif name == "cost":
            column = column.reshape(t, n, -1)
        columns.append(column)
    label = fields_label([(name, c.shape[-1]) for name, c in zip(FIELDS, columns, strict=True)])
    values = np.concatenate(columns, axis=-1)
    return _encode_array(
        Header("transitions", seq, policy, sim, step, **ids), ("step", "env", label), values
    )


def decode_transitions(
    msg: Any,
    num_envs: int | None = None,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    num_costs: int | None = None,
) -> TransitionChunk:
    header, values, labels = _decode_array(
        msg, "transitions", ("step", "env", None), (None, num_envs, None)
    )
    spec = TransitionSpec(obs_dim, act_dim, num_costs)
    parts = _split_fields("transitions", values, labels[2], 3, spec.widths())
    if parts["obs"].shape[-1] != parts["next_obs"].shape[-1]:
        raise MessageError("transitions: fields 'obs' and 'next_obs' differ in width")
    for name in VALUES:
        _require_finite("transitions", name, parts[name])
    if values.shape[0] == 0:
        raise MessageError("transitions: a chunk must hold at least one step")
    for name in FLAGS:
        parts[name] = _flags("transitions", name, parts[name])
    fields = {name: parts[name][..., 0] if name in SCALARS else parts[name] for name in FIELDS}
    return TransitionChunk(header=header, **fields)


# ------------------------------------------------------------------ inspection
class ArrayView(NamedTuple):
    """An array message as inspection tools show it (:func:`view_array`): its header, the
    labels of its axes after the header, its values by field, and ``error``, '' if the
    kind's ``decode_*`` accepts the message, else that decoder's :class:`MessageError` text."""

    header: Header
    axes: tuple[str, ...]
    fields: dict[str, np.ndarray]
    error: str


_ARRAY_DECODERS = {
    "observation": decode_observation,
    "action": decode_action,
    "resync": decode_resync,
    "reward": decode_reward,
    "cost": decode_cost,
    "transitions": decode_transitions,
}


def view_array(msg: Any) -> ArrayView:
    """Any array message of the contract, for display (``acpo-inspect echo``): the header of
    whatever kind it names, and the payload split by the last axis' field list
    (``action:6,logp:1``) or, without one, as a single field named after the kind. Unlike the
    ``decode_*`` functions it keeps non-finite values, bad flags and a wrong ``crc`` (they are
    reported in ``error``); it raises :class:`MessageError` only when there is no ACPO header
    to read or the layout does not describe the data."""
    kind = header_kind(msg)
    if not kind:
        raise MessageError("layout.dim[0].label: not an ACPO header")
    dims = list(msg.layout.dim)
    free = [None] * (len(dims) - 1)
    header, values, labels = _decode_array(msg, kind, free, free)
    if labels and ":" in labels[-1]:
        fields = _parse_fields(kind, labels[-1], len(labels))
        parts = _split_fields(kind, values, labels[-1], len(labels), fields)
    else:
        parts = {kind: values}
    decoder = _ARRAY_DECODERS.get(kind)
    error = f"{kind}: unknown message kind"
    if decoder is not None:
        try:
            decoder(msg)
            error = ""
        except MessageError as err:
            error = str(err)
    return ArrayView(header, tuple(labels), parts, error)


# ------------------------------------------------------------------ diagnostics helpers
def _number(value: float) -> str:
    return repr(float(value))


def _status_values(status: Any, kind: str) -> dict[str, str]:
    values: dict[str, str] = {}
    for kv in status.values:
        if kv.key in values:
            raise MessageError(f"{kind}: duplicate key {kv.key!r}")
        values[kv.key] = kv.value
    if values.get("schema") != SCHEMA:
        raise MessageError(
            f"{kind}: value 'schema' is {values.get('schema', '<missing>')[:20]!r}, "
            f"expected {SCHEMA!r}"
        )
    return values


def _float(values: dict[str, str], key: str, kind: str, finite: bool = True) -> float:
    try:
        number = float(values[key])
    except KeyError:
        raise MessageError(f"{kind}: missing value {key!r}") from None
    except ValueError:
        raise MessageError(f"{kind}: value {key!r} is not a number") from None
    if finite and not math.isfinite(number):
        raise MessageError(f"{kind}: value {key!r} is not finite")
    return number


def _int(values: dict[str, str], key: str, kind: str) -> int:
    text = values.get(key)
    if text is None:
        raise MessageError(f"{kind}: missing value {key!r}")
    if not _is_decimal(text) or len(text) > 19:
        raise MessageError(f"{kind}: value {key!r} is not a non-negative integer")
    return _check_int(f"{kind}: value {key!r}", int(text))


# ------------------------------------------------------------------ episodes
class EpisodeRecord(NamedTuple):
    """One finished episode: sim id, env index, policy version, return, length, costs (K,)."""

    sim: int
    env: int
    policy: int
    ret: float
    length: int
    cost: tuple[float, ...]


EPISODE_STATUS = "acpo/episode"


def encode_episodes(episodes: Sequence[EpisodeRecord], cost_names: Sequence[str], stamp=None):
    """One ``DiagnosticStatus`` per finished episode (``cost/<name>`` per constraint)."""
    msg = DiagnosticArray()
    if stamp is not None:
        msg.header.stamp = stamp
    for ep in episodes:
        if len(ep.cost) != len(cost_names):
            raise ValueError(f"episode has {len(ep.cost)} costs for {len(cost_names)} names")
        values = [
            KeyValue(key="schema", value=SCHEMA),
            KeyValue(key="sim", value=str(int(ep.sim))),
            KeyValue(key="env", value=str(int(ep.env))),
            KeyValue(key="policy", value=str(int(ep.policy))),
            KeyValue(key="return", value=_number(ep.ret)),
            KeyValue(key="length", value=str(int(ep.length))),
        ]
        values += [
            KeyValue(key=f"cost/{name}", value=_number(c))
            for name, c in zip(cost_names, ep.cost, strict=True)
        ]
        msg.status.append(
            DiagnosticStatus(
                level=DiagnosticStatus.OK,
                name=EPISODE_STATUS,
                message=f"return {float(ep.ret):.3f} length {int(ep.length)}",
                hardware_id=f"sim_{int(ep.sim)}",
                values=values,
            )
        )
    return msg


def decode_episodes(msg: Any, cost_names: Sequence[str] | None = None) -> list[EpisodeRecord]:
    """-> the episodes; with ``cost_names`` the cost keys must be exactly those."""
    kind = "episodes"
    if not isinstance(msg, DiagnosticArray):
        raise MessageError(f"{kind}: expected diagnostic_msgs/DiagnosticArray")
    out = []
    for i, status in enumerate(msg.status):
        if status.name != EPISODE_STATUS:
            raise MessageError(f"{kind}: status[{i}].name is {status.name[:40]!r}")
        values = _status_values(status, f"{kind}: status[{i}]")
        names = [k[len("cost/") :] for k in values if k.startswith("cost/")]
        if cost_names is not None and names != list(cost_names):
            raise MessageError(f"{kind}: status[{i}] costs {names}, expected {list(cost_names)}")
        known = {"schema", "sim", "env", "policy", "return", "length"}
        unknown = set(values) - known - {f"cost/{n}" for n in names}
        if unknown:
            raise MessageError(f"{kind}: status[{i}] unknown keys {sorted(unknown)}")
        where = f"{kind}: status[{i}]"
        out.append(
            EpisodeRecord(
                sim=_int(values, "sim", where),
                env=_int(values, "env", where),
                policy=_int(values, "policy", where),
                ret=_float(values, "return", where),
                length=_int(values, "length", where),
                cost=tuple(_float(values, f"cost/{n}", where) for n in names),
            )
        )
    return out


# ------------------------------------------------------------------ metrics
METRICS_STATUS = "acpo_learner/epoch"


class Metrics(NamedTuple):
    epoch: int
    policy: int
    values: dict[str, float]


def encode_metrics(
    stats: dict[str, float], epoch: int, policy: int, hardware_id: str = "", stamp=None
):
    """One ``DiagnosticStatus`` per epoch: every statistic as a ``KeyValue`` (repr floats,
    exact on decode). Statistics may be non-finite: they are diagnostics, not training data."""
    reserved = sorted({"schema", "epoch", "policy"} & set(stats))
    if reserved:
        raise ValueError(f"statistics may not be named {reserved} (reserved metrics keys)")
    msg = DiagnosticArray()
    if stamp is not None:
        msg.header.stamp = stamp
    values = [
        KeyValue(key="schema", value=SCHEMA),
        KeyValue(key="epoch", value=str(int(epoch))),
        KeyValue(key="policy", value=str(int(policy))),
    ]
    values += [KeyValue(key=key, value=_number(v)) for key, v in stats.items()]
    msg.status.append(
        DiagnosticStatus(
            level=DiagnosticStatus.OK,
            name=METRICS_STATUS,
            message=f"epoch {int(epoch)}",
            hardware_id=hardware_id,
            values=values,
        )
    )
    return msg


def decode_metrics(msg: Any) -> Metrics:
    kind = "metrics"
    if not isinstance(msg, DiagnosticArray):
        raise MessageError(f"{kind}: expected diagnostic_msgs/DiagnosticArray")
    if len(msg.status) != 1 or msg.status[0].name != METRICS_STATUS:
        raise MessageError(f"{kind}: expected exactly one status named {METRICS_STATUS!r}")
    values = _status_values(msg.status[0], kind)
    stats = {
        key: _float(values, key, kind, finite=False)
        for key in values
        if key not in ("schema", "epoch", "policy")
    }
    return Metrics(_int(values, "epoch", kind), _int(values, "policy", kind), stats)


# ------------------------------------------------------------------ node status (/diagnostics)
#: ROS diagnostic levels (``diagnostic_msgs/DiagnosticStatus``), by name.
LEVELS = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
}


class NodeStatus(NamedTuple):
    """One node's protocol status: ``level`` one of :data:`LEVELS`' names, a one-line
    ``message`` (what it does or waits for), the node's name, and string ``values``."""

    level: str
    name: str
    message: str
    hardware_id: str = ""
    values: dict[str, str] = {}  # noqa: RUF012  (a NamedTuple default is never mutated)


def encode_status(status: NodeStatus, stamp=None) -> DiagnosticArray:
    """A ``DiagnosticArray`` with one status, for ``/diagnostics`` (the ROS convention)."""
    msg = DiagnosticArray()
    if stamp is not None:
        msg.header.stamp = stamp
    values = [KeyValue(key="schema", value=SCHEMA)]
    values += [KeyValue(key=str(k), value=str(v)) for k, v in status.values.items()]
    msg.status.append(
        DiagnosticStatus(
            level=LEVELS[status.level],
            name=status.name,
            message=status.message,
            hardware_id=status.hardware_id,
            values=values,
        )
    )
    return msg


def decode_status(msg: Any) -> list[NodeStatus]:
    """-> the statuses of a ``DiagnosticArray`` written by :func:`encode_status` (others, from
    other ROS nodes on ``/diagnostics``, raise :class:`MessageError`)."""
    kind = "diagnostics"
    if not isinstance(msg, DiagnosticArray):
        raise MessageError(f"{kind}: expected diagnostic_msgs/DiagnosticArray")
    names = {v: k for k, v in LEVELS.items()}
    out = []
    for i, status in enumerate(msg.status):
        values = _status_values(status, f"{kind}: status[{i}]")
        if status.level not in names:
            raise MessageError(f"{kind}: status[{i}].level {status.level!r} is not OK/WARN/ERROR")
        values.pop("schema")
        out.append(
            NodeStatus(
                names[status.level], status.name, status.message, status.hardware_id, values
            )
        )
    return out


# ------------------------------------------------------------------ image (sim/image)
IMAGE_ENCODING = "rgb8"
MAX_IMAGE_PIXELS = 4096 * 4096


def encode_image(frame: np.ndarray, stamp=None, frame_id: str = "") -> Image:
    """A ``sensor_msgs/Image`` (``rgb8``, rows packed) of an ``(H, W, 3)`` uint8 frame."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise MessageError(
            f"image: expected an (H, W, 3) uint8 frame, got {frame.dtype} {frame.shape}"
        )
    height, width, _ = frame.shape
    msg = Image(height=height, width=width, encoding=IMAGE_ENCODING, is_bigendian=0)
    msg.step = 3 * width
    if stamp is not None:
        msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.data = np.ascontiguousarray(frame).tobytes()
    return msg


def decode_image(msg: Any) -> np.ndarray:
    """-> the ``(H, W, 3)`` uint8 frame of an ``rgb8`` Image (row padding in ``step`` allowed)."""
    kind = "image"
    if not isinstance(msg, Image):
        raise MessageError(f"{kind}: expected sensor_msgs/Image")
    if msg.encoding != IMAGE_ENCODING:
        raise MessageError(f"{kind}: encoding {msg.encoding!r}, expected {IMAGE_ENCODING!r}")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height * width > MAX_IMAGE_PIXELS or step < 3 * width:
        raise MessageError(f"{kind}: bad size {width}x{height} or step {step}")
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size != height * step:
        raise MessageError(f"{kind}: {data.size} data bytes, expected height*step {height * step}")
    return data.reshape(height, step)[:, : 3 * width].reshape(height, width, 3).copy()


# ------------------------------------------------------------------ policy
class PolicyMessage(NamedTuple):
    """A decoded policy: its version, sha256 (hex), tensors and string metadata, and the
    announcement's ``learner`` incarnation and ``announce`` counter (label only, outside the
    payload: a resumed learner announces the same payload as the run it continues)."""

    version: int
    sha256: str
    tensors: dict[str, np.ndarray]
    metadata: dict[str, str]
    learner: int = 0
    announce: int = 0


class PolicyLabel(NamedTuple):
    """The policy message's label header, without the payload."""

    version: int
    sha256: str
    learner: int = 0
    announce: int = 0


POLICY_FORMAT = "safetensors"


def _policy_label(version: int, digest: str, learner: int, announce: int) -> str:
    label = f"{SCHEMA} kind=policy version={int(version)} format={POLICY_FORMAT} sha256={digest}"
    if learner:
        label += f" learner={int(learner)}"
    if announce:
        label += f" announce={int(announce)}"
    return label


def encode_policy(
    tensors: dict[str, np.ndarray],
    version: int,
    metadata: dict[str, str],
    learner: int = 0,
    announce: int = 0,
):
    """Safetensors payload (never pickle) in a ``UInt8MultiArray``; the one dimension's label
    carries ``acpo/2 kind=policy version=V format=safetensors sha256=<hex>`` and, when not 0,
    ``learner=L`` (the announcing learner's incarnation) and ``announce=n`` (how many times
    this learner re-announced version V asking for the epoch from its boundary)."""
    from safetensors.numpy import save

    arrays = {k: np.asarray(v) for k, v in tensors.items()}
    # reshape: np.ascontiguousarray returns at least 1-d, which would turn scalars into (1,)
    payload = save(
        {k: np.ascontiguousarray(v).reshape(v.shape) for k, v in arrays.items()},
        metadata=metadata or None,  # safetensors 0.8 writes invalid JSON for ({}, metadata={})
    )
    digest = hashlib.sha256(_sorted_metadata(payload)).hexdigest()
    msg = UInt8MultiArray()
    label = _policy_label(version, digest, learner, announce)
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(payload), stride=len(payload))]
    msg.data = _sorted_metadata(payload)
    return msg


def _sorted_metadata(payload: bytes) -> bytes:
    """The payload with its ``__metadata__`` entries in sorted order: safetensors writes them
    in hash-map order, which differs between processes, and a resumed learner must announce
    the very payload (and sha256) of the run it continues (docs/protocol.md). The header keeps
    its length (same entries, same compact JSON), so the data offsets stay valid."""
    size = int.from_bytes(payload[:8], "little")
    raw = payload[8 : 8 + size]
    header = json.loads(raw)
    if "__metadata__" not in header:
        return payload
    header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (size - len(text))  # safetensors pads its header with spaces
    if len(text) != size or json.loads(text) != json.loads(raw):
        return payload  # a header this function does not reproduce: leave it as written
    return payload[:8] + text + payload[8 + size :]


def reannounce_policy(msg: Any, announce: int):
    """The same policy message (same payload, no re-encoding) with another ``announce``."""
    label = decode_policy_label(msg)
    out = UInt8MultiArray()
    size = len(msg.data)
    text = _policy_label(label.version, label.sha256, label.learner, announce)
    out.layout.dim = [MultiArrayDimension(label=text, size=size, stride=size)]
    out.data = msg.data
    return out


def decode_policy_label(msg: Any) -> PolicyLabel:
    """Check the policy message's layout and header; return its label's values without
    touching the payload."""
    kind = "policy"
    if not isinstance(msg, UInt8MultiArray):
        raise MessageError(f"{kind}: expected std_msgs/UInt8MultiArray, got {type(msg).__name__}")
    dims = list(msg.layout.dim)
    if len(dims) != 1:
        raise MessageError(f"{kind}: layout.dim has {len(dims)} entries, expected 1")
    field = f"{kind}: layout.dim[0].label"
    pairs = _parse_pairs(dims[0].label, field)
    required = {"kind", "version", "format", "sha256"}
    if not required <= set(pairs) or set(pairs) - required - {"learner", "announce"}:
        raise MessageError(f"{kind}: header keys {sorted(pairs)}, expected {sorted(required)}")
    if pairs["kind"] != kind:
        raise MessageError(f"{kind}: message kind {pairs['kind']!r}, expected 'policy'")
    if pairs["format"] != POLICY_FORMAT:
        raise MessageError(f"{kind}: payload format {pairs['format'][:40]!r} is not supported")
    digest = pairs["sha256"]
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise MessageError(f"{kind}: header sha256 is not a hex digest")
    version = _parse_int(pairs, "version", field)
    learner = _parse_int(pairs, "learner", field) if "learner" in pairs else 0
    announce = _parse_int(pairs, "announce", field) if "announce" in pairs else 0
    if dims[0].size != len(msg.data) or dims[0].stride != len(msg.data):
        raise MessageError(f"{kind}: layout.dim[0] size/stride do not match the payload length")
    if dims[0].size > MAX_POLICY_BYTES:
        raise MessageError(f"{kind}: payload larger than {MAX_POLICY_BYTES} bytes")
    return PolicyLabel(version, digest, learner, announce)


def decode_policy_header(msg: Any) -> tuple[int, str]:
    """Check the policy message's layout and header; return ``(version, sha256)`` without
    touching the payload."""
    label = decode_policy_label(msg)
    return label.version, label.sha256


def decode_policy(msg: Any) -> PolicyMessage:
    """Verify the sha256 and parse the safetensors payload (no pickle, no code execution)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load

    label = decode_policy_label(msg)
    payload = bytes(msg.data)
    if hashlib.sha256(payload).hexdigest() != label.sha256:
        raise MessageError("policy: payload sha256 does not match the header")
    try:
        tensors = load(payload)
        metadata = _safetensors_metadata(payload)
    except (SafetensorError, ValueError, TypeError, KeyError) as err:
        raise MessageError(f"policy: payload is not a valid safetensors file ({err})") from None
    for name, tensor in tensors.items():
        if tensor.dtype.kind == "f" and not np.isfinite(tensor).all():
            raise MessageError(f"policy: tensor {name!r} has non-finite values")
    return PolicyMessage(
        label.version, label.sha256, tensors, metadata, label.learner, label.announce
    )


def _safetensors_metadata(payload: bytes) -> dict[str, str]:
    """The ``__metadata__`` string map of a safetensors header (a JSON object)."""
    size = int.from_bytes(payload[:8], "little")
    header = json.loads(payload[8 : 8 + size])
    metadata = header.get("__metadata__", {}) or {}
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
        raise ValueError("metadata must map strings to strings")
    return dict(metadata)
