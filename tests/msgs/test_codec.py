"""The message codecs of ``acpo_msgs_py.codec`` (architecture.md §3, ros2.md §1 row 7, §2.6).

Round trips of every kind (exact), golden CDR bytes built by hand, and every documented
rejection (a :class:`MessageError` whose text names the offending field).
"""

from __future__ import annotations

import array
import hashlib
import json
import pickle
import re
import struct

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, UInt8MultiArray

from acpo_msgs_py import codec
from acpo_msgs_py.codec import (
    EPISODE_STATUS,
    MAX_LABEL,
    METRICS_STATUS,
    EpisodeRecord,
    Header,
    MessageError,
)

BIG_INTS = (0, 1, 2**24 + 1, 2**31 + 7, 2**53 + 1, 2**62 + 3, 2**63 - 1)
SEEDS = range(6)


# ------------------------------------------------------------------ helpers
def _special_float32(rng: np.random.Generator, shape) -> np.ndarray:
    """Random float32 values mixed with the awkward finite ones (-0.0, subnormals, extremes)."""
    specials = np.array(
        [0.0, -0.0, 1e-45, -1e-45, 1.1754942e-38, 3.4028235e38, -3.4028235e38, 1 / 3],
        np.float32,
    )
    values = (rng.standard_normal(shape) * 10.0 ** rng.integers(-8, 9, shape)).astype(np.float32)
    mask = rng.random(shape) < 0.2
    values[mask] = rng.choice(specials, size=int(mask.sum()))
    return values


def _same_bits(got: np.ndarray, want: np.ndarray) -> None:
    """Exact float32 equality, bit for bit (so -0.0 and subnormals count)."""
    want = np.asarray(want, np.float32)
    assert got.dtype == np.float32
    assert got.shape == want.shape
    assert got.tobytes() == want.tobytes()


def _header_ints(rng: np.random.Generator) -> dict[str, int]:
    return {key: int(rng.choice(BIG_INTS)) for key in ("seq", "policy", "sim", "step")}


def _relabel(msg, index: int, label: str):
    msg.layout.dim[index].label = label
    return msg


def _obs_msg(**ints):
    ints = {"seq": 42, "policy": 3, "sim": 0, "step": 17, **ints}
    return codec.encode_observation(np.arange(6, dtype=np.float32).reshape(2, 3), **ints)


def _transitions(t=3, n=2, d=4, a=2, k=1, seed=0, **overrides):
    rng = np.random.default_rng(seed)
    arrays = {
        "obs": rng.standard_normal((t, n, d)).astype(np.float32),
        "next_obs": rng.standard_normal((t, n, d)).astype(np.float32),
        "action": rng.standard_normal((t, n, a)).astype(np.float32),
        "logp": rng.standard_normal((t, n)).astype(np.float32),
        "reward": rng.standard_normal((t, n)).astype(np.float32),
        "cost": rng.random((t, n, k)).astype(np.float32),
        "terminated": rng.random((t, n)) < 0.3,
        "truncated": rng.random((t, n)) < 0.3,
    }
    arrays.update(overrides)
    return arrays


def _transitions_msg(seq=5, policy=2, sim=1, step=0, **kwargs):
    return codec.encode_transitions(
        **_transitions(**kwargs), seq=seq, policy=policy, sim=sim, step=step
    )


def _raises(field: str):
    """``pytest.raises(MessageError)`` whose message must contain ``field`` literally."""
    return pytest.raises(MessageError, match=re.escape(field))


# ------------------------------------------------------------------ round trips
def test_message_error_is_a_value_error():
    assert issubclass(MessageError, ValueError)


@pytest.mark.parametrize("seed", SEEDS)
def test_observation_round_trip(seed):
    rng = np.random.default_rng(seed)
    n, d = int(rng.integers(0, 6)), int(rng.integers(1, 9))
    obs = _special_float32(rng, (n, d))
    ints = _header_ints(rng)
    msg = codec.encode_observation(obs, **ints)
    crc = codec.data_crc(obs)
    assert msg.layout.dim[0].label == (
        f"acpo/2 kind=observation seq={ints['seq']} policy={ints['policy']} "
        f"sim={ints['sim']} step={ints['step']}" + (f" crc={crc}" if crc else "")
    )
    for kwargs in ({}, {"num_envs": n, "obs_dim": d}):
        header, got = codec.decode_observation(msg, **kwargs)
        assert header == Header("observation", **ints, crc=crc)
        assert all(type(getattr(header, key)) is int for key in ints)
        _same_bits(got, obs)


def test_header_integers_survive_exactly_where_float32_would_round():
    for value in BIG_INTS:
        ints = {"seq": value, "policy": value, "sim": value, "step": value}
        header, _ = codec.decode_observation(_obs_msg(**ints))
        assert header._replace(crc=0) == Header("observation", **ints)
    assert float(np.float32(2**24 + 1)) != 2**24 + 1  # what a float32 payload would lose


@pytest.mark.parametrize("seed", SEEDS)
def test_action_round_trip(seed):
    rng = np.random.default_rng(seed)
    n, a = int(rng.integers(0, 6)), int(rng.integers(1, 7))
    action, logp = _special_float32(rng, (n, a)), _special_float32(rng, (n,))
    ints = _header_ints(rng)
    msg = codec.encode_action(action, logp, **ints)
    assert msg.layout.dim[2].label == f"action:{a},logp:1"
    for kwargs in ({}, {"num_envs": n, "act_dim": a}):
        header, got_action, got_logp = codec.decode_action(msg, **kwargs)
        assert header == Header("action", **ints)
        _same_bits(got_action, action)
        _same_bits(got_logp, logp)
        assert got_logp.shape == (n,)


@pytest.mark.parametrize("seed", SEEDS)
def test_reward_and_cost_round_trip(seed):
    rng = np.random.default_rng(seed)
    n, k = int(rng.integers(0, 6)), int(rng.integers(1, 4))
    reward, cost = _special_float32(rng, (n,)), _special_float32(rng, (n, k))
    ints = _header_ints(rng)
    header, got = codec.decode_reward(codec.encode_reward(reward, **ints), num_envs=n)
    assert header == Header("reward", **ints)
    _same_bits(got, reward)
    header, got = codec.decode_cost(codec.encode_cost(cost, **ints), num_envs=n, num_costs=k)
    assert header == Header("cost", **ints)
    _same_bits(got, cost)


@pytest.mark.parametrize("seed", SEEDS)
def test_transitions_round_trip(seed):
    rng = np.random.default_rng(seed)
    t, n, d, a, k = (int(x) for x in rng.integers(1, 6, 5))
    arrays = {
        "obs": _special_float32(rng, (t, n, d)),
        "next_obs": _special_float32(rng, (t, n, d)),
        "action": _special_float32(rng, (t, n, a)),
        "logp": _special_float32(rng, (t, n)),
        "reward": _special_float32(rng, (t, n)),
        "cost": _special_float32(rng, (t, n, k)),
        "terminated": rng.random((t, n)) < 0.5,
        "truncated": rng.random((t, n)) < 0.5,
    }
    ints = _header_ints(rng)
    msg = codec.encode_transitions(**arrays, **ints)
    assert [d_.label for d_ in msg.layout.dim[1:]] == [
        "step",
        "env",
        f"obs:{d},next_obs:{d},action:{a},logp:1,reward:1,cost:{k},terminated:1,truncated:1",
    ]
    for kwargs in ({}, {"num_envs": n, "obs_dim": d, "act_dim": a, "num_costs": k}):
        chunk = codec.decode_transitions(msg, **kwargs)
        assert chunk.header == Header("transitions", **ints)
        assert chunk.steps == t
        for name in ("obs", "next_obs", "action", "logp", "reward", "cost"):
            _same_bits(getattr(chunk, name), arrays[name])
        for name in ("terminated", "truncated"):
            flags = getattr(chunk, name)
            assert flags.dtype == np.bool_ and flags.shape == (t, n)
            np.testing.assert_array_equal(flags, arrays[name])
        assert chunk.logp.shape == chunk.reward.shape == (t, n)
        assert chunk.cost.shape == (t, n, k)


_AWKWARD_DOUBLES = (0.1 + 0.2, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308)


@pytest.mark.parametrize("seed", SEEDS)
def test_episodes_round_trip_exactly(seed):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(0, 4))
    names = [f"c{i}" for i in range(k)]
    if k:
        names[0] = "hazard/velocity"  # a '/' in the name survives the 'cost/' prefix
    episodes = []
    for _ in range(int(rng.integers(0, 5))):
        floats = [float(x) for x in rng.standard_normal(k + 1) * 10.0 ** rng.integers(-300, 300)]
        floats = [float(rng.choice(_AWKWARD_DOUBLES)) if rng.random() < 0.3 else x for x in floats]
        episodes.append(
            EpisodeRecord(
                sim=int(rng.choice(BIG_INTS)),
                env=int(rng.integers(0, 64)),
                policy=int(rng.choice(BIG_INTS)),
                ret=floats[0],
                length=int(rng.choice(BIG_INTS)),
                cost=tuple(floats[1:]),
            )
        )
    msg = codec.encode_episodes(episodes, names)
    assert all(s.name == EPISODE_STATUS for s in msg.status)
    for cost_names in (None, names):
        got = codec.decode_episodes(msg, cost_names)
        assert [repr(e) for e in got] == [repr(e) for e in episodes]
        assert all(type(e.sim) is int and type(e.ret) is float for e in got)


def test_metrics_round_trip_exactly_including_non_finite():
    stats = {
        "episode/return": 0.1 + 0.2,
        "loss/pi": -0.0,
        "kl": 5e-324,
        "lambda": float("inf"),
        "xi": float("-inf"),
        "sigma": float("nan"),
        "fps": 1.7976931348623157e308,
        "count": 2.0**60,
        "np32": np.float32(1 / 3),
    }
    msg = codec.encode_metrics(stats, epoch=2**63 - 1, policy=2**53 + 1, hardware_id="learner")
    got = codec.decode_metrics(msg)
    assert got.epoch == 2**63 - 1 and got.policy == 2**53 + 1
    assert list(got.values) == list(stats)
    assert [repr(v) for v in got.values.values()] == [repr(float(v)) for v in stats.values()]
    assert msg.status[0].name == METRICS_STATUS


@pytest.mark.parametrize("reserved", ["schema", "epoch", "policy"])
def test_metrics_encoder_refuses_reserved_statistic_names(reserved):
    """Such a statistic would make a message the decoder rejects (duplicate key)."""
    with pytest.raises(ValueError, match=reserved):
        codec.encode_metrics({reserved: 1.0}, epoch=1, policy=1)


def test_policy_round_trip():
    rng = np.random.default_rng(0)
    tensors = {
        "actor.w": rng.standard_normal((4, 3)).astype(np.float32),
        "actor.b": _special_float32(rng, (3,)),
        "log_std": np.array(-0.5, np.float32),  # a 0-d tensor keeps its shape
        "obs_norm.mean": rng.standard_normal(5),
        "obs_norm.count": np.array([2**62 + 1], np.int64),
        "mask": np.array([True, False, True]),
        "empty": np.zeros((0, 2), np.float16),
        "fortran": np.asfortranarray(rng.standard_normal((2, 3)).astype(np.float32)),
    }
    metadata = {"algorithm": "acpo", "obs_dim": "5", "ünïcode": "✓"}
    for version in BIG_INTS:
        msg = codec.encode_policy(tensors, version, metadata)
        payload = bytes(msg.data)
        assert codec.decode_policy_header(msg) == (version, hashlib.sha256(payload).hexdigest())
        got = codec.decode_policy(msg)
        assert got.version == version
        assert got.sha256 == hashlib.sha256(payload).hexdigest()
        assert got.metadata == metadata
        assert set(got.tensors) == set(tensors)
        for name, want in tensors.items():
            assert got.tensors[name].dtype == want.dtype, name
            assert got.tensors[name].shape == want.shape, name
            assert got.tensors[name].tobytes() == np.ascontiguousarray(want).tobytes(), name


def test_encoders_refuse_inconsistent_input():
    with pytest.raises(ValueError, match="axes"):
        codec.encode_observation(np.zeros(3, np.float32), seq=0, policy=0)
    episode = EpisodeRecord(sim=0, env=0, policy=0, ret=1.0, length=1, cost=(0.0,))
    with pytest.raises(ValueError, match="costs"):
        codec.encode_episodes([episode], ["a", "b"])


# ------------------------------------------------------------------ golden CDR bytes
class _Cdr:
    """CDR little-endian, XCDR1 (what rmw_fastrtps writes for these types).

    CDR leaves the value of alignment padding unspecified and Fast CDR does not clear it (it
    was seen holding ``00 5a 42``), so the positions of padding bytes are recorded and
    :func:`_assert_cdr` compares every other byte.
    """

    def __init__(self) -> None:
        self.body = bytearray()
        self.padding: list[int] = []  # offsets in the finished bytes (header included)

    def _align(self, n: int) -> None:  # relative to the payload start (after the 4-byte header)
        pad = -len(self.body) % n
        self.padding += range(4 + len(self.body), 4 + len(self.body) + pad)
        self.body += b"\x00" * pad

    def u32(self, value: int) -> None:
        self._align(4)
        self.body += struct.pack("<I", value)

    def string(self, text: str) -> None:
        raw = text.encode() + b"\x00"
        self.u32(len(raw))
        self.body += raw

    def f32_seq(self, values) -> None:
        self.u32(len(values))
        self._align(4)
        self.body += struct.pack(f"<{len(values)}f", *values)

    def u8_seq(self, values: bytes) -> None:
        self.u32(len(values))
        self.body += values

    def finish(self) -> bytes:
        return b"\x00\x01\x00\x00" + bytes(self.body)


def _hand_multiarray(dims, data, *, uint8=False, data_offset=0) -> tuple[bytes, list[int]]:
    """-> the bytes (padding zeroed) and the offsets of the padding bytes."""
    cdr = _Cdr()
    cdr.u32(len(dims))
    for label, size, stride in dims:
        cdr.string(label)
        cdr.u32(size)
        cdr.u32(stride)
    cdr.u32(data_offset)
    if uint8:
        cdr.u8_seq(data)
    else:
        cdr.f32_seq(data)
    return cdr.finish(), cdr.padding


def _assert_cdr(raw: bytes, want: tuple[bytes, list[int]]) -> None:
    """``raw`` equals the hand-built bytes everywhere but in the alignment padding."""
    expected, padding = want
    assert len(raw) == len(expected)
    masked = bytearray(raw)
    for i in padding:
        masked[i] = 0
    assert bytes(masked) == expected


GOLDEN = bytes.fromhex(
    "0001000001000000040000006f627300030000000300000000000000030000000000803f0000004000006040"
)


def test_hand_cdr_encoder_reproduces_the_ros2_md_golden_vector():
    assert _hand_multiarray([("obs", 3, 3)], [1.0, 2.0, 3.5]) == (GOLDEN, [])  # no padding
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="obs", size=3, stride=3)]
    msg.data = [1.0, 2.0, 3.5]
    assert serialize_message(msg) == GOLDEN
    assert len(GOLDEN) == 44


def test_observation_golden_bytes():
    obs = np.array([[1.0, -2.0, 0.5], [3.25, 0.0, -0.0]], np.float32)
    msg = codec.encode_observation(obs, seq=2**40 + 3, policy=7, sim=12, step=5)
    label = "acpo/2 kind=observation seq=1099511627779 policy=7 sim=12 step=5 crc=837329820"
    assert codec.data_crc(obs) == 837329820  # zlib.crc32 of the 24 float32 bytes
    assert (len(label) + 1) % 4 != 0  # the string is followed by alignment padding
    want = _hand_multiarray(
        [(label, 1, 6), ("env", 2, 6), ("obs", 3, 3)], [1.0, -2.0, 0.5, 3.25, 0.0, -0.0]
    )
    raw = serialize_message(msg)
    _assert_cdr(raw, want)
    assert want[1] == [91]  # a 78-character label + NUL is padded to 80 bytes
    header, got = codec.decode_observation(deserialize_message(raw, Float32MultiArray))
    assert header == Header("observation", 2**40 + 3, 7, 12, 5, crc=837329820)
    _same_bits(got, obs)


def test_policy_golden_bytes():
    w = np.array([1.0, -2.5], np.float32)
    msg = codec.encode_policy({"w": w}, version=3, metadata={"k": "v"})
    payload = bytes(msg.data)
    # the safetensors layout: u64 header length, JSON header padded to 8 bytes, raw tensor bytes
    (header_len,) = struct.unpack("<Q", payload[:8])
    assert header_len % 8 == 0 and payload[8 + header_len :] == w.tobytes()
    assert json.loads(payload[8 : 8 + header_len]) == {
        "__metadata__": {"k": "v"},
        "w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
    }
    digest = hashlib.sha256(payload).hexdigest()
    label = f"acpo/2 kind=policy version=3 format=safetensors sha256={digest}"
    want = _hand_multiarray([(label, len(payload), len(payload))], payload, uint8=True)
    raw = serialize_message(msg)
    _assert_cdr(raw, want)
    got = codec.decode_policy(deserialize_message(raw, UInt8MultiArray))
    assert got.version == 3 and got.sha256 == digest and got.metadata == {"k": "v"}
    np.testing.assert_array_equal(got.tensors["w"], w)


def test_serialized_round_trips_decode_to_the_same_arrays():
    arrays = _transitions(t=4, n=3, d=5, a=2, k=2, seed=3)
    msg = codec.encode_transitions(**arrays, seq=2**63 - 1, policy=9, sim=2, step=40)
    back = deserialize_message(serialize_message(msg), Float32MultiArray)
    chunk = codec.decode_transitions(back, num_envs=3, obs_dim=5, act_dim=2, num_costs=2)
    assert chunk.header == Header("transitions", 2**63 - 1, 9, 2, 40)
    for name, want in arrays.items():
        np.testing.assert_array_equal(getattr(chunk, name), want)

    action, logp = np.ones((3, 2), np.float32), np.array([-1.0, -2.0, -3.5], np.float32)
    back = deserialize_message(
        serialize_message(codec.encode_action(action, logp, 8, 9)), Float32MultiArray
    )
    _, got_action, got_logp = codec.decode_action(back, 3, 2)
    _same_bits(got_action, action)
    _same_bits(got_logp, logp)

    episode = EpisodeRecord(sim=1, env=2, policy=2**62, ret=0.1 + 0.2, length=1000, cost=(3.5,))
    back = deserialize_message(
        serialize_message(codec.encode_episodes([episode], ["hazard"])), DiagnosticArray
    )
    assert codec.decode_episodes(back, ["hazard"]) == [episode]

    stats = {"kl": 1e-300, "nan": float("nan")}
    back = deserialize_message(
        serialize_message(codec.encode_metrics(stats, 4, 5)), DiagnosticArray
    )
    got = codec.decode_metrics(back)
    assert (got.epoch, got.policy, repr(got.values)) == (4, 5, repr(stats))


# ------------------------------------------------------------------ rejections: the label header
HEADER_FIELD = "layout.dim[0].label"


@pytest.mark.parametrize(
    ("label", "text"),
    [
        ("acpo/1 kind=observation seq=42 policy=3 sim=0 step=17", "unsupported schema version"),
        ("acpo/20 kind=observation seq=42 policy=3 sim=0 step=17", "unsupported schema version"),
        ("ACPO/1 kind=observation seq=42 policy=3 sim=0 step=17", "not an ACPO header"),
        ("", "not an ACPO header"),
        ("kind=observation seq=42 policy=3 sim=0 step=17", "not an ACPO header"),
        ("acpo/2 kind=action seq=42 policy=3 sim=0 step=17", "message kind 'action'"),
        ("acpo/2 kind=observation seq=42 policy=3 sim=0", "missing ['step']"),
        ("acpo/2 seq=42 policy=3 sim=0 step=17", "missing ['kind']"),
        ("acpo/2 kind=observation seq=42 policy=3 sim=0 step=17 ts=9", "unknown ['ts']"),
        ("acpo/2 kind=observation seq=42 seq=42 policy=3 sim=0 step=17", "duplicate header key"),
        ("acpo/2 kind=observation seq=42 policy=3 sim=0 step", "malformed header entry"),
        ("acpo/2 kind=observation seq=42  policy=3 sim=0 step=17", "malformed header entry"),
        ("acpo/2 kind=observation seq=42 policy=3 sim=0 step=17 ", "malformed header entry"),
        ("acpo/2 kind=observation =42 policy=3 sim=0 step=17", "malformed header entry"),
        ("acpo/2 kind=observation seq=abc policy=3 sim=0 step=17", "header seq="),
        ("acpo/2 kind=observation seq= policy=3 sim=0 step=17", "header seq="),
        ("acpo/2 kind=observation seq=1.5 policy=3 sim=0 step=17", "header seq="),
        ("acpo/2 kind=observation seq=-1 policy=3 sim=0 step=17", "header seq="),
        ("acpo/2 kind=observation seq=+1 policy=3 sim=0 step=17", "header seq="),
        ("acpo/2 kind=observation seq=1e3 policy=3 sim=0 step=17", "header seq="),
        ("acpo/2 kind=observation seq=42 policy=0x3 sim=0 step=17", "header policy="),
        ("acpo/2 kind=observation seq=42 policy=3 sim=\u00b2 step=17", "header sim="),
        ("acpo/2 kind=observation seq=42 policy=3 sim=\u0663 step=17", "header sim="),
        ("acpo/2 kind=observation seq=42 policy=3 sim=0 step=\uff11", "header step="),
        (f"acpo/2 kind=observation seq={2**63} policy=3 sim=0 step=17", "header seq"),
        (f"acpo/2 kind=observation seq={10**19 + 1} policy=3 sim=0 step=17", "header seq"),
        (f"acpo/2 kind=observation seq={2**64} policy=3 sim=0 step=17", "header seq"),
        ("acpo/2 kind=observation seq=42 policy=3 sim=0 step=17 " + "x=1 " * 200, "longer"),
    ],
)
def test_header_rejections_name_the_field(label, text):
    with pytest.raises(MessageError) as err:
        codec.decode_observation(_relabel(_obs_msg(), 0, label))
    assert HEADER_FIELD in str(err.value)
    assert text in str(err.value)


def test_oversized_label_on_every_axis_and_on_the_policy():
    label = "acpo/2 kind=observation seq=1 policy=1 sim=0 step=0 "
    label += "a" * (MAX_LABEL + 1 - len(label))
    with _raises(f"label longer than {MAX_LABEL}"):
        codec.decode_observation(_relabel(_obs_msg(), 0, label))
    with _raises("layout.dim[1].label"):
        codec.decode_observation(_relabel(_obs_msg(), 1, "e" * 10_000))
    with _raises("layout.dim[2].label"):
        codec.decode_action(
            _relabel(codec.encode_action(np.zeros((1, 2)), [0], 1, 1), 2, "x" * 5000)
        )
    policy = codec.encode_policy({"w": np.zeros(2, np.float32)}, 1, {})
    with _raises(f"label longer than {MAX_LABEL}"):
        codec.decode_policy(
            _relabel(policy, 0, policy.layout.dim[0].label + " " + "z" * MAX_LABEL)
        )


def test_wrong_kind_for_each_array_decoder():
    obs = _obs_msg()
    action = codec.encode_action(np.zeros((2, 2)), np.zeros(2), seq=1, policy=1)
    with _raises("message kind 'observation', expected 'action'"):
        codec.decode_action(obs)
    with _raises("message kind 'action', expected 'observation'"):
        codec.decode_observation(action)
    with _raises("message kind 'observation', expected 'cost'"):
        codec.decode_cost(obs)
    reward = codec.encode_reward(np.zeros(2), 1, 1)
    reward.layout.dim += [MultiArrayDimension(label="x", size=1, stride=1)] * 2
    with _raises("message kind 'reward', expected 'transitions'"):
        codec.decode_transitions(reward)
    reward = codec.encode_reward(np.zeros(2), 1, 1)
    reward.layout.dim[0].label = "acpo/2 kind=cost seq=1 policy=1 sim=0 step=0"
    with _raises("message kind 'cost', expected 'reward'"):
        codec.decode_reward(reward)


# ------------------------------------------------------------------ rejections: the layout
def test_wrong_dim_count():
    msg = _obs_msg()
    msg.layout.dim = msg.layout.dim[:2]
    with _raises("layout.dim has 2 entries, expected 3"):
        codec.decode_observation(msg)
    with _raises("layout.dim has 0 entries, expected 3"):
        codec.decode_observation(Float32MultiArray())
    with _raises("layout.dim has 3 entries, expected 2"):
        codec.decode_reward(_obs_msg())
    with _raises("layout.dim has 3 entries, expected 4"):
        codec.decode_transitions(_obs_msg())


@pytest.mark.parametrize(
    ("make", "decode", "index", "bad"),
    [
        (_obs_msg, codec.decode_observation, 1, "envs"),
        (_obs_msg, codec.decode_observation, 2, "OBS"),
        (_obs_msg, codec.decode_observation, 2, "obs "),
        (lambda: codec.encode_reward(np.zeros(2), 1, 1), codec.decode_reward, 1, "step"),
        (lambda: codec.encode_cost(np.zeros((2, 1)), 1, 1), codec.decode_cost, 2, "costs"),
        (lambda: codec.encode_action(np.zeros((2, 1)), [0, 0], 1, 1), codec.decode_action, 1, ""),
        (_transitions_msg, codec.decode_transitions, 1, "env"),
        (_transitions_msg, codec.decode_transitions, 2, "step"),
    ],
)
def test_wrong_axis_label(make, decode, index, bad):
    with _raises(f"layout.dim[{index}].label is {bad!r}"):
        decode(_relabel(make(), index, bad))


@pytest.mark.parametrize(
    ("make", "decode", "kwargs", "field"),
    [
        (_obs_msg, codec.decode_observation, {"num_envs": 3}, "layout.dim[1] (env) has size 2"),
        (_obs_msg, codec.decode_observation, {"obs_dim": 4}, "layout.dim[2] (obs) has size 3"),
        (
            lambda: codec.encode_action(np.zeros((2, 3)), np.zeros(2), 1, 1),
            codec.decode_action,
            {"act_dim": 2},
            "layout.dim[2] (action:3,logp:1) has size 4, expected 3",
        ),
        (
            lambda: codec.encode_action(np.zeros((2, 3)), np.zeros(2), 1, 1),
            codec.decode_action,
            {"num_envs": 1},
            "layout.dim[1] (env) has size 2",
        ),
        (
            lambda: codec.encode_reward(np.zeros(2), 1, 1),
            codec.decode_reward,
            {"num_envs": 0},
            "layout.dim[1] (env) has size 2, expected 0",
        ),
        (
            lambda: codec.encode_cost(np.zeros((2, 1)), 1, 1),
            codec.decode_cost,
            {"num_costs": 2},
            "layout.dim[2] (cost) has size 1, expected 2",
        ),
        (_transitions_msg, codec.decode_transitions, {"num_envs": 3}, "layout.dim[2] (env)"),
        (_transitions_msg, codec.decode_transitions, {"obs_dim": 3}, "field 'obs' has width 4"),
        (_transitions_msg, codec.decode_transitions, {"act_dim": 1}, "field 'action' has width"),
        (_transitions_msg, codec.decode_transitions, {"num_costs": 2}, "field 'cost' has width"),
    ],
)
def test_sizes_other_than_the_expected_shape(make, decode, kwargs, field):
    with _raises(field):
        decode(make(), **kwargs)


def test_size_change_without_data_change_is_caught():
    msg = _obs_msg()
    msg.layout.dim[1].size = 3
    with _raises("layout.dim[0] must have size 1 and stride 9"):
        codec.decode_observation(msg)
    msg.layout.dim[0].stride = 9
    with _raises("layout.dim[1].stride 6 is not C-order"):
        codec.decode_observation(msg)
    msg.layout.dim[1].stride = 9
    with _raises("data has 6 values, layout says 9"):
        codec.decode_observation(msg)


def test_header_dim_must_be_size_1_with_the_total_stride():
    msg = _obs_msg()
    msg.layout.dim[0].size = 2
    with _raises("layout.dim[0] must have size 1"):
        codec.decode_observation(msg)
    msg = _obs_msg()
    msg.layout.dim[0].stride = 5
    with _raises("layout.dim[0] must have size 1 and stride 6"):
        codec.decode_observation(msg)


@pytest.mark.parametrize(
    ("strides", "index"),
    [
        ((6, 1, 2), 1),  # Fortran order: dim[1].stride is 1, not 6 (dim[0] keeps 6)
        ((6, 6, 1), 2),
        ((6, 6, 0), 2),
        ((6, 7, 3), 1),
    ],
)
def test_non_c_order_strides(strides, index):
    msg = _obs_msg()
    for d, stride in zip(msg.layout.dim, strides, strict=True):
        d.stride = stride
    with _raises(f"layout.dim[{index}].stride"):
        codec.decode_observation(msg)


@pytest.mark.parametrize("values", [[], [1.0] * 5, [1.0] * 7, [1.0] * 12])
def test_data_length_mismatch(values):
    msg = _obs_msg()
    msg.data = values
    with _raises(f"data has {len(values)} values, layout says 6"):
        codec.decode_observation(msg)


def test_non_zero_data_offset():
    for make, decode in [
        (_obs_msg, codec.decode_observation),
        (_transitions_msg, codec.decode_transitions),
    ]:
        msg = make()
        msg.layout.data_offset = 1
        with _raises("layout.data_offset is 1, expected 0"):
            decode(msg)


# ------------------------------------------------------------------ rejections: the values
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_in_every_array_field(bad):
    obs = np.zeros((2, 3), np.float32)
    obs[1, 2] = bad
    with _raises("field 'obs' has non-finite"):
        codec.decode_observation(codec.encode_observation(obs, 1, 1))
    action, logp = np.zeros((2, 2)), np.zeros(2)
    with _raises("field 'action' has non-finite"):
        codec.decode_action(
            codec.encode_action(np.where([[0, 1], [0, 0]], bad, action), logp, 1, 1)
        )
    with _raises("field 'logp' has non-finite"):
        codec.decode_action(codec.encode_action(action, [0.0, bad], 1, 1))
    with _raises("field 'reward' has non-finite"):
        codec.decode_reward(codec.encode_reward([bad, 0.0], 1, 1))
    with _raises("field 'cost' has non-finite"):
        codec.decode_cost(codec.encode_cost([[0.0], [bad]], 1, 1))


@pytest.mark.parametrize("name", ["obs", "next_obs", "action", "logp", "reward", "cost"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_in_each_transition_field_names_it(name, bad):
    arrays = _transitions()
    value = arrays[name].copy()
    value[(2, 1, *([0] * (value.ndim - 2)))] = bad
    msg = codec.encode_transitions(**{**arrays, name: value}, seq=1, policy=1)
    with _raises(f"field {name!r} has non-finite"):
        codec.decode_transitions(msg)


def test_non_finite_float32_overflow_from_float64_input_is_caught():
    """A float64 value beyond float32's range becomes inf in the payload."""
    with _raises("field 'obs' has non-finite"):
        codec.decode_observation(codec.encode_observation([[1e39]], 1, 1))


@pytest.mark.parametrize("name", ["terminated", "truncated"])
@pytest.mark.parametrize("bad", [0.5, 2.0, -1.0, np.nan, np.inf, 1e-45])
def test_flags_must_be_0_or_1(name, bad):
    value = np.zeros((3, 2), np.float32)
    value[1, 0] = bad
    msg = codec.encode_transitions(**{**_transitions(), name: value}, seq=1, policy=1)
    with _raises(f"field {name!r} must be 0 or 1"):
        codec.decode_transitions(msg)


def test_flags_accept_negative_zero():
    value = np.full((3, 2), -0.0, np.float32)
    chunk = codec.decode_transitions(_transitions_msg(terminated=value))
    assert not chunk.terminated.any()


def test_empty_transition_chunk():
    msg = _transitions_msg(t=1)
    dims = msg.layout.dim
    dims[1].size = dims[0].stride = dims[1].stride = 0
    msg.data = []
    with _raises("at least one step"):
        codec.decode_transitions(msg)


# ------------------------------------------------------------------ rejections: field lists
_TRANSITION_LABEL = (
    "obs:4,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:1,truncated:1"  # width 15
)


@pytest.mark.parametrize(
    ("label", "text"),
    [
        ("action:2,logp:1", "fields are ['action', 'logp']"),
        (
            "obs:4,next_obs:4,action:2,logp:1,reward:1,cost:1,truncated:1,terminated:1",
            "fields are",
        ),
        ("obs:4,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:1", "fields are"),
        (_TRANSITION_LABEL + ",extra:0", "fields are"),
        ("obs:4,next_obs:4,action:2,logp:1,rew:1,cost:1,terminated:1,truncated:1", "fields are"),
        ("obs:4,next_obs:4,action:2,logp:2,reward:1,cost:0,terminated:1,truncated:1", "'logp'"),
        ("obs:4,next_obs:4,action:2,logp:1,reward:0,cost:2,terminated:1,truncated:1", "'reward'"),
        ("obs:4,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:2,truncated:0", "'termin"),
        ("obs:3,next_obs:5,action:2,logp:1,reward:1,cost:1,terminated:1,truncated:1", "differ"),
        ("obs:4,next_obs:4,action:3,logp:1,reward:1,cost:1,terminated:1,truncated:1", "add up"),
        (
            "obs:4,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:1,truncated:1,",
            "field list",
        ),
        ("obs4,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:1,truncated:1", "field list"),
        (
            "obs:4,next_obs:4,action:x,logp:1,reward:1,cost:1,terminated:1,truncated:1",
            "field list",
        ),
        ("obs:4,next_obs:4,action:-2,logp:1,reward:1,cost:1,terminated:1,truncated:1", "list"),
        ("obs:\u00b2,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:1,truncated:1", "list"),
        ("obs:4,next_obs:4,action:2,logp:1,reward:1,:1,terminated:1,truncated:1", "field list"),
        (
            "obs:4,next_obs:4,action:2,logp:1,reward:1,cost:1,terminated:1,truncated:9999999999",
            "list",
        ),
        ("", "field list"),
    ],
)
def test_transition_field_list_errors(label, text):
    msg = _transitions_msg()
    assert msg.layout.dim[3].label == _TRANSITION_LABEL
    with pytest.raises(MessageError) as err:
        codec.decode_transitions(_relabel(msg, 3, label))
    assert "transitions" in str(err.value) and text in str(err.value)


@pytest.mark.parametrize(
    ("label", "text"),
    [
        ("logp:1,action:2", "layout.dim[2] fields are ['logp', 'action']"),
        ("action:2", "layout.dim[2] fields are ['action']"),
        ("action:3,logp:0", "field 'logp' has width 0, expected 1"),
        ("action:1,logp:1", "field widths do not add up to layout.dim[2].size"),
        ("action:2;logp:1", "layout.dim[2].label 'action:2;logp:1' is not a field list"),
        ("action:2,logp:1:1", "is not a field list"),
    ],
)
def test_action_field_list_errors(label, text):
    msg = codec.encode_action(np.zeros((2, 2)), np.zeros(2), 1, 1)
    with _raises(text):
        codec.decode_action(_relabel(msg, 2, label))


def test_action_width_checked_against_act_dim():
    msg = codec.encode_action(np.zeros((2, 2)), np.zeros(2), 1, 1)
    _relabel(msg, 2, "action:1,logp:2")
    with _raises("field 'action' has width 1, expected 2"):
        codec.decode_action(msg, act_dim=2)


# ------------------------------------------------------------------ rejections: the policy
def _safetensors(header: str, data: bytes = b"") -> bytes:
    raw = header.encode()
    return struct.pack("<Q", len(raw)) + raw + data


def _policy_msg(version=3, payload=None, label=None):
    msg = codec.encode_policy({"w": np.arange(4, dtype=np.float32)}, version, {"k": "v"})
    if payload is not None:
        msg.data = payload
        n = len(payload)
        msg.layout.dim[0].size = msg.layout.dim[0].stride = n
        digest = hashlib.sha256(payload).hexdigest()
        msg.layout.dim[
            0
        ].label = f"acpo/2 kind=policy version={version} format=safetensors sha256={digest}"
    if label is not None:
        msg.layout.dim[0].label = label
    return msg


def test_policy_sha256_mismatch():
    msg = _policy_msg()
    data = bytearray(msg.data)
    data[-1] ^= 0x01
    msg.data = bytes(data)
    assert codec.decode_policy_header(msg)[0] == 3  # the header alone does not read the payload
    with _raises("payload sha256 does not match the header"):
        codec.decode_policy(msg)


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x00" * 8,
        b"not a safetensors file at all",
        pickle.dumps({"w": [1.0, 2.0]}),
        (2**64 - 1).to_bytes(8, "little") + b"{}",
        (7).to_bytes(8, "little") + b"[1,2,3]",
        _safetensors('{"w":{"dtype":"F32","shape":[9],"data_offsets":[0,36]}}', b"\0" * 8),
        _safetensors('{"w":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}', b"\0" * 8),
        _safetensors('{"w":{"dtype":"BF16","shape":[1],"data_offsets":[0,2]}}', b"AA"),
        _safetensors('{"w":{"dtype":"F8_E4M3","shape":[1],"data_offsets":[0,1]}}', b"A"),
        _safetensors('{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}, "__metadata__":[]}'),
        _safetensors('{"__metadata__":{"a":1}}'),
        _safetensors('{"__metadata__":{"a":"\\ud800"}}'),
        _safetensors(
            '{"w":{"dtype":"F32","shape":[0,18446744073709551615],"data_offsets":[0,0]}}'
        ),
    ],
)
def test_policy_payload_that_is_not_safetensors(payload):
    with _raises("payload is not a valid safetensors file"):
        codec.decode_policy(_policy_msg(payload=payload))


def test_policy_non_finite_tensor():
    msg = codec.encode_policy({"w": np.array([0.0, np.nan], np.float32)}, 1, {})
    with _raises("tensor 'w' has non-finite"):
        codec.decode_policy(msg)


_DIGEST = "0" * 64


@pytest.mark.parametrize(
    ("label", "text"),
    [
        (
            f"acpo/2 kind=policy version=3 format=pickle sha256={_DIGEST}",
            "payload format 'pickle'",
        ),
        (f"acpo/2 kind=policy version=3 format=SafeTensors sha256={_DIGEST}", "payload format"),
        (f"acpo/2 kind=policy version=3 format= sha256={_DIGEST}", "payload format ''"),
        (f"acpo/1 kind=policy version=3 format=safetensors sha256={_DIGEST}", "schema version"),
        (f"acpo/2 kind=observation version=3 format=safetensors sha256={_DIGEST}", "kind"),
        (f"acpo/2 kind=policy version=3 sha256={_DIGEST}", "header keys"),
        (f"acpo/2 kind=policy version=3 format=safetensors sha256={_DIGEST} seq=1", "header keys"),
        (f"acpo/2 kind=policy version=3 version=3 format=safetensors sha256={_DIGEST}", "duplic"),
        (f"acpo/2 kind=policy version=-3 format=safetensors sha256={_DIGEST}", "version="),
        (f"acpo/2 kind=policy version=v3 format=safetensors sha256={_DIGEST}", "version="),
        (f"acpo/2 kind=policy version={2**63} format=safetensors sha256={_DIGEST}", "version"),
        (f"acpo/2 kind=policy version=\u00b3 format=safetensors sha256={_DIGEST}", "version="),
        ("acpo/2 kind=policy version=3 format=safetensors sha256=" + "A" * 64, "sha256"),
        ("acpo/2 kind=policy version=3 format=safetensors sha256=" + "0" * 63, "sha256"),
        ("acpo/2 kind=policy version=3 format=safetensors sha256=" + "g" * 64, "sha256"),
    ],
)
def test_policy_header_rejections(label, text):
    msg = _policy_msg(label=label)
    with pytest.raises(MessageError) as err:
        codec.decode_policy_header(msg)
    assert "policy" in str(err.value) and text in str(err.value)
    with _raises(text):
        codec.decode_policy(msg)


def test_policy_layout_rejections():
    msg = _policy_msg()
    msg.layout.dim[0].size += 1
    with _raises("layout.dim[0] size/stride do not match the payload length"):
        codec.decode_policy(msg)
    msg = _policy_msg()
    msg.layout.dim[0].stride = 0
    with _raises("size/stride"):
        codec.decode_policy(msg)
    msg = _policy_msg()
    msg.layout.dim.append(MultiArrayDimension(label="x", size=1, stride=1))
    with _raises("layout.dim has 2 entries, expected 1"):
        codec.decode_policy(msg)
    with _raises("layout.dim has 0 entries, expected 1"):
        codec.decode_policy(UInt8MultiArray())


def test_policy_size_limit(monkeypatch):
    msg = _policy_msg()
    monkeypatch.setattr(codec, "MAX_POLICY_BYTES", len(msg.data) - 1)
    with _raises("payload larger than"):
        codec.decode_policy(msg)


# ------------------------------------------------------------------ rejections: diagnostics
def _episode_status(**overrides):
    values = {
        "schema": "acpo/2",
        "sim": "1",
        "env": "2",
        "policy": "3",
        "return": "1.5",
        "length": "10",
        "cost/hazard": "0.25",
    }
    values.update(overrides)
    status = DiagnosticStatus(name=EPISODE_STATUS)
    status.values = [KeyValue(key=k, value=v) for k, v in values.items() if v is not None]
    return status


def _episodes(*statuses):
    msg = DiagnosticArray()
    msg.status = list(statuses)
    return msg


def test_episodes_accept_the_hand_built_status():
    (ep,) = codec.decode_episodes(_episodes(_episode_status()), ["hazard"])
    assert ep == EpisodeRecord(sim=1, env=2, policy=3, ret=1.5, length=10, cost=(0.25,))


@pytest.mark.parametrize(
    ("overrides", "text"),
    [
        ({"schema": "acpo/1"}, "value 'schema' is 'acpo/1'"),
        ({"schema": None}, "value 'schema' is '<missing>'"),
        ({"sim": None}, "missing value 'sim'"),
        ({"length": None}, "missing value 'length'"),
        ({"return": None}, "missing value 'return'"),
        ({"env": "-1"}, "value 'env' is not a non-negative integer"),
        ({"policy": "1.0"}, "value 'policy' is not a non-negative integer"),
        ({"length": "\u00b2"}, "value 'length' is not a non-negative integer"),
        ({"length": "\u0661\u0662"}, "value 'length' is not a non-negative integer"),
        ({"sim": ""}, "value 'sim' is not a non-negative integer"),
        ({"sim": str(2**63)}, "value 'sim'"),
        ({"sim": "9" * 400}, "value 'sim' is not a non-negative integer"),
        ({"return": "abc"}, "value 'return' is not a number"),
        ({"return": "nan"}, "value 'return' is not finite"),
        ({"return": "-inf"}, "value 'return' is not finite"),
        ({"return": "1e999"}, "value 'return' is not finite"),
        ({"cost/hazard": "nan"}, "value 'cost/hazard' is not finite"),
        ({"cost/hazard": ""}, "value 'cost/hazard' is not a number"),
        ({"seq": "1"}, "unknown keys ['seq']"),
    ],
)
def test_episode_rejections(overrides, text):
    with pytest.raises(MessageError) as err:
        codec.decode_episodes(_episodes(_episode_status(), _episode_status(**overrides)))
    assert "episodes: status[1]" in str(err.value) and text in str(err.value)


def test_episode_structure_rejections():
    status = _episode_status()
    status.name = "acpo/episodes"
    with _raises("status[0].name is 'acpo/episodes'"):
        codec.decode_episodes(_episodes(status))
    status = _episode_status()
    status.values = [*status.values, KeyValue(key="sim", value="1")]
    with _raises("duplicate key 'sim'"):
        codec.decode_episodes(_episodes(status))
    with _raises("status[0] costs ['hazard'], expected ['hazard', 'velocity']"):
        codec.decode_episodes(_episodes(_episode_status()), ["hazard", "velocity"])
    with _raises("costs ['hazard'], expected []"):
        codec.decode_episodes(_episodes(_episode_status()), [])
    assert codec.decode_episodes(DiagnosticArray(), ["hazard"]) == []


def _metrics(values: dict[str, str], name=METRICS_STATUS):
    status = DiagnosticStatus(name=name)
    status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    return _episodes(status)


_METRICS = {"schema": "acpo/2", "epoch": "4", "policy": "5", "loss": "0.5"}


@pytest.mark.parametrize(
    ("values", "text"),
    [
        ({**_METRICS, "schema": "acpo/0"}, "value 'schema' is 'acpo/0'"),
        ({k: v for k, v in _METRICS.items() if k != "epoch"}, "missing value 'epoch'"),
        ({k: v for k, v in _METRICS.items() if k != "policy"}, "missing value 'policy'"),
        ({**_METRICS, "epoch": "four"}, "value 'epoch' is not a non-negative integer"),
        ({**_METRICS, "policy": "\u00b9"}, "value 'policy' is not a non-negative integer"),
        ({**_METRICS, "loss": "0,5"}, "value 'loss' is not a number"),
    ],
)
def test_metrics_rejections(values, text):
    with pytest.raises(MessageError) as err:
        codec.decode_metrics(_metrics(values))
    assert str(err.value).startswith("metrics: ") and text in str(err.value)


def test_metrics_structure_rejections():
    assert codec.decode_metrics(_metrics(_METRICS)).values == {"loss": 0.5}
    with _raises(f"exactly one status named {METRICS_STATUS!r}"):
        codec.decode_metrics(DiagnosticArray())
    with _raises("exactly one status"):
        codec.decode_metrics(_metrics(_METRICS, name=EPISODE_STATUS))
    two = _metrics(_METRICS)
    two.status = [two.status[0], two.status[0]]
    with _raises("exactly one status"):
        codec.decode_metrics(two)
    dup = _metrics(_METRICS)
    dup.status[0].values = [*dup.status[0].values, KeyValue(key="loss", value="1")]
    with _raises("duplicate key 'loss'"):
        codec.decode_metrics(dup)


# ------------------------------------------------------------------ rejections: message types
@pytest.mark.parametrize(
    ("decode", "wrong", "text"),
    [
        (codec.decode_observation, UInt8MultiArray(), "expected std_msgs/Float32MultiArray"),
        (codec.decode_action, DiagnosticArray(), "expected std_msgs/Float32MultiArray"),
        (codec.decode_reward, None, "expected std_msgs/Float32MultiArray"),
        (codec.decode_cost, [1.0, 2.0], "expected std_msgs/Float32MultiArray"),
        (codec.decode_transitions, UInt8MultiArray(), "expected std_msgs/Float32MultiArray"),
        (codec.decode_episodes, Float32MultiArray(), "expected diagnostic_msgs/DiagnosticArray"),
        (codec.decode_metrics, UInt8MultiArray(), "expected diagnostic_msgs/DiagnosticArray"),
        (codec.decode_policy, Float32MultiArray(), "expected std_msgs/UInt8MultiArray"),
        (codec.decode_policy_header, b"bytes", "expected std_msgs/UInt8MultiArray"),
        (codec.decode_policy, DiagnosticStatus(), "expected std_msgs/UInt8MultiArray"),
    ],
)
def test_wrong_message_type(decode, wrong, text):
    with _raises(text):
        decode(wrong)


def test_decoded_arrays_are_plain_float32_arrays():
    """The payload travels as one float32 buffer (``array('f')``), not a list per element."""
    msg = _obs_msg()
    assert isinstance(msg.data, array.array) and msg.data.typecode == "f"
    _, obs = codec.decode_observation(msg)
    assert type(obs) is np.ndarray and obs.dtype == np.float32 and obs.flags.c_contiguous
    back = deserialize_message(serialize_message(msg), Float32MultiArray)
    assert isinstance(back.data, array.array) and back.data.typecode == "f"


# ------------------------------------------------------------------ image (sim/image)
def test_image_round_trip_keeps_every_pixel():
    frame = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    msg = codec.encode_image(frame, frame_id="sim0/env0")
    assert (msg.height, msg.width, msg.step, msg.encoding) == (5, 7, 21, "rgb8")
    assert msg.header.frame_id == "sim0/env0" and msg.is_bigendian == 0
    np.testing.assert_array_equal(codec.decode_image(msg), frame)


def test_image_decoder_drops_row_padding():
    frame = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = codec.encode_image(frame)
    padded = np.zeros((2, 12), np.uint8)  # step 12 > 3 * width: 3 padding bytes per row
    padded[:, :9] = frame.reshape(2, 9)
    msg.step, msg.data = 12, padded.tobytes()
    np.testing.assert_array_equal(codec.decode_image(msg), frame)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"encoding": "bgr8"}, "encoding"),
        ({"step": 2}, "step"),
        ({"height": 3}, "data bytes"),
        ({"width": 100_000, "height": 100_000, "step": 300_000}, "size"),
    ],
)
def test_malformed_images_are_refused(change, match):
    msg = codec.encode_image(np.zeros((2, 3, 3), np.uint8))
    for field, value in change.items():
        setattr(msg, field, value)
    with pytest.raises(codec.MessageError, match=match):
        codec.decode_image(msg)


@pytest.mark.parametrize("frame", [np.zeros((2, 3), np.uint8), np.zeros((2, 3, 3), np.float32)])
def test_only_rgb8_frames_are_encoded(frame):
    with pytest.raises(codec.MessageError, match="uint8"):
        codec.encode_image(frame)


# ------------------------------------------------------------------ messages encoded here
IDS = {"learner": 2**62 + 5, "sha": 2**59 + 1, "attempt": 77, "node": 91}


def _lockstep_messages(obs: np.ndarray) -> dict[str, tuple[bytes, object]]:
    """Each small kind's raw message, with the decoder that reads it."""
    action, logp = np.full((2, 2), 0.25, np.float32), np.array([-1.0, -2.5], np.float32)
    return {
        "observation": (
            codec.encode_observation(obs, 41, 3, 1, 7, raw=True, **IDS),
            lambda m: codec.decode_observation(m, 2, 3),
        ),
        "action": (
            codec.encode_action(action, logp, 41, 3, 1, 7, raw=True, crc=123, **IDS),
            lambda m: codec.decode_action(m, 2, 2),
        ),
        "resync": (codec.encode_resync(41, 3, 1, 7, raw=True, **IDS), codec.decode_resync),
    }


def test_a_message_encoded_here_decodes_as_its_copy_does_without_a_parse(monkeypatch):
    obs = np.arange(6, dtype=np.float32).reshape(2, 3) / 7
    parses = []
    real = codec.cdr.unpack_float32_array
    monkeypatch.setattr(codec.cdr, "unpack_float32_array", lambda *a: parses.append(1) or real(*a))
    for kind, (buf, decode) in _lockstep_messages(obs).items():
        assert codec.header_kind(buf) == codec.header_kind(bytes(bytearray(buf))) == kind
        parses.clear()
        here = decode(buf)
        assert parses == []  # the encoder's own bytes object: not parsed again
        there = decode(bytes(bytearray(buf)))  # another object with the same bytes
        assert parses == [1]
        here, there = ((x,) if isinstance(x, Header) else x for x in (here, there))
        assert here[0] == there[0]  # the header
        for a, b in zip(here[1:], there[1:], strict=True):
            _same_bits(a, b)
            assert a.shape == b.shape and not a.flags.writeable and not b.flags.writeable
    obs[:] = 0  # the caller's buffer, written again: the message stays what was sent
    buf, decode = _lockstep_messages(np.ones((2, 3), np.float32) / 3)["observation"]
    buf2 = codec.encode_observation(obs, 42, 3, 1, 8, raw=True, **IDS)
    obs[:] = 5
    _same_bits(codec.decode_observation(buf2, 2, 3)[1], np.zeros((2, 3), np.float32))
    _same_bits(decode(buf)[1], codec.decode_observation(bytes(bytearray(buf)), 2, 3)[1])


def _error(decode, msg) -> str:
    with pytest.raises(MessageError) as err:
        decode(msg)
    return str(err.value)


@pytest.mark.parametrize(
    ("make", "decode"),
    [
        ("observation", lambda m: codec.decode_observation(m, 3, 3)),
        ("observation", lambda m: codec.decode_observation(m, 2, 4)),
        ("observation", codec.decode_reward),
        ("action", lambda m: codec.decode_action(m, 2, 3)),
        ("action", lambda m: codec.decode_observation(m)),
        ("resync", lambda m: codec.decode_action(m)),
    ],
)
def test_the_callers_expectations_are_checked_on_a_message_encoded_here(make, decode):
    buf, _ = _lockstep_messages(np.zeros((2, 3), np.float32))[make]
    assert _error(decode, buf) == _error(decode, bytes(bytearray(buf)))


def test_values_and_headers_the_parser_refuses_are_refused_when_encoded_here():
    obs = np.zeros((2, 3), np.float32)
    obs[0, 1] = np.nan
    buf = codec.encode_observation(obs, 1, 1, raw=True)
    assert "field 'obs' has non-finite" in _error(codec.decode_observation, buf)
    action = np.zeros((2, 2), np.float32)
    buf = codec.encode_action(action, [0.0, np.inf], 1, 1, raw=True)
    assert "field 'logp' has non-finite" in _error(codec.decode_action, buf)
    for seq in (-1, 2**63):  # a header integer outside [0, 2**63)
        buf = codec.encode_observation(np.zeros((2, 3), np.float32), seq, 1, raw=True)
        copy = bytes(bytearray(buf))
        assert _error(codec.decode_observation, buf) == _error(codec.decode_observation, copy)


def test_the_layout_and_field_memos_stay_bounded_and_per_shape():
    for width in range(1, 200):  # many shapes: each message still has its own layout
        buf = codec.encode_observation(np.full((2, width), 0.5, np.float32), width, 1, raw=True)
        header, obs = codec.decode_observation(bytes(bytearray(buf)), 2, width)
        assert header.seq == width and obs.shape == (2, width)
        assert len(codec._LAYOUTS) <= codec._MAX_LAYOUTS
    for width in range(1, 200):  # many field lists, each parsed as its own label says
        label = f"action:{width},logp:1"
        assert codec._parse_fields("action", label, 2) == (("action", width), ("logp", 1))
        assert len(codec._FIELD_LISTS) <= codec._MAX_LAYOUTS
    long = ",".join(f"f{i}:1" for i in range(200))  # longer than a header: parsed, not kept
    assert len(codec._parse_fields("x", long, 1)) == 200 and long not in codec._FIELD_LISTS
    with pytest.raises(MessageError, match="not a field list"):  # failures are never kept
        codec._parse_fields("action", "action:x", 2)
    assert "action:x" not in codec._FIELD_LISTS
