"""The recovery protocol's fields in the codec (docs/protocol.md): identities, CRC, resync,
policy announcements and node status on /diagnostics."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from acpo_msgs_py import codec
from acpo_msgs_py.codec import Header, MessageError, NodeStatus

IDS = {"learner": 2**62 + 5, "sha": 2**59 + 7, "attempt": 2**63 - 1, "node": 12345}


def test_identities_round_trip_on_every_array_kind_and_zero_ones_are_omitted():
    obs = np.arange(6, dtype=np.float32).reshape(2, 3)
    msg = codec.encode_observation(obs, 4, 1, 0, 2, **IDS)
    header, _ = codec.decode_observation(msg)
    assert header == Header("observation", 4, 1, 0, 2, **IDS, crc=codec.data_crc(obs))
    action = codec.encode_action(np.zeros((2, 1)), np.zeros(2), 4, 1, 0, 2, crc=99, **IDS)
    assert codec.decode_action(action)[0] == Header("action", 4, 1, 0, 2, **IDS, crc=99)
    z = np.zeros((1, 2))
    chunk = codec.encode_transitions(
        np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.zeros((1, 2, 1)), z, z,
        np.zeros((1, 2, 1)), z, z, seq=4, policy=1, step=2, **IDS,
    )  # fmt: skip
    assert codec.decode_transitions(chunk).header == Header("transitions", 4, 1, 0, 2, **IDS)
    plain = codec.encode_action(np.zeros((2, 1)), np.zeros(2), 4, 1)
    assert plain.layout.dim[0].label == "acpo/2 kind=action seq=4 policy=1 sim=0 step=0"


def test_observation_data_must_match_its_crc():
    msg = codec.encode_observation(np.ones((2, 3), np.float32), 1, 0)
    msg.data[4] = 2.0  # a value changed in transit, or a forged payload under a copied label
    with pytest.raises(MessageError, match="crc"):
        codec.decode_observation(msg)


def test_unknown_header_keys_are_still_refused():
    msg = codec.encode_observation(np.ones((1, 1), np.float32), 1, 0)
    msg.layout.dim[0].label += " epoch=3"
    with pytest.raises(MessageError, match=r"unknown \['epoch'\]"):
        codec.decode_observation(msg)


def test_resync_round_trip_and_kind_peek():
    msg = codec.encode_resync(7, 2, 1, 30, **IDS)
    assert codec.header_kind(msg) == "resync"
    assert codec.decode_resync(msg) == Header("resync", 7, 2, 1, 30, **IDS)
    with pytest.raises(MessageError, match=r"layout\.dim"):
        codec.decode_action(msg)
    action = codec.encode_action(np.zeros((1, 1)), np.zeros(1), 1, 1)
    assert codec.header_kind(action) == "action"
    with pytest.raises(MessageError, match=r"layout\.dim"):
        codec.decode_resync(action)
    assert codec.header_kind(object()) == ""
    assert codec.header_kind(codec.encode_policy({"w": np.zeros(1)}, 0, {"a": "b"})) == "policy"


def test_policy_announcement_fields_live_outside_the_payload():
    tensors, meta = {"w": np.arange(3, dtype=np.float32)}, {"seed": "3"}
    first = codec.encode_policy(tensors, 5, meta, learner=IDS["learner"])
    again = codec.reannounce_policy(first, 2)
    a, b = codec.decode_policy(first), codec.decode_policy(again)
    assert (a.learner, a.announce, b.learner, b.announce) == (IDS["learner"], 0, IDS["learner"], 2)
    assert a.sha256 == b.sha256 == hashlib.sha256(bytes(first.data)).hexdigest()
    assert "announce=2" in again.layout.dim[0].label
    assert codec.decode_policy_label(again) == (5, a.sha256, IDS["learner"], 2)
    other = codec.encode_policy(tensors, 5, meta, learner=1)
    assert codec.decode_policy(other).sha256 == a.sha256  # same payload, other incarnation
    assert codec.sha_key(a.sha256) == int(a.sha256[:15], 16) < 2**60
    bad = codec.encode_policy(tensors, 5, meta)
    bad.layout.dim[0].label += " learner=x"
    with pytest.raises(MessageError, match="learner="):
        codec.decode_policy_label(bad)


def test_node_status_round_trip_with_ros_levels():
    status = NodeStatus("WARN", "/acpo/sim_node", "waited 12.0 s for an action", "", {"a": "1"})
    msg = codec.encode_status(status)
    assert msg.status[0].level == codec.LEVELS["WARN"] == b"\x01"
    assert codec.decode_status(msg) == [status]
    msg.status[0].level = b"\x07"
    with pytest.raises(MessageError, match="level"):
        codec.decode_status(msg)


def test_the_same_policy_is_the_same_payload_whatever_the_metadata_order():
    """safetensors writes metadata in hash-map order; a resumed learner must announce the
    very payload (sha256) of the run it continues, so the codec sorts it."""
    tensors = {"b": np.ones(2, np.float32), "a": np.arange(4, dtype=np.float32)}
    keys = [f"k{i}" for i in range(12)]
    forward = {k: f"v{k}" for k in keys}
    backward = {k: f"v{k}" for k in reversed(keys)}
    one, two = (codec.encode_policy(tensors, 3, m) for m in (forward, backward))
    assert bytes(one.data) == bytes(two.data)
    assert codec.decode_policy(two).metadata == forward
