"""``policy_executor``: acts with the latest policy (``ros2 run acpo_learner policy_executor``).

* subscribes ``learner/policy`` (latched: a late joiner gets the newest one). A policy message
  is accepted only if its sha256 matches and its safetensors payload rebuilds a policy of the
  advertised sizes; the payload is never unpickled. On a new version the action-sampling
  stream is reseeded with ``sampling_seed(run seed, version)``, exactly as the learner's
  offline runner does, so the graph reproduces the offline run;
* subscribes ``sim/observation`` and publishes ``executor/action``: actions ``(N, act_dim)``
  plus log-probs, echoing the observation's ``seq``, tagged with the policy version used;
* an observation it has already answered (the sim re-sends unanswered ones) gets the same
  action message again, without drawing a new sample;
* never acts before it has a policy. While training (``deterministic: false``) it acts only on
  observations of its own policy version (newer ones wait for their policy, older ones are
  dropped and counted) and at most ``steps_per_epoch / N`` vector steps per version;
  ``deterministic: true`` acts with the Gaussian mean on every observation (deployment);
* ``policy_file``: load the policy from a run or checkpoint directory instead, and serve it
  latched on ``learner/policy`` so that a sim node starts without a learner.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from rclpy.node import Node

from acpo_learner.config import option
from acpo_learner.core.policy import Policy, sampling_seed
from acpo_msgs_py import codec, params
from acpo_msgs_py.codec import MessageError
from acpo_msgs_py.qos import qos_for
from acpo_msgs_py.run import run_node
from acpo_msgs_py.topics import TOPICS


@dataclass(frozen=True)
class ExecutorConfig:
    """Parameters of the policy executor node."""

    deterministic: bool = option(False, "act with the Gaussian mean (deployment), not samples")
    steps_per_epoch: int = option(
        0, "env steps per policy version while training (0: no budget)", low=0
    )
    policy_file: str = option("", "serve and use the policy of this run/checkpoint directory")
    sim_id: int = option(
        0, "id of the sim served (its sampling stream; 0 = the offline one)", low=0
    )


class _Pending(NamedTuple):
    header: codec.Header
    obs: np.ndarray


class PolicyExecutor(Node):
    def __init__(self, name: str = "policy_executor", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        params.declare(self, ExecutorConfig)
        self.config = params.read(self, ExecutorConfig)
        self.policy: Policy | None = None
        self.version: int | None = None
        self.sha256 = ""
        self.acted = 0  # vector steps acted with the current version
        self.pending: _Pending | None = None
        self.counters = {
            "policies_accepted": 0,
            "policies_rejected": 0,
            "obs_malformed": 0,
            "obs_stale": 0,
            "obs_wrong_sim": 0,
            "obs_over_budget": 0,
            "actions_published": 0,
            "actions_resent": 0,
        }
        self._last_action: tuple[tuple[int, int, int], Any] | None = None
        self._lock = threading.Lock()  # policy and observation callbacks never overlap
        self.action_pub = self.create_publisher(
            codec.message_class(TOPICS["action"].msg_type),
            TOPICS["action"].name,
            qos_for("action"),
        )
        self.create_subscription(
            codec.message_class(TOPICS["observation"].msg_type),
            TOPICS["observation"].name,
            self._on_observation,
            qos_for("observation"),
        )
        if self.config.policy_file:
            self._serve_file(self.config.policy_file)
        else:
            self.create_subscription(
                codec.message_class(TOPICS["policy"].msg_type),
                TOPICS["policy"].name,
                self._on_policy,
                qos_for("policy", reader=True),
            )

    def _serve_file(self, path: str) -> None:
        from acpo_learner.runner import load_algorithm

        algo, meta = load_algorithm(path)
        tensors, metadata = algo.policy.to_message_parts(int(meta["run"]["seed"]))
        msg = codec.encode_policy(tensors, int(meta["epoch"]), metadata)
        self.policy_pub = self.create_publisher(
            type(msg), TOPICS["policy"].name, qos_for("policy")
        )
        self.policy_pub.publish(msg)
        self._handle_policy(msg)

    # ------------------------------------------------------------------ callbacks
    def _on_policy(self, msg: Any) -> None:
        with self._lock:
            self._handle_policy(msg)

    def _handle_policy(self, msg: Any) -> None:
        try:
            decoded = codec.decode_policy(msg)
            policy, seed = Policy.from_message_parts(decoded.tensors, decoded.metadata)
        except (MessageError, ValueError) as err:
            self.counters["policies_rejected"] += 1
            self.get_logger().warning(f"policy rejected: {err}", throttle_duration_sec=5.0)
            return
        if decoded.version == self.version and decoded.sha256 == self.sha256:
            return  # the same policy again
        policy.reseed(sampling_seed(seed, decoded.version, self.config.sim_id))
        self.policy, self.version, self.sha256 = policy, decoded.version, decoded.sha256
        self.acted = 0
        self.counters["policies_accepted"] += 1
        pending, self.pending = self.pending, None
        if pending is not None:
            self._act(pending.header, pending.obs)

    def _on_observation(self, msg: Any) -> None:
        try:
            header, obs = codec.decode_observation(msg)
        except MessageError as err:
            self.counters["obs_malformed"] += 1
            self.get_logger().warning(f"observation rejected: {err}", throttle_duration_sec=5.0)
            return
        if header.sim != self.config.sim_id:
            self.counters["obs_wrong_sim"] += 1
            return
        with self._lock:
            self._act(header, obs)

    def _act(self, header: codec.Header, obs: np.ndarray) -> None:
        if self.policy is None or (
            not self.config.deterministic and header.policy > int(self.version)
        ):
            self.pending = _Pending(header, obs)  # wait for its policy
            return
        if obs.shape[1] != self.policy.obs_dim:
            self.counters["obs_malformed"] += 1
            return
        key = (header.sim, header.seq, int(self.version))
        if self._last_action is not None and self._last_action[0] == key:
            # The sim re-sent an observation it got no answer for: answer the same again
            # (no new sample, so the run stays the one the offline runner would make).
            self.counters["actions_resent"] += 1
            self.action_pub.publish(self._last_action[1])
            return
        if not self.config.deterministic:
            if header.policy < self.version:
                self.counters["obs_stale"] += 1
                return
            budget = self.config.steps_per_epoch // obs.shape[0]
            if self.config.steps_per_epoch and self.acted >= budget:
                self.counters["obs_over_budget"] += 1
                return
        action, logp = self.policy.act(obs, self.config.deterministic)
        self.acted += 1
        self.action_pub.publish(
            codec.encode_action(
                action, logp, header.seq, int(self.version), header.sim, header.step
            )
        )
        self.counters["actions_published"] += 1


def main(args: list[str] | None = None) -> int:
    return run_node(PolicyExecutor, args=args)


if __name__ == "__main__":
    sys.exit(main())
