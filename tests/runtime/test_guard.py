"""The deployment node's decisions without ROS (acpo_runtime.guard), on a fake clock."""

from __future__ import annotations

import numpy as np
import pytest

from acpo_runtime.guard import DeployCore
from acpo_runtime.policy import RuntimePolicy


def make_policy(low=(-1.0, -2.0), high=(1.0, 3.0)) -> RuntimePolicy:
    rng = np.random.default_rng(0)
    f32 = lambda *shape: rng.normal(0, 1, shape).astype(np.float32)  # noqa: E731
    return RuntimePolicy(
        weights=(f32(3, 8), f32(8, 2)),
        biases=(f32(8), f32(2)),
        obs_mean=f32(3),
        obs_inv_std=np.abs(f32(3)) + np.float32(0.5),
        obs_clip=5.0,
        action_low=np.array(low),
        action_high=np.array(high),
    )


A, B = np.array([0.5, -1.0, 2.0], np.float32), np.array([-3.0, 0.25, 1.0], np.float32)


def test_fresh_observations_are_acted_on_and_stale_ones_are_not() -> None:
    policy = make_policy()
    core = DeployCore(policy, deadline_s=0.125, safe_action="zeros")  # binary fractions
    first = core.tick(0.0)
    assert (first.source, first.reason) == ("safe", "no_observation")
    np.testing.assert_array_equal(first.action, [0.0, 0.0])
    assert core.status(0.0).level == "WARN"
    assert core.offer(A, now=1.0) == ""
    for now in (1.0, 1.0625, 1.125):  # at the deadline still acted on
        decision = core.tick(now)
        assert decision.source == "policy"
        np.testing.assert_array_equal(decision.action, policy.act(A))
    assert core.status(1.125).level == "OK"
    stale = core.tick(1.126)
    assert (stale.source, stale.reason) == ("safe", "stale")
    np.testing.assert_array_equal(stale.action, [0.0, 0.0])
    status = core.status(1.25)
    assert status.level == "WARN" and "over the deadline" in status.message
    assert core.offer(B, now=2.0) == ""
    np.testing.assert_array_equal(core.tick(2.0).action, policy.act(B))
    c = core.counters
    assert (c["ticks"], c["actions_policy"], c["actions_safe"]) == (6, 4, 2)
    assert (c["safe_no_observation"], c["safe_stale"], c["obs_accepted"]) == (1, 1, 2)


def test_hold_repeats_the_last_action_and_zeros_respect_the_bounds() -> None:
    policy = make_policy(low=(0.5, -2.0), high=(1.0, 3.0))  # 0 is outside the first bound
    hold = DeployCore(policy, deadline_s=0.1, safe_action="hold")
    zeros = DeployCore(policy, deadline_s=0.1, safe_action="zeros")
    np.testing.assert_array_equal(hold.tick(0.0).action, [0.5, 0.0])  # nothing to hold yet
    np.testing.assert_array_equal(zeros.tick(0.0).action, [0.5, 0.0])
    for core in (hold, zeros):
        core.offer(A, now=1.0)
        core.tick(1.0)
    acted = policy.act(A)
    np.testing.assert_array_equal(hold.tick(5.0).action, acted)
    np.testing.assert_array_equal(hold.tick(6.0).action, acted)
    np.testing.assert_array_equal(zeros.tick(5.0).action, [0.5, 0.0])


@pytest.mark.parametrize(
    ("data", "sizes", "offset", "reason"),
    [
        (np.concatenate([B, [1.0]]), (), 0, "wrong_length"),
        (B[:2], (), 0, "wrong_length"),
        (np.zeros(0), (), 0, "wrong_length"),
        (B, (2, 2), 0, "bad_layout"),
        (B, (3,), 1, "bad_layout"),
        (np.array([np.nan, 0.0, 1.0]), (3,), 0, "non_finite"),
        (np.array([0.0, np.inf, 1.0]), (), 0, "non_finite"),
    ],
)
def test_a_malformed_observation_is_counted_and_never_acted_on(
    data, sizes, offset, reason
) -> None:
    """Also not the good observation held before it: the safe action follows, until a valid
    observation arrives; the status is ERROR meanwhile and names the reason."""
    policy = make_policy()
    core = DeployCore(policy, deadline_s=1.0, safe_action="hold")
    core.offer(A, now=0.0)
    before = core.tick(0.0).action
    assert core.offer(data, now=0.1, sizes=sizes, data_offset=offset).startswith(reason)
    decision = core.tick(0.1)
    assert (decision.source, decision.reason) == ("safe", "malformed")
    np.testing.assert_array_equal(decision.action, before)  # held, not a new action
    status = core.status(0.1)
    assert status.level == "ERROR" and reason in status.message
    assert status.values[f"obs_{reason}"] == "1" and status.values["safe_malformed"] == "1"
    core.offer(B, now=0.2, sizes=(1, 3))  # a layout may describe the observation
    np.testing.assert_array_equal(core.tick(0.2).action, policy.act(B))
    assert core.status(0.2).level == "OK"
    assert core.status(0.2).values["last_rejection"].startswith(reason)


def test_the_observation_is_copied_not_referenced() -> None:
    policy = make_policy()
    core = DeployCore(policy, deadline_s=1.0, safe_action="zeros")
    buffer = A.copy()
    core.offer(buffer, now=0.0)
    buffer[:] = B  # a message buffer reused by the middleware
    np.testing.assert_array_equal(core.tick(0.0).action, policy.act(A))


def test_bad_settings_are_refused() -> None:
    policy = make_policy()
    with pytest.raises(ValueError, match="deadline_s"):
        DeployCore(policy, deadline_s=0.0, safe_action="zeros")
    with pytest.raises(ValueError, match="safe_action"):
        DeployCore(policy, deadline_s=1.0, safe_action="brake")
