"""The topic table of architecture.md §3."""

import pytest

from acpo_msgs_py import TOPICS, resolve


def test_topic_names_and_types_match_the_contract():
    assert resolve("observation") == "/acpo/sim/observation"
    assert resolve("policy", "/robot1/") == "/robot1/learner/policy"
    assert TOPICS["policy"].msg_type == "std_msgs/msg/UInt8MultiArray"
    packages = {t.msg_type.split("/")[0] for t in TOPICS.values()}
    assert packages == {"std_msgs", "diagnostic_msgs", "sensor_msgs"}
    assert TOPICS["image"].msg_type == "sensor_msgs/msg/Image"
    with pytest.raises(ValueError, match="absolute"):
        resolve("metrics", "acpo")
