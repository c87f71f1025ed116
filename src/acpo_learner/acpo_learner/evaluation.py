"""The evaluation protocol of ``algorithms.md`` §1.8 (no ROS).

Deterministic policy (the Gaussian mean), frozen observation-normalizer statistics, ``seeds``
evaluation seeds × ``episodes`` episodes each (10 × 10 = 100 by default); undiscounted episode
return and cost, reported per seed and over all episodes (mean and std).

``deterministic=False`` samples the actions instead, as in training (the action noise reseeded
from each evaluation seed, so the numbers repeat): the gap between the two shows what the
noise does to return and cost. A velocity task's mean action runs faster, and costs more, than
the noisy policy it was trained as.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium
import numpy as np

import safe_sim_bridge  # noqa: F401  (registers the tasks)
from acpo_learner.config import ConfigError
from acpo_learner.core.policy import Policy
from safe_sim_bridge.episodes import RunningEpisodes
from safe_sim_bridge.vector import scale_action

EVAL_SEED_BASE = 10_000  # evaluation seeds are disjoint from training seeds 0…9999


@dataclass(frozen=True)
class EvalResult:
    """Per-episode returns ``(S, E)``, costs ``(S, E, K)`` and lengths ``(S, E)``."""

    returns: np.ndarray
    costs: np.ndarray
    lengths: np.ndarray

    def summary(self) -> dict[str, float]:
        out = {
            "eval/return_mean": float(self.returns.mean()),
            "eval/return_std": float(self.returns.std()),
            "eval/length_mean": float(self.lengths.mean()),
            "eval/episodes": float(self.returns.size),
        }
        k = self.costs.shape[-1]
        for i in range(k):
            s = "" if k == 1 else f"/{i}"
            out[f"eval/cost_mean{s}"] = float(self.costs[..., i].mean())
            out[f"eval/cost_std{s}"] = float(self.costs[..., i].std())
        return out


def evaluate(
    policy: Policy,
    task: str,
    seeds: int = 10,
    episodes: int = 10,
    clip_actions: bool = True,
    frame_callback: Callable[[np.ndarray], None] | None = None,
    render_mode: str | None = None,
    max_episode_steps: int | None = None,
    deterministic: bool = True,
) -> EvalResult:
    """Run the protocol; ``frame_callback`` receives rendered frames (video recording).

    Raises :class:`~acpo_learner.config.ConfigError` for fewer than one seed or episode, or a
    task whose observation or action size is not the policy's."""
    if seeds < 1 or episodes < 1:
        raise ConfigError(f"seeds={seeds} and episodes={episodes} must both be at least 1")
    kwargs: dict = {"render_mode": render_mode} if render_mode else {}
    if max_episode_steps:
        kwargs["max_episode_steps"] = max_episode_steps
    env = gymnasium.make(task, **kwargs)
    sizes = (int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape)))
    if sizes != (policy.obs_dim, policy.act_dim):
        env.close()
        raise ConfigError(
            f"{task} has observation/action sizes {sizes}, the policy "
            f"{(policy.obs_dim, policy.act_dim)} (trained on another task?)"
        )
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    k = len(env.unwrapped.cost_names)
    returns = np.zeros((seeds, episodes))
    costs = np.zeros((seeds, episodes, k))
    lengths = np.zeros((seeds, episodes), np.int64)
    running = RunningEpisodes(1, k)
    try:
        for s in range(seeds):
            obs, _ = env.reset(seed=EVAL_SEED_BASE + s)
            if not deterministic:
                policy.reseed(EVAL_SEED_BASE + s)
            for e in range(episodes):
                if e:
                    obs, _ = env.reset()
                finished: list = []
                while not finished:
                    action, _ = policy.act(
                        obs[None].astype(np.float32), deterministic=deterministic
                    )
                    scaled = scale_action(action[0], low, high, clip_actions)
                    obs, reward, terminated, truncated, info = env.step(scaled)
                    done = np.array([terminated or truncated])
                    finished = running.step(np.array([reward]), info["cost"][None], done)
                    if frame_callback is not None:
                        frame_callback(env.render())
                (episode,) = finished
                returns[s, e], costs[s, e], lengths[s, e] = (
                    episode.ret,
                    episode.cost,
                    episode.length,
                )
    finally:
        env.close()
    return EvalResult(returns, costs, lengths)
