"""The sim side of the synchronous on-policy protocol (``docs/architecture.md`` §3), no ROS.

:class:`LockstepSim` owns a :class:`~safe_sim_bridge.vector.VectorEnv` and decides, for every
incoming action, whether to step; the sim node only decodes, calls it and publishes what it
returns. The rules:

* a new **policy version** starts an epoch: every env is reset with the epoch's seeds
  (``reset_epoch(version)``, as the offline runner does), and a fresh observation is issued;
* an observation carries a sequence number ``seq`` (incremented for every observation issued,
  never reset) and the policy version it must be acted on with;
* an action is applied only if it echoes the last observation's ``seq`` and version; anything
  else is refused and counted (stale, duplicate, wrong version, wrong sim);
* after ``steps_per_epoch / N`` vector steps the epoch is complete: no further observation is
  issued until the next policy version (``steps_per_epoch = 0``: free-running, for deployment);
* transitions are grouped in chunks of ``chunk_steps`` vector steps (the last chunk of an
  epoch may be shorter), each stamped with its first step's ``seq`` and epoch step index.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from safe_sim_bridge.vector import VectorEnv


def option(default: Any, help: str, *, low: float | None = None) -> Any:
    """A documented field (same metadata keys as ``acpo_learner.config.option``)."""
    return field(default=default, metadata={"help": help, "low": low, "high": None})


@dataclass(frozen=True)
class SimConfig:
    """Parameters of a simulation node (one vector of environments)."""

    task: str = option("SafetyHalfCheetahVelocity-v1", "registered task id")
    num_envs: int = option(8, "number of vectorised environments N in this sim", low=1)
    seed: int = option(0, "run seed (env resets are derived from it and the epoch)", low=0)
    sim_id: int = option(0, "id of this sim in a multi-sim graph (0 .. num_sims-1)", low=0)
    clip_actions: bool = option(True, "clip scaled actions to the env's bounds")
    steps_per_epoch: int = option(
        20_000, "env steps this sim contributes per epoch (0: free-running, no epochs)", low=0
    )
    chunk_steps: int = option(250, "vector steps per transition message", low=1)

    def __post_init__(self) -> None:
        for f in ("num_envs", "chunk_steps"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be at least 1")
        if self.seed < 0 or self.sim_id < 0 or self.steps_per_epoch < 0:
            raise ValueError("seed, sim_id and steps_per_epoch must be non-negative")
        if self.steps_per_epoch % self.num_envs:
            raise ValueError(
                f"steps_per_epoch={self.steps_per_epoch} is not a multiple of "
                f"num_envs={self.num_envs}"
            )


class Observation(NamedTuple):
    obs: np.ndarray  # (N, obs_dim) float32
    seq: int
    policy: int
    step: int  # vector-step index within the epoch


class Chunk(NamedTuple):
    """Consecutive vector steps, shapes ``(T, N, ...)``; seq/step of the first one."""

    obs: np.ndarray
    next_obs: np.ndarray
    action: np.ndarray
    logp: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    seq: int
    policy: int
    step: int


class FinishedEpisode(NamedTuple):
    env: int
    policy: int
    ret: float
    length: int
    cost: tuple[float, ...]


class StepOutput(NamedTuple):
    """What one applied action produces: reward ``(N,)``, cost ``(N, K)``, the next
    observation (None when the epoch is complete), a full chunk (or None), finished episodes."""

    seq: int
    reward: np.ndarray
    cost: np.ndarray
    observation: Observation | None
    chunk: Chunk | None
    episodes: list[FinishedEpisode]


class LockstepSim:
    def __init__(self, config: SimConfig) -> None:
        self.config = config
        # Sim j of several (equal num_envs) seeds its envs as indices j*N .. j*N+N-1.
        self.env = VectorEnv(
            config.task,
            config.num_envs,
            seed=config.seed,
            clip_actions=config.clip_actions,
            index_offset=config.sim_id * config.num_envs,
        )
        self.steps_per_version = config.steps_per_epoch // config.num_envs  # 0: unlimited
        self.version: int | None = None
        self.seq = -1  # seq of the last observation issued
        self.step_index = 0
        self.awaiting = False  # an observation is out and waits for its action
        self.obs = np.zeros((config.num_envs, self.env.obs_dim), np.float32)
        self._chunk: list[tuple] = []
        self._chunk_start = (0, 0)
        n, k = config.num_envs, self.env.num_costs
        self._ep_ret, self._ep_len = np.zeros(n), np.zeros(n, np.int64)
        self._ep_cost = np.zeros((n, k))
        self.counters = {
            "actions_applied": 0,
            "actions_stale": 0,
            "actions_wrong_version": 0,
            "actions_wrong_sim": 0,
            "actions_unexpected": 0,
            "epochs_started": 0,
            "epochs_abandoned": 0,
        }

    @property
    def epoch_complete(self) -> bool:
        return bool(self.steps_per_version) and self.step_index >= self.steps_per_version

    def start_epoch(self, version: int) -> Observation | None:
        """A policy version arrived: start its epoch (if it is new) and issue the first obs."""
        if version == self.version:
            return None
        if self.version is not None and self.step_index and not self.epoch_complete:
            self.counters["epochs_abandoned"] += 1
        self.version = version
        self.counters["epochs_started"] += 1
        self.obs = self.env.reset_epoch(version)
        self._ep_ret[:], self._ep_len[:], self._ep_cost[:] = 0.0, 0, 0.0
        self.step_index = 0
        self._chunk = []
        return self._issue()

    def _issue(self) -> Observation:
        self.seq += 1
        self.awaiting = True
        return Observation(self.obs.copy(), self.seq, int(self.version), self.step_index)

    def current_observation(self) -> Observation | None:
        """The observation waiting for its action (to re-send it), if any."""
        if not self.awaiting:
            return None
        return Observation(self.obs.copy(), self.seq, int(self.version), self.step_index)

    def check(self, seq: int, policy: int, sim: int) -> str | None:
        """Why an action with this header must be refused (the counter's name), or None."""
        if sim != self.config.sim_id:
            return "actions_wrong_sim"
        if not self.awaiting:
            return "actions_unexpected"
        if seq != self.seq:
            return "actions_stale"
        if policy != self.version:
            return "actions_wrong_version"
        return None

    def apply(self, action: np.ndarray, logp: np.ndarray) -> StepOutput:
        """Step every env with ``action (N, act_dim)`` (validated by the caller via check())."""
        out = self.env.step(action)
        self.awaiting = False
        self.counters["actions_applied"] += 1
        if not self._chunk:
            self._chunk_start = (self.seq, self.step_index)
        self._chunk.append(
            (
                self.obs,
                out.next_obs,
                np.asarray(action, np.float32),
                np.asarray(logp, np.float32),
                out.reward,
                out.cost,
                out.terminated,
                out.truncated,
            )
        )
        episodes = self._track_episodes(out.reward, out.cost, out.terminated | out.truncated)
        seq = self.seq
        self.step_index += 1
        self.obs = out.obs
        chunk = None
        if len(self._chunk) >= self.config.chunk_steps or self.epoch_complete:
            chunk = self._flush()
        observation = None if self.epoch_complete else self._issue()
        return StepOutput(seq, out.reward, out.cost, observation, chunk, episodes)

    def _flush(self) -> Chunk:
        columns = [np.stack(c) for c in zip(*self._chunk, strict=True)]
        self._chunk = []
        seq, step = self._chunk_start
        return Chunk(*columns, seq=seq, policy=int(self.version), step=step)

    def _track_episodes(
        self, reward: np.ndarray, cost: np.ndarray, done: np.ndarray
    ) -> list[FinishedEpisode]:
        self._ep_ret += reward
        self._ep_cost += cost
        self._ep_len += 1
        finished = [
            FinishedEpisode(
                int(i),
                int(self.version),
                float(self._ep_ret[i]),
                int(self._ep_len[i]),
                tuple(float(c) for c in self._ep_cost[i]),
            )
            for i in np.flatnonzero(done)
        ]
        self._ep_ret[done], self._ep_len[done], self._ep_cost[done] = 0.0, 0, 0.0
        return finished

    def close(self) -> None:
        self.env.close()
