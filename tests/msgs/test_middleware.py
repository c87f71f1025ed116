"""The stack's Fast DDS profile: when it is used, and that it changes one writer timing only."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from acpo_msgs_py import middleware
from acpo_msgs_py.middleware import PROFILE, PROFILE_VARIABLES, use_stack_profile

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


@pytest.fixture(autouse=True)
def _empty_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no DEFAULT_FASTRTPS_PROFILES.xml unless a test writes one


def test_sets_the_variable_when_nothing_else_decides():
    env: dict[str, str] = {}
    assert use_stack_profile(env).startswith("in use")
    assert env == {PROFILE_VARIABLES[0]: str(PROFILE)}
    env = {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    use_stack_profile(env)
    assert env[PROFILE_VARIABLES[0]] == str(PROFILE)


@pytest.mark.parametrize(
    "env",
    [
        {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
        {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
        {"ACPO_FASTDDS_PROFILE": "0"},
        {"ACPO_FASTDDS_PROFILE": "off"},
        {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"},
    ],
)
def test_leaves_other_choices_alone(env):
    before = dict(env)
    status = use_stack_profile(env)
    assert env == before
    assert status.startswith(("off", "not used"))


def test_a_profile_file_in_the_working_directory_wins(tmp_path):
    (tmp_path / middleware.CWD_PROFILE).write_text("<dds/>")
    env: dict[str, str] = {}
    assert "working directory" in use_stack_profile(env)
    assert env == {}


def _seconds(element) -> float:
    return int(element.find("f:sec", NS).text) + int(element.find("f:nanosec", NS).text) * 1e-9


def test_the_profile_sets_two_writer_timings_and_no_qos():
    root = ET.parse(PROFILE).getroot()
    profiles = root.find("f:profiles", NS)
    assert [child.tag.split("}")[1] for child in profiles] == ["data_writer"]
    writer = profiles.find("f:data_writer", NS)
    assert writer.get("is_default_profile") == "true"
    assert [child.tag.split("}")[1] for child in writer] == ["times"]  # no <qos>, no transport
    times = {child.tag.split("}")[1]: _seconds(child) for child in writer.find("f:times", NS)}
    assert set(times) == {"heartbeatPeriod", "nackSupressionDuration"}
    # A NACK inside the suppression is ignored, so a lost sample is repaired after the next
    # periodic heartbeat (the file's comment): that must come after the suppression ends, and
    # sooner than Fast DDS's default period of 3 s.
    assert 0 < times["nackSupressionDuration"] < times["heartbeatPeriod"] < 3.0
