"""``codec.view_array``: any array message of the contract, for display (``acpo-inspect``)."""

from __future__ import annotations

import numpy as np
import pytest
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from acpo_msgs_py import codec
from acpo_msgs_py.codec import Header, MessageError


def test_every_array_kind_is_viewed_with_its_header_and_fields():
    obs = np.arange(8, dtype=np.float32).reshape(2, 4)
    view = codec.view_array(codec.encode_observation(obs, 7, 3, sim=1, step=2, node=9))
    assert view.header == Header("observation", 7, 3, 1, 2, node=9, crc=codec.data_crc(obs))
    assert view.axes == ("env", "obs") and view.error == ""
    np.testing.assert_array_equal(view.fields["observation"], obs)

    action = codec.encode_action(np.ones((2, 3)), np.full(2, -1.5), 7, 3)
    view = codec.view_array(action)
    assert view.header.kind == "action" and view.axes == ("env", "action:3,logp:1")
    assert view.fields["action"].shape == (2, 3) and view.fields["logp"].shape == (2, 1)
    assert view.error == ""

    z = np.zeros((3, 2))
    chunk = codec.encode_transitions(
        np.zeros((3, 2, 4)), np.ones((3, 2, 4)), np.zeros((3, 2, 1)), z, z, np.zeros((3, 2, 2)),
        z, z, seq=5, policy=1,
    )  # fmt: skip
    view = codec.view_array(chunk)
    assert list(view.fields) == [
        "obs", "next_obs", "action", "logp", "reward", "cost", "terminated", "truncated"
    ]  # fmt: skip
    assert view.fields["cost"].shape == (3, 2, 2) and view.error == ""
    assert codec.view_array(codec.encode_resync(4, 1)).header.kind == "resync"
    assert codec.view_array(codec.encode_reward(np.ones(2), 1, 1)).fields["reward"].shape == (2,)


def test_what_the_decoder_rejects_is_still_viewed_and_reported():
    bad = codec.encode_observation(np.array([[1.0, np.nan]]), 1, 1)
    view = codec.view_array(bad)
    assert np.isnan(view.fields["observation"]).sum() == 1
    assert "non-finite" in view.error
    tampered = codec.encode_observation(np.array([[1.0, 2.0]]), 1, 1)
    tampered.data[0] = 5.0
    assert "crc" in codec.view_array(tampered).error


@pytest.mark.parametrize(
    "label, sizes",
    [("no header", [2]), ("acpo/9 kind=observation seq=0 policy=0 sim=0 step=0", [1, 2])],
)
def test_no_readable_header_raises(label, sizes):
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=s, stride=s) for s in sizes]
    msg.data = [1.0, 2.0]
    with pytest.raises(MessageError):
        codec.view_array(msg)


def test_a_layout_that_does_not_describe_the_data_raises():
    msg = codec.encode_observation(np.zeros((2, 3)), 1, 1)
    msg.data = msg.data[:-1]
    with pytest.raises(MessageError, match="data has 5 values"):
        codec.view_array(msg)
