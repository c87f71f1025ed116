"""Property-based fuzzing of every ``acpo_msgs_py.codec`` decoder.

A decoder given anything either returns arrays that honour the contract or raises
:class:`MessageError`; no other exception (IndexError, KeyError, OverflowError, UnicodeError,
numpy or safetensors errors) may escape. Valid random inputs always round-trip exactly.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, UInt8MultiArray

from acpo_msgs_py import codec
from acpo_msgs_py.codec import EPISODE_STATUS, METRICS_STATUS, EpisodeRecord, Header, MessageError
from acpo_msgs_py.transition import FIELDS

FUZZ = settings(
    max_examples=250,
    deadline=None,
    database=None,  # nothing written into the repository
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

KINDS = ("observation", "action", "reward", "cost", "transitions")
U32 = 2**32 - 1
LIMIT = 2**63

# ------------------------------------------------------------------ building blocks
header_ints = st.one_of(
    st.integers(0, 3),
    st.integers(0, LIMIT - 1),
    st.sampled_from([2**24 + 1, 2**53 + 1, LIMIT - 1]),
)
uint32 = st.one_of(st.integers(0, 6), st.integers(0, U32), st.sampled_from([U32, 2**31]))
expected_size = st.none() | st.integers(0, 5)

#: characters that matter to the parsers, including digits that are not ASCII digits
TRICKY = list(" =:,/-+._0123456789aAfxe\x00\t\n\u00b2\u00b3\u0663\uff11\u00e9\u2028\ud800")
tricky_text = st.text(st.sampled_from(TRICKY), max_size=12)
#: what str.isdigit() accepts but int() rejects (superscripts) or reads (other scripts' digits)
digitish = st.one_of(
    st.sampled_from(["\u00b2", "\u00b3", "\u00b9", "\u0663", "\uff11", "1\u00b2", "\u0663\u0663"]),
    st.text(st.sampled_from("0123456789\u00b2\u00b3\u00b9\u0663\uff11"), min_size=1, max_size=4),
)
any_text = st.one_of(st.text(max_size=40), tricky_text, st.text(st.characters(), max_size=600))


EDITS = [
    "flip",
    "insert",
    "delete",
    "value",
    "value",
    "value",
    "dup",
    "drop",
    "swap",
    "cut",
    "pad",
]


@st.composite
def mutated(draw, text: str, min_edits: int = 0) -> str:
    """``text`` with a few edits: flip/insert/delete a character, or tamper with its tokens."""
    for _ in range(draw(st.integers(min_edits, 3))):
        op = draw(st.sampled_from(EDITS))
        sep = " " if " " in text else ","
        tokens = text.split(sep)
        if op in ("flip", "insert", "delete", "cut") and text:
            i = draw(st.integers(0, len(text) - 1))
            char = draw(st.sampled_from(TRICKY) | st.characters())
            text = {
                "flip": text[:i] + char + text[i + 1 :],
                "insert": text[:i] + char + text[i:],
                "delete": text[:i] + text[i + 1 :],
                "cut": text[:i],
            }[op]
        elif op == "value" and tokens:
            i = draw(st.integers(0, len(tokens) - 1))
            key, sepc, _ = tokens[i].partition("=" if "=" in tokens[i] else ":")
            value = draw(digitish | tricky_text | st.integers(-5, 2**70).map(str))
            tokens[i] = key + (sepc or "=") + value
            text = sep.join(tokens)
        elif op == "dup" and tokens:
            tokens.insert(0 if len(tokens) == 1 else 1, draw(st.sampled_from(tokens)))
            text = sep.join(tokens)
        elif op == "drop" and len(tokens) > 1:
            del tokens[draw(st.integers(1, len(tokens) - 1))]
            text = sep.join(tokens)
        elif op == "swap" and len(tokens) > 1:
            i, j = draw(st.integers(0, len(tokens) - 1)), draw(st.integers(0, len(tokens) - 1))
            tokens[i], tokens[j] = tokens[j], tokens[i]
            text = sep.join(tokens)
        elif op == "pad":
            text += draw(st.sampled_from([" ", "  x=1", " " + "k=v " * 130, ","]))
    return text


@st.composite
def header_labels(draw) -> str:
    kind = draw(st.sampled_from([*KINDS, "policy", "episode", ""]))
    label = Header(kind, *(draw(header_ints) for _ in range(4))).label()
    return draw(st.one_of(st.just(label), mutated(label), any_text))


def _transition_label(d=2, a=1, k=1) -> str:
    names = FIELDS
    return codec.fields_label(list(zip(names, (d, d, a, 1, 1, k, 1, 1), strict=True)))


@st.composite
def field_lists(draw) -> str:
    names = [*FIELDS, "action", "logp", "x", ""]
    pairs = draw(
        st.lists(
            st.tuples(
                st.sampled_from(names) | tricky_text,
                st.integers(0, 4) | uint32 | digitish,
            ),
            max_size=9,
        )
    )
    base = draw(
        st.sampled_from(["action:2,logp:1", "action:0,logp:1", _transition_label()])
        | st.just(codec.fields_label(pairs))
    )
    return draw(mutated(base))


axis_labels = st.one_of(
    st.sampled_from(["env", "obs", "step", "cost", "", "action:1,logp:1", _transition_label()]),
    field_lists(),
    any_text,
)
float32s = st.one_of(
    st.floats(width=32),
    st.sampled_from([0.0, -0.0, 1.0, 0.5, 2.0, -1.0, 1e-45, math.nan, math.inf, -math.inf]),
)


@st.composite
def random_float_msgs(draw) -> Float32MultiArray:
    """Layouts that are mostly self-consistent (so the later checks get reached), with random
    labels, sizes, strides, offsets and data."""
    sizes = draw(st.lists(st.integers(0, 3) | uint32, max_size=4))
    if draw(st.booleans()):
        sizes = [s % 4 for s in sizes]
    total = math.prod(sizes)
    strides = [math.prod(sizes[i:]) for i in range(len(sizes))]
    dims = []
    if draw(st.integers(0, 9)):
        dims.append((draw(header_labels()), 1, total))
    dims += [
        (draw(axis_labels), size, stride) for size, stride in zip(sizes, strides, strict=True)
    ]
    dims = [
        (label, size, stride if draw(st.integers(0, 5)) else draw(uint32))
        for label, size, stride in dims
    ]
    msg = Float32MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=label, size=size % (U32 + 1), stride=stride % (U32 + 1))
        for label, size, stride in dims
    ]
    msg.layout.data_offset = 0 if draw(st.integers(0, 5)) else draw(uint32)
    n = total if total <= 64 and draw(st.integers(0, 4)) else draw(st.integers(0, 64))
    msg.data = draw(st.lists(float32s, min_size=n, max_size=n))
    return msg


@st.composite
def valid_float_msgs(draw, kind: str | None = None):
    """A valid encoded message of ``kind`` and the arrays it was made of."""
    kind = kind or draw(st.sampled_from(KINDS))
    n = draw(st.integers(1 if kind == "transitions" else 0, 3))
    d, a, k, t = (draw(st.integers(1, 3)) for _ in range(4))
    elems = st.floats(width=32, allow_nan=False, allow_infinity=False)

    def arr(*shape):
        return draw(hnp.arrays(np.float32, shape, elements=elems))

    ints = {key: draw(header_ints) for key in codec.INT_KEYS}
    if kind == "observation":
        arrays = {"obs": arr(n, d)}
        msg = codec.encode_observation(arrays["obs"], **ints)
    elif kind == "action":
        arrays = {"action": arr(n, a), "logp": arr(n)}
        msg = codec.encode_action(arrays["action"], arrays["logp"], **ints)
    elif kind == "reward":
        arrays = {"reward": arr(n)}
        msg = codec.encode_reward(arrays["reward"], **ints)
    elif kind == "cost":
        arrays = {"cost": arr(n, k)}
        msg = codec.encode_cost(arrays["cost"], **ints)
    else:
        arrays = {
            "obs": arr(t, n, d),
            "next_obs": arr(t, n, d),
            "action": arr(t, n, a),
            "logp": arr(t, n),
            "reward": arr(t, n),
            "cost": arr(t, n, k),
            "terminated": draw(hnp.arrays(np.bool_, (t, n))),
            "truncated": draw(hnp.arrays(np.bool_, (t, n))),
        }
        msg = codec.encode_transitions(**arrays, **ints)
    shape = {"n": n, "d": d, "a": a, "k": k}
    return kind, msg, arrays, Header(kind, **ints), shape


@st.composite
def mutated_float_msgs(draw, with_kind: bool = False):
    """A valid message with 1-3 tamperings: a label char, a size, a stride, the data length,
    the data offset, an injected value, a dim dropped, duplicated or moved."""
    kind, msg, _, _, _ = draw(valid_float_msgs())
    for _ in range(draw(st.integers(1, 3))):
        dims = list(msg.layout.dim)
        data = list(msg.data)
        op = draw(
            st.sampled_from(
                ["label", "size", "size1", "stride", "data", "offset", "value", "dims"]
            )
        )
        i = draw(st.integers(0, max(len(dims) - 1, 0)))
        if op == "label" and dims:
            dims[i].label = draw(mutated(dims[i].label))
        elif op == "size" and dims:
            dims[i].size = draw(uint32)
        elif op == "size1" and dims:
            dims[i].size = max(0, dims[i].size + draw(st.sampled_from([-1, 1])))
        elif op == "stride" and dims:
            dims[i].stride = draw(uint32)
        elif op == "data":
            cut = draw(st.integers(0, len(data) + 3))
            data = data[:cut] + [0.0] * max(0, cut - len(data))
        elif op == "offset":
            msg.layout.data_offset = draw(uint32)
        elif op == "value" and data:
            data[draw(st.integers(0, len(data) - 1))] = draw(float32s)
        elif op == "dims" and dims:
            action = draw(st.sampled_from(["drop", "dup", "move"]))
            moved = dims.pop(i)
            if action == "dup":
                dims.insert(i, moved)
                dims.insert(i, MultiArrayDimension(label=moved.label, size=moved.size, stride=1))
            elif action == "move":
                dims.insert(draw(st.integers(0, len(dims))), moved)
        msg.layout.dim = dims
        msg.data = data
    return (kind, msg) if with_kind else msg


# ------------------------------------------------------------------ diagnostics
KEYS = ["schema", "sim", "env", "policy", "return", "length", "epoch", "cost/hazard", "cost/"]
VALUES = [
    "acpo/2",
    "acpo/2",
    "",
    "nan",
    "inf",
    "-inf",
    "1e999",
    "-1",
    "+1",
    "0x1",
    "1_000",
    " 1 ",
    "1.5",
    "-0.0",
    "\u00b2",
    "\u0663",
    "\uff11",
    str(LIMIT),
    str(LIMIT - 1),
    "9" * 25,
    "9" * 5000,
]
kv_values = st.one_of(
    st.sampled_from(VALUES),
    digitish,
    st.integers(-5, 2**70).map(str),
    st.floats().map(repr),
    tricky_text,
    st.text(max_size=20),
)


@st.composite
def random_statuses(draw) -> DiagnosticStatus:
    status = DiagnosticStatus()
    status.name = draw(st.sampled_from([EPISODE_STATUS, METRICS_STATUS]) | any_text)
    status.values = [
        KeyValue(key=key, value=draw(kv_values))
        for key in draw(st.lists(st.sampled_from(KEYS) | tricky_text | st.text(max_size=8)))
    ]
    return status


@st.composite
def random_diagnostics(draw) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.status = draw(st.lists(random_statuses(), max_size=3))
    return msg


stat_names = st.text(max_size=12).filter(lambda k: k not in ("schema", "epoch", "policy"))
doubles = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def episode_lists(draw):
    names = draw(st.lists(st.text(max_size=8), max_size=3, unique=True))
    episodes = draw(
        st.lists(
            st.builds(
                EpisodeRecord,
                sim=header_ints,
                env=header_ints,
                policy=header_ints,
                ret=doubles,
                length=header_ints,
                cost=st.tuples(*[doubles] * len(names)),
            ),
            max_size=4,
        )
    )
    return episodes, names


INT_VALUE_KEYS = ("sim", "env", "policy", "length", "epoch")


@st.composite
def mutated_diagnostics(draw) -> DiagnosticArray:
    if draw(st.booleans()):
        episodes, names = draw(episode_lists())
        msg = codec.encode_episodes(episodes, names)
    else:
        stats = draw(st.dictionaries(stat_names, st.floats(), max_size=4))
        msg = codec.encode_metrics(stats, draw(header_ints), draw(header_ints))
    for _ in range(draw(st.integers(1, 3))):
        statuses = list(msg.status)
        if not statuses or draw(st.integers(0, 5)) == 0:
            statuses.insert(0, draw(random_statuses()))
        else:
            status = draw(st.sampled_from(statuses))
            values = list(status.values)
            op = draw(st.sampled_from(["int", "value", "key", "drop", "dup", "name", "status"]))
            j = draw(st.integers(0, max(len(values) - 1, 0)))
            ints = [i for i, kv in enumerate(values) if kv.key in INT_VALUE_KEYS]
            if op == "int" and ints:  # an integer value made of (not necessarily ASCII) digits
                j = draw(st.sampled_from(ints))
                values[j] = KeyValue(key=values[j].key, value=draw(digitish))
            elif op == "value" and values:
                values[j] = KeyValue(key=values[j].key, value=draw(kv_values))
            elif op == "key" and values:
                values[j] = KeyValue(key=draw(mutated(values[j].key)), value=values[j].value)
            elif op == "drop" and values:
                del values[j]
            elif op == "dup" and values:
                values.append(values[j])
            elif op == "name":
                status.name = draw(mutated(status.name))
            elif op == "status":
                statuses.append(status)
            status.values = values
        msg.status = statuses
    return msg


# ------------------------------------------------------------------ policy
DTYPES = ["F32", "F64", "F16", "BF16", "I64", "I32", "I16", "I8", "U8", "U16", "U32", "U64"]
DTYPES += ["BOOL", "C64", "F8_E4M3", "F8_E5M2", "F8_E8M0", "F4", "F6_E2M3", "E8M0", "f32", ""]
json_scalars = st.none() | st.booleans() | st.integers(-(2**65), 2**65) | st.text(max_size=6)
tensor_entries = st.one_of(
    st.fixed_dictionaries(
        {
            "dtype": st.sampled_from(DTYPES),
            "shape": st.lists(st.integers(0, 4) | st.integers(-2, 2**64), max_size=3),
            "data_offsets": st.lists(st.integers(0, 48) | st.integers(-2, 2**64), max_size=3),
        }
    ),
    json_scalars,
    st.lists(json_scalars, max_size=3),
)
metadata_entries = st.one_of(
    st.dictionaries(st.text(max_size=5), st.text(max_size=5) | json_scalars, max_size=3),
    json_scalars,
    st.lists(st.text(max_size=3), max_size=2),
)


@st.composite
def safetensors_payloads(draw) -> bytes:
    choice = draw(st.integers(0, 3))
    if choice == 0:
        return draw(st.binary(max_size=200))
    if choice == 1:  # a hand-made header: mostly valid JSON, rarely a valid safetensors file
        header = draw(st.dictionaries(st.text(max_size=6), tensor_entries, max_size=3))
        if draw(st.booleans()):
            header["__metadata__"] = draw(metadata_entries)
        raw = json.dumps(header, ensure_ascii=draw(st.booleans())).encode()
        raw += b" " * draw(st.integers(0, 8))
        length = len(raw) if draw(st.integers(0, 5)) else draw(st.integers(0, 2**64 - 1))
        return struct.pack("<Q", length) + raw + draw(st.binary(max_size=64))
    tensors = {
        name: draw(hnp.arrays(dtype, hnp.array_shapes(min_dims=0, max_dims=2, max_side=3)))
        for name, dtype in draw(
            st.dictionaries(
                st.text(min_size=1, max_size=6).filter(lambda s: s != "__metadata__"),
                st.sampled_from([np.float32, np.float64, np.int64, np.uint8, np.bool_]),
                max_size=3,
            )
        ).items()
    }
    meta = draw(st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=2))
    payload = bytearray(codec.encode_policy(tensors, 1, meta).data)
    if choice == 3:  # flip, cut or extend bytes of a valid file
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(0, len(payload)))
            op = draw(st.sampled_from(["flip", "cut", "extend"]))
            if op == "flip" and i < len(payload):
                payload[i] ^= draw(st.integers(1, 255))
            elif op == "cut":
                del payload[i:]
            else:
                payload[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(payload)


@st.composite
def policy_msgs(draw) -> UInt8MultiArray:
    payload = draw(safetensors_payloads())
    digest = hashlib.sha256(payload).hexdigest()
    version = draw(header_ints)
    label = f"acpo/2 kind=policy version={version} format=safetensors sha256={digest}"
    if draw(st.integers(0, 2)) == 0:
        label = draw(mutated(label, min_edits=1) | any_text)
    msg = UInt8MultiArray()
    size = len(payload) if draw(st.integers(0, 5)) else draw(uint32)
    stride = size if draw(st.integers(0, 5)) else draw(uint32)
    dims = [MultiArrayDimension(label=label, size=size, stride=stride)]
    if draw(st.integers(0, 9)) == 0:
        dims = draw(st.sampled_from([[], dims * 2]))
    msg.layout.dim = dims
    msg.data = payload
    return msg


# ------------------------------------------------------------------ the checks
def _finite_float32(*arrays) -> None:
    for a in arrays:
        assert a.dtype == np.float32 and np.isfinite(a).all()


def _valid_header(header: Header, kind: str) -> None:
    assert header.kind == kind
    assert all(type(v) is int and 0 <= v < LIMIT for v in header[1:])


def _check_array_decoder(kind: str, msg, shape: dict) -> None:
    """Decode ``msg`` as ``kind``; a return must honour the contract."""
    n, d, a, k = shape.get("n"), shape.get("d"), shape.get("a"), shape.get("k")
    try:
        if kind == "observation":
            header, obs = codec.decode_observation(msg, n, d)
            _finite_float32(obs)
            assert obs.ndim == 2 and (n is None or obs.shape[0] == n)
            assert d is None or obs.shape[1] == d
        elif kind == "action":
            header, action, logp = codec.decode_action(msg, n, a)
            _finite_float32(action, logp)
            assert action.ndim == 2 and logp.shape == action.shape[:1]
            assert a is None or action.shape[1] == a
        elif kind == "reward":
            header, reward = codec.decode_reward(msg, n)
            _finite_float32(reward)
            assert reward.ndim == 1 and (n is None or reward.shape == (n,))
        elif kind == "cost":
            header, cost = codec.decode_cost(msg, n, k)
            _finite_float32(cost)
            assert cost.ndim == 2 and (k is None or cost.shape[1] == k)
        else:
            chunk = codec.decode_transitions(msg, n, d, a, k)
            header = chunk.header
            _finite_float32(
                chunk.obs, chunk.next_obs, chunk.action, chunk.logp, chunk.reward, chunk.cost
            )
            t, nn = chunk.logp.shape
            assert t >= 1 and chunk.obs.shape[:2] == chunk.cost.shape[:2] == (t, nn)
            assert chunk.obs.shape == chunk.next_obs.shape
            assert chunk.terminated.dtype == chunk.truncated.dtype == np.bool_
            assert chunk.terminated.shape == chunk.truncated.shape == (t, nn)
    except MessageError:
        return
    _valid_header(header, kind)


def _check_diagnostic_decoders(msg, cost_names=None) -> None:
    try:
        for ep in codec.decode_episodes(msg, cost_names):
            assert all(type(v) is int and 0 <= v < LIMIT for v in (ep.sim, ep.env, ep.policy))
            assert 0 <= ep.length < LIMIT
            assert math.isfinite(ep.ret) and all(math.isfinite(c) for c in ep.cost)
    except MessageError:
        pass
    try:
        metrics = codec.decode_metrics(msg)
        assert 0 <= metrics.epoch < LIMIT and 0 <= metrics.policy < LIMIT
        assert all(type(v) is float for v in metrics.values.values())
    except MessageError:
        pass


def _check_policy_decoders(msg) -> None:
    try:
        version, digest = codec.decode_policy_header(msg)
        assert 0 <= version < LIMIT and len(digest) == 64
    except MessageError:
        pass
    try:
        policy = codec.decode_policy(msg)
    except MessageError:
        return
    assert policy.sha256 == hashlib.sha256(bytes(msg.data)).hexdigest()
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in policy.metadata.items())
    for tensor in policy.tensors.values():
        assert isinstance(tensor, np.ndarray)
        assert tensor.dtype.kind != "f" or np.isfinite(tensor).all()


shapes = st.fixed_dictionaries(
    {"n": expected_size, "d": expected_size, "a": expected_size, "k": expected_size}
)


@FUZZ
@given(msg=random_float_msgs(), kind=st.sampled_from(KINDS), shape=shapes)
def test_array_decoders_on_random_layouts(msg, kind, shape):
    _check_array_decoder(kind, msg, shape)


@FUZZ
@given(case=mutated_float_msgs(with_kind=True), other=st.sampled_from(KINDS), shape=shapes)
def test_array_decoders_on_mutated_messages(case, other, shape):
    kind, msg = case
    _check_array_decoder(kind, msg, shape)  # mostly reaches the deeper checks
    _check_array_decoder(other, msg, shape)


@FUZZ
@given(data=st.data())
def test_array_decoders_with_near_valid_headers(data):
    """A valid message whose label header has a few edits (values, tokens, characters)."""
    kind, msg, _, _, shape = data.draw(valid_float_msgs())
    msg.layout.dim[0].label = data.draw(mutated(msg.layout.dim[0].label, min_edits=1))
    _check_array_decoder(kind, msg, data.draw(st.sampled_from([{}, shape])))


@FUZZ
@given(data=st.data())
def test_array_decoders_with_near_valid_field_lists(data):
    """A valid action or transitions message whose field-list label is fuzzed."""
    kind, msg, _, _, shape = data.draw(
        valid_float_msgs(data.draw(st.sampled_from(["action", "transitions"])))
    )
    msg.layout.dim[-1].label = data.draw(field_lists())
    _check_array_decoder(kind, msg, data.draw(st.sampled_from([{}, shape])))


@FUZZ
@given(msg=random_diagnostics(), cost_names=st.none() | st.lists(st.text(max_size=4)))
def test_diagnostic_decoders_on_random_statuses(msg, cost_names):
    _check_diagnostic_decoders(msg, cost_names)


@FUZZ
@given(msg=mutated_diagnostics(), cost_names=st.none() | st.lists(st.text(max_size=4)))
def test_diagnostic_decoders_on_mutated_messages(msg, cost_names):
    _check_diagnostic_decoders(msg, cost_names)


@FUZZ
@given(msg=policy_msgs())
def test_policy_decoders_on_random_payloads(msg):
    _check_policy_decoders(msg)


any_message = st.one_of(
    random_float_msgs(),
    mutated_float_msgs(),
    random_diagnostics(),
    policy_msgs(),
    st.sampled_from([None, b"", "acpo/2", 0, [], {}, Float32MultiArray(), UInt8MultiArray()]),
    st.builds(DiagnosticStatus),
)


@FUZZ
@given(msg=any_message)
def test_every_decoder_on_any_message(msg):
    """Every decoder, including on messages of the wrong type."""
    for kind in KINDS:
        _check_array_decoder(kind, msg, {})
    _check_diagnostic_decoders(msg)
    _check_policy_decoders(msg)


# ------------------------------------------------------------------ valid inputs round-trip
@FUZZ
@given(case=valid_float_msgs(), with_shape=st.booleans())
def test_valid_arrays_round_trip(case, with_shape):
    kind, msg, arrays, header, shape = case
    n, d, a, k = (shape[key] if with_shape else None for key in "ndak")
    if kind == "observation":
        got_header, obs = codec.decode_observation(msg, n, d)
        got = {"obs": obs}
    elif kind == "action":
        got_header, action, logp = codec.decode_action(msg, n, a)
        got = {"action": action, "logp": logp}
    elif kind == "reward":
        got_header, reward = codec.decode_reward(msg, n)
        got = {"reward": reward}
    elif kind == "cost":
        got_header, cost = codec.decode_cost(msg, n, k)
        got = {"cost": cost}
    else:
        chunk = codec.decode_transitions(msg, n, d, a, k)
        got_header, got = chunk.header, chunk._asdict()
        del got["header"]
    if kind == "observation":  # the encoder adds the data's CRC-32
        header = header._replace(crc=codec.data_crc(arrays["obs"]))
    assert got_header == header
    assert set(got) == set(arrays)
    for name, want in arrays.items():
        assert got[name].dtype == want.dtype and got[name].shape == want.shape, name
        assert got[name].tobytes() == want.tobytes(), name  # bit-exact (-0.0, subnormals)


@FUZZ
@given(case=episode_lists(), check_names=st.booleans())
def test_valid_episodes_round_trip(case, check_names):
    episodes, names = case
    got = codec.decode_episodes(
        codec.encode_episodes(episodes, names), names if check_names else None
    )
    assert repr(got) == repr(episodes)


@FUZZ
@given(
    stats=st.dictionaries(stat_names, st.floats(), max_size=6),
    epoch=header_ints,
    policy=header_ints,
)
def test_valid_metrics_round_trip(stats, epoch, policy):
    got = codec.decode_metrics(codec.encode_metrics(stats, epoch, policy))
    assert (got.epoch, got.policy) == (epoch, policy)
    assert repr(got.values) == repr(stats)  # repr: exact, and nan == nan


@FUZZ
@given(
    tensors=st.dictionaries(
        st.text(min_size=1, max_size=8).filter(lambda s: s != "__metadata__"),
        hnp.arrays(
            st.sampled_from([np.float32, np.float64, np.float16, np.int32, np.uint8, np.bool_]),
            hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3),
            elements={"allow_nan": False, "allow_infinity": False},
        ),
        max_size=4,
    ),
    version=header_ints,
    metadata=st.dictionaries(st.text(max_size=8), st.text(max_size=8), max_size=3),
)
def test_valid_policies_round_trip(tensors, version, metadata):
    got = codec.decode_policy(codec.encode_policy(tensors, version, metadata))
    assert got.version == version and got.metadata == metadata
    assert set(got.tensors) == set(tensors)
    for name, want in tensors.items():
        assert got.tensors[name].dtype == want.dtype and got.tensors[name].shape == want.shape
        assert got.tensors[name].tobytes() == want.tobytes()
