"""The stack's Fast DDS profile, loaded by real processes: Fast DDS accepts the file, the
endpoints' QoS is the same with it and without, and it does what it is for (fewer wakes of
Fast DDS's event thread per reliable round trip: counts of context switches, not times)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_processes import private_network

HELPER = Path(__file__).with_name("fastdds_pingpong.py")
ROUND_TRIPS = 2000


def ping_pong(profile: bool, domain: int) -> tuple[dict, str]:
    env = {k: v for k, v in os.environ.items() if "PROFILES_FILE" not in k}
    env.update(ACPO_FASTDDS_PROFILE="1" if profile else "0", ROS_DOMAIN_ID=str(domain))
    py, helper = sys.executable, str(HELPER)
    script = (
        f"ip link set lo up 2>/dev/null; {py} {helper} pong {ROUND_TRIPS} & P=$!; "
        f"{py} {helper} ping {ROUND_TRIPS}; R=$?; kill $P; wait $P 2>/dev/null; exit $R"
    )
    done = subprocess.run(
        [*private_network(), "bash", "-c", script], env=env, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1]), done.stderr


@pytest.fixture(scope="module")
def runs():
    base = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    return {on: ping_pong(on, (base + 7 + on) % 100 + 1) for on in (True, False)}


def test_fast_dds_reads_the_file(runs):
    report, stderr = runs[True]
    assert report["profile"].startswith("in use")
    assert "XMLPARSER" not in stderr and "Error" not in stderr, stderr[-2000:]
    assert runs[False][0]["profile"].startswith("off")


def test_the_qos_is_the_same_with_and_without(runs):
    assert runs[True][0]["qos"] == runs[False][0]["qos"]
    assert runs[True][0]["qos"][0] == "RELIABLE"


def test_the_event_thread_wakes_less(runs):
    def per_round_trip(report: dict) -> float:
        events = sum(n for name, n in report["switches"].items() if name.startswith("dds.ev"))
        return events / report["round_trips"]

    with_profile, without = per_round_trip(runs[True][0]), per_round_trip(runs[False][0])
    # Measured on two idle cores: ~2.9 without, ~0.08 with; a loaded machine makes round trips
    # longer, which lets fewer samples share a wake, so the margin is wide.
    assert without >= 1.0, runs[False][0]
    assert with_profile < 0.5 * without, (with_profile, without)
