"""A synchronous vector of safety-task environments with same-step auto-reset (no ROS).

Used by the offline runner and by the simulation node alike, so both step the same way:

* actions arrive in the policy's unscaled space; each env maps them affinely from [-1, 1] to its
  action bounds and (``clip_actions``) clips them to the bounds before ``env.step``;
* an env whose episode ends is reset within the same step; the step reports the **true final
  observation** as ``next_obs`` and the first observation of the new episode as ``obs``;
* :meth:`VectorEnv.reset_epoch` resets every env with a seed derived from
  ``(seed, epoch, env index)``, so an epoch's episodes depend only on the seed and the epoch
  index: a resumed run, or a ROS sim node that resets on every new policy version, reproduces
  them without saving simulator RNG state.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import numpy as np
from gymnasium.envs.registration import load_env_creator

import safe_sim_bridge  # noqa: F401  (registers the tasks)


@dataclass(frozen=True)
class VectorStep:
    """Result of one vector step, shapes ``(N, ...)``; ``cost`` is ``(N, K)``."""

    obs: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


def scale_action(
    action: np.ndarray, low: np.ndarray, high: np.ndarray, clip: bool = True
) -> np.ndarray:
    """Map unscaled policy actions affinely from [-1, 1] to ``[low, high]`` (and clip)."""
    scaled = low + 0.5 * (np.asarray(action, np.float64) + 1.0) * (high - low)
    return np.clip(scaled, low, high) if clip else scaled


def epoch_seed(seed: int, epoch: int, index: int) -> int:
    """The reset seed of env ``index`` at the start of ``epoch``."""
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(1)[0])


class VectorEnv:
    def __init__(
        self,
        task: str,
        num_envs: int,
        seed: int = 0,
        clip_actions: bool = True,
        index_offset: int = 0,
        render_size: tuple[int, int] | None = None,
        **kwargs,
    ) -> None:
        """``index_offset``: global index of the first env, for reset seeds (several sims
        feeding one learner seed their envs as one vector of all of them would).
        ``render_size``: ``(width, height)`` of the frames :meth:`render_first` returns (env 0
        is made with ``render_mode="rgb_array"``; rendering only reads the simulator state)."""
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        self.task, self.num_envs, self.seed = task, num_envs, seed
        self.index_offset = index_offset
        self.clip_actions = clip_actions
        self.render_size = render_size
        self.envs = [
            _rendering_env(task, render_size, kwargs)
            if i == 0 and render_size is not None
            else gymnasium.make(task, disable_env_checker=True, **kwargs)
            for i in range(num_envs)
        ]
        space = self.envs[0].action_space
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        self.act_dim = int(np.prod(space.shape))
        self.action_low = np.asarray(space.low, np.float64)
        self.action_high = np.asarray(space.high, np.float64)
        self.cost_names = tuple(self.envs[0].unwrapped.cost_names)
        self.num_costs = len(self.cost_names)
        self._obs = np.zeros((num_envs, self.obs_dim), np.float32)
        # Envs with a ``lean_step`` (HalfCheetah) are stepped through it, past gymnasium's
        # TimeLimit and OrderEnforcing wrappers, whose work the vector does itself: the
        # episode's step count and the check that the envs were reset.
        unwrapped = [env.unwrapped for env in self.envs]
        self._lean = [u.lean_step for u in unwrapped] if _has_lean_step(unwrapped) else None
        self._max_steps = self.envs[0].spec.max_episode_steps if self.envs[0].spec else None
        self._elapsed = [0] * num_envs
        self._was_reset = False

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """Unscaled policy actions ``(N, act_dim)`` -> env actions within the bounds."""
        return scale_action(action, self.action_low, self.action_high, self.clip_actions)

    def reset_epoch(self, epoch: int) -> np.ndarray:
        """Reset every env for a new epoch; return observations ``(N, obs_dim)``."""
        for i, env in enumerate(self.envs):
            obs, _ = env.reset(seed=epoch_seed(self.seed, epoch, self.index_offset + i))
            self._obs[i] = obs
        self._elapsed = [0] * self.num_envs
        self._was_reset = True
        return self._obs.copy()

    def step(self, action: np.ndarray) -> VectorStep:
        n = self.num_envs
        env_actions = self.scale_action(action)
        next_obs = np.empty((n, self.obs_dim), np.float32)
        # float32, the precision of the wire format, so the ROS graph trains on the same numbers.
        reward = np.empty(n, np.float32)
        cost = np.empty((n, self.num_costs), np.float32)
        terminated = np.empty(n, bool)
        truncated = np.empty(n, bool)
        if self._lean is None:
            for i, env in enumerate(self.envs):
                o, r, term, trunc, info = env.step(env_actions[i])
                next_obs[i] = o
                reward[i], cost[i] = r, info["cost"]
                terminated[i], truncated[i] = term, trunc
                if term or trunc:
                    o, _ = env.reset()
                self._obs[i] = o
        else:
            self._lean_step(env_actions, next_obs, reward, cost, terminated, truncated)
        return VectorStep(self._obs.copy(), next_obs, reward, cost, terminated, truncated)

    def _lean_step(self, env_actions, next_obs, reward, cost, terminated, truncated) -> None:
        """:meth:`step` through the envs' ``lean_step``, with gymnasium's checks done here
        instead of in its wrappers: the action's shape (the env's own step), the reset before
        the first step (OrderEnforcing) and the truncation at ``max_episode_steps``
        (TimeLimit: ``elapsed >= max_episode_steps``)."""
        if not self.ready:
            raise gymnasium.error.ResetNeeded("VectorEnv.step before reset_epoch")
        if env_actions.shape != (self.num_envs, self.act_dim):
            raise ValueError(
                f"Action dimension mismatch. Expected {(self.num_envs, self.act_dim)}, "
                f"found {env_actions.shape}"
            )
        # One Python value per env, written into the arrays at the end (an element write
        # into a numpy array costs more than the list append).
        lean = zip(self._lean, env_actions, next_obs, strict=True)
        results = [step(a, o) for step, a, o in lean]
        rewards, costs, ends = zip(*results, strict=True)
        reward[:], terminated[:] = rewards, ends
        cost[:] = np.asarray(costs, np.float32).reshape(self.num_envs, -1)
        limit = self._max_steps
        elapsed = self._elapsed = [k + 1 for k in self._elapsed]
        truncated[:] = [limit is not None and k >= limit for k in elapsed]
        self._obs[:] = next_obs
        for i in np.flatnonzero(terminated | truncated):
            self._obs[i], _ = self.envs[i].reset()
            elapsed[i] = 0

    @property
    def ready(self) -> bool:
        """Whether the envs have a state (:meth:`reset_epoch` has run): only then can the
        vector step or env 0 render."""
        return self._was_reset

    def render_first(self) -> np.ndarray:
        """A frame ``(height, width, 3)`` uint8 of env 0 (``render_size`` must have been given,
        and the vector reset: there is no scene before that)."""
        if self.render_size is None:
            raise ValueError(f"{self.task}: no render_size was given, env 0 does not render")
        if not self.ready:
            raise gymnasium.error.ResetNeeded("VectorEnv.render_first before reset_epoch")
        return self.envs[0].render()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _has_lean_step(unwrapped: list) -> bool:
    """Whether every env steps through a ``lean_step`` (not when one renders to a window,
    which gymnasium's step does after the physics)."""
    return all(
        callable(getattr(u, "lean_step", None)) and getattr(u, "render_mode", None) != "human"
        for u in unwrapped
    )


def _rendering_env(task: str, size: tuple[int, int], kwargs: dict) -> gymnasium.Env:
    """Env 0 of a vector that renders frames, or ValueError if ``task`` cannot."""
    width, height = (int(v) for v in size)
    if width < 1 or height < 1:
        raise ValueError(f"render size must be positive, got {width}x{height}")
    modes = _render_modes(task)
    if "rgb_array" not in modes:
        raise ValueError(f"task {task} cannot render frames (render modes: {list(modes)})")
    options = {"render_mode": "rgb_array", "width": width, "height": height}
    return gymnasium.make(task, disable_env_checker=True, **options, **kwargs)


def _render_modes(task: str) -> list[str]:
    """The render modes an env class declares in its ``metadata``."""
    entry = gymnasium.spec(task).entry_point
    cls = entry if callable(entry) else load_env_creator(entry)
    return list(getattr(cls, "metadata", {}).get("render_modes", []))
