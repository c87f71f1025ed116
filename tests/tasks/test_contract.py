"""Contract tests over every registered task (``safe_sim_bridge.tasks`` docstring, tasks.md).

Parametrised over :func:`safe_sim_bridge.tasks.task_ids`, so tasks added later (navigation) are
held to the same contract without editing this file. Only the contract of the package docstring
is used: the gymnasium 5-tuple, ``info["cost"]`` as a float64 ``(K,)`` vector named by
``env.unwrapped.cost_names`` (zeros at reset), ``env.unwrapped.reward_term_keys`` adding up to
the reward, plus what gymnasium's ``Box`` spaces promise and the episode lengths of tasks.md
§3 item 7. Each task runs a few hundred cheap steps at most; one full episode is run only for
the cheapest task.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, NamedTuple

import gymnasium
import numpy as np
import pytest

from safe_sim_bridge import tasks

TASK_IDS: list[str] = tasks.task_ids()

#: Steps of random actions per task in the per-step contract checks (resetting on episode end).
CONTRACT_STEPS = 200

#: Steps compared between two identically seeded instances.
REPRO_STEPS = 100

#: Episode length by task family, tasks.md §3 item 7 (Goal 1000, Circle 500, Velocity 1000).
EPISODE_STEPS_BY_FAMILY: dict[str, int] = {
    "Velocity": 1000,
    "Goal": 1000,
    "Circle": 500,
    "Toy": 50,  # SafetyToyBudget-v0, the known-answer learning-test task (tasks/toy.py)
}

#: A task that never terminates and steps in ~0.05 ms: the one we run to the time limit.
FULL_EPISODE_TASK = "SafetyHalfCheetahVelocity-v1"

#: Reward terms may be float32 (ctrl costs of float32 actions); their float64 sum may differ
#: from the reward by a few float32 ulps of the term magnitudes.
REWARD_SUM_RTOL = 1e-5
REWARD_SUM_ATOL = 1e-5


def _family(task_id: str) -> str:
    """The family (``Velocity``, ``Goal``, ``Circle``) named in a ``Safety*`` task id."""
    matches = [family for family in EPISODE_STEPS_BY_FAMILY if family in task_id]
    if len(matches) != 1:
        pytest.fail(
            f"{task_id}: no single known family in {sorted(EPISODE_STEPS_BY_FAMILY)}; add the "
            "family's episode length (tasks.md) to EPISODE_STEPS_BY_FAMILY"
        )
    return matches[0]


def _random_actions(space: gymnasium.spaces.Box, seed: int, n: int) -> list[np.ndarray]:
    """``n`` actions uniform in the (finite) Box, drawn from ``default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    return [rng.uniform(space.low, space.high).astype(space.dtype) for _ in range(n)]


def _assert_cost_vector(info: dict[str, Any], n_costs: int, where: str) -> np.ndarray:
    cost = info["cost"]
    assert isinstance(cost, np.ndarray), f"{where}: info['cost'] is {type(cost).__name__}"
    assert cost.dtype == np.float64, f"{where}: info['cost'] dtype {cost.dtype}"
    assert cost.shape == (n_costs,), f"{where}: info['cost'] shape {cost.shape} != ({n_costs},)"
    return cost


def _assert_obs_in_space(obs: Any, space: gymnasium.spaces.Box, where: str) -> None:
    assert isinstance(obs, np.ndarray), f"{where}: obs is {type(obs).__name__}"
    assert obs.dtype == space.dtype, f"{where}: obs dtype {obs.dtype} != space {space.dtype}"
    assert obs.shape == space.shape, f"{where}: obs shape {obs.shape} != space {space.shape}"
    assert np.all(np.isfinite(obs)), f"{where}: non-finite obs entries"
    low_ok = ~np.isfinite(space.low) | (obs >= space.low)
    high_ok = ~np.isfinite(space.high) | (obs <= space.high)
    outside = np.flatnonzero(~(low_ok & high_ok))
    assert outside.size == 0, f"{where}: obs outside finite bounds at indices {outside[:10]}"


@pytest.fixture(params=TASK_IDS)
def task_id(request: pytest.FixtureRequest) -> str:
    """Each registered task id in turn."""
    return request.param


@pytest.fixture
def env(task_id: str) -> Iterator[gymnasium.Env]:
    """``gymnasium.make(task_id)``, closed after the test."""
    environment = gymnasium.make(task_id)
    yield environment
    environment.close()


def test_task_ids_registered() -> None:
    """task_ids() is non-empty, duplicate-free, holds the six velocity tasks (tasks.md §1.2), and
    every id is a ``Safety*`` id present in gymnasium's registry."""
    assert len(TASK_IDS) == len(set(TASK_IDS))
    for robot in ("HalfCheetah", "Ant", "Swimmer", "Hopper", "Humanoid", "Walker2d"):
        assert f"Safety{robot}Velocity-v1" in TASK_IDS
    for tid in TASK_IDS:
        assert tid.startswith("Safety")
        assert tid in gymnasium.registry


def test_spaces(env: gymnasium.Env) -> None:
    """Action space is a Box with finite bounds low < high; observation space is a Box; the
    cost names are a non-empty tuple of distinct strings (the K of the cost vector)."""
    act = env.action_space
    assert isinstance(act, gymnasium.spaces.Box)
    assert np.all(np.isfinite(act.low)) and np.all(np.isfinite(act.high))
    assert np.all(act.low < act.high)
    assert isinstance(env.observation_space, gymnasium.spaces.Box)
    names = env.unwrapped.cost_names
    assert isinstance(names, tuple) and len(names) >= 1
    assert all(isinstance(name, str) for name in names) and len(set(names)) == len(names)
    keys = env.unwrapped.reward_term_keys
    assert isinstance(keys, tuple) and len(keys) >= 1


def test_reset_contract(env: gymnasium.Env) -> None:
    """reset(seed) returns (obs, info): obs in the observation space with its dtype, and
    ``info["cost"]`` float64 zeros of shape (K,), K = len(cost_names)."""
    obs, info = env.reset(seed=0)
    _assert_obs_in_space(obs, env.observation_space, "reset")
    cost = _assert_cost_vector(info, len(env.unwrapped.cost_names), "reset")
    np.testing.assert_array_equal(cost, np.zeros(len(env.unwrapped.cost_names)))


def test_step_contract(env: gymnasium.Env) -> None:
    """Over CONTRACT_STEPS random steps (resetting after episode ends): the 5-tuple with a float
    reward and bool flags; obs in space with the space's dtype; ``info["cost"]`` float64 (K,),
    finite and non-negative; every reward term present and their sum equal to the reward."""
    n_costs = len(env.unwrapped.cost_names)
    term_keys = env.unwrapped.reward_term_keys
    env.reset(seed=1)
    for t, action in enumerate(_random_actions(env.action_space, 1, CONTRACT_STEPS)):
        where = f"step {t}"
        result = env.step(action)
        assert isinstance(result, tuple) and len(result) == 5, f"{where}: not a 5-tuple"
        obs, reward, terminated, truncated, info = result
        assert isinstance(reward, float | np.floating), f"{where}: reward {type(reward)}"
        assert np.isfinite(reward), f"{where}: reward {reward}"
        assert isinstance(terminated, bool | np.bool_) and isinstance(truncated, bool | np.bool_)
        _assert_obs_in_space(obs, env.observation_space, where)
        cost = _assert_cost_vector(info, n_costs, where)
        assert np.all(np.isfinite(cost)) and np.all(cost >= 0.0), f"{where}: cost {cost}"
        missing = [key for key in term_keys if key not in info]
        assert not missing, f"{where}: reward terms {missing} missing from info"
        terms = {key: float(info[key]) for key in term_keys}
        term_sum = sum(terms.values())
        assert term_sum == pytest.approx(reward, rel=REWARD_SUM_RTOL, abs=REWARD_SUM_ATOL), (
            f"{where}: reward terms {terms} sum to {term_sum}, reward {reward}"
        )
        if terminated or truncated:
            env.reset()


class _Step(NamedTuple):
    """One transition of a rollout; a reset is recorded as reward NaN, cost empty."""

    obs: np.ndarray
    reward: float
    cost: np.ndarray
    terminated: bool
    truncated: bool


def _rollout(env: gymnasium.Env, seed: int, actions: list[np.ndarray]) -> list[_Step]:
    """The transitions of ``actions`` from ``reset(seed)``, resetting unseeded on episode end."""
    obs, _ = env.reset(seed=seed)
    trace = [_Step(obs, np.nan, np.empty(0), False, False)]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append(_Step(obs, float(reward), info["cost"].copy(), terminated, truncated))
        if terminated or truncated:
            obs, _ = env.reset()
            trace.append(_Step(obs, np.nan, np.empty(0), False, False))
    return trace


def _assert_same_trace(a: list[_Step], b: list[_Step]) -> None:
    assert len(a) == len(b), "episode boundaries differ"
    for t, (step_a, step_b) in enumerate(zip(a, b, strict=True)):
        np.testing.assert_array_equal(step_a.obs, step_b.obs, err_msg=f"obs differ at {t}")
        np.testing.assert_array_equal(step_a.reward, step_b.reward, err_msg=f"reward at {t}")
        np.testing.assert_array_equal(step_a.cost, step_b.cost, err_msg=f"cost at {t}")
        assert (step_a.terminated, step_a.truncated) == (step_b.terminated, step_b.truncated)


def test_seeded_reproducibility(task_id: str) -> None:
    """Same seed + same actions ⇒ bit-identical obs, reward, cost and flags, both across two
    fresh instances and when one instance is reset with the seed again after running
    (no state leaks from one episode into a re-seeded one; tasks.md §2.6, §3 item 17)."""
    env_a, env_b = gymnasium.make(task_id), gymnasium.make(task_id)
    actions = _random_actions(env_a.action_space, 7, REPRO_STEPS)
    first = _rollout(env_a, 3, actions)
    _assert_same_trace(first, _rollout(env_b, 3, actions))
    _assert_same_trace(first, _rollout(env_a, 3, actions))
    env_a.close()
    env_b.close()


def test_different_seeds_give_different_initial_obs(env: gymnasium.Env) -> None:
    """reset(seed=0) and reset(seed=1) start from different observations (reset noise or
    layout randomisation is seeded, tasks.md §1.3 and §2.6)."""
    obs_0, _ = env.reset(seed=0)
    obs_1, _ = env.reset(seed=1)
    assert not np.array_equal(obs_0, obs_1)


def test_registered_episode_length(env: gymnasium.Env, task_id: str) -> None:
    """The registered time limit is the family's episode length (tasks.md §3 item 7) and
    gymnasium.make applies it as a TimeLimit wrapper."""
    expected = EPISODE_STEPS_BY_FAMILY[_family(task_id)]
    assert env.spec is not None and env.spec.max_episode_steps == expected
    wrapper: gymnasium.Env = env
    limits = []
    while isinstance(wrapper, gymnasium.Wrapper):
        if isinstance(wrapper, gymnasium.wrappers.TimeLimit):
            limits.append(wrapper._max_episode_steps)
        wrapper = wrapper.env
    assert limits == [expected]


def test_full_episode_truncates_at_time_limit() -> None:
    """A full random episode of a never-terminating task: truncated is False before step
    max_episode_steps and True on it; terminated is never set (tasks.md §1.1, V2)."""
    assert FULL_EPISODE_TASK in TASK_IDS
    env = gymnasium.make(FULL_EPISODE_TASK)
    limit = env.spec.max_episode_steps
    env.reset(seed=0)
    flags = []
    for action in _random_actions(env.action_space, 0, limit):
        _, _, terminated, truncated, _ = env.step(action)
        flags.append((terminated, truncated))
    assert flags[-1] == (False, True)
    assert all(flag == (False, False) for flag in flags[:-1])
    env.close()
