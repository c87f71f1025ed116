"""``policy_executor``: acts with the latest policy (``ros2 run acpo_learner policy_executor``).

* subscribes ``learner/policy`` (latched: a late joiner gets the newest one). A policy message
  is accepted only if its sha256 matches, its safetensors payload rebuilds a policy of the
  advertised sizes and its announced settings (``steps_per_epoch``, ``sim_id`` within
  ``num_sims``) agree with this node's; the payload is never unpickled. The last few are
  kept (:class:`~safe_sim_bridge.lockstep.ExecutorCore`): an observation names the policy
  (learner incarnation, version, digest) it must be acted on with;
* subscribes ``sim/observation`` and publishes ``executor/action``: actions ``(N, act_dim)``
  plus log-probs, echoing the observation's ``seq``, identities and CRC;
* an epoch attempt's action-sampling stream starts at its step 0 with
  ``sampling_seed(run seed, version, sim_id)``, exactly as the learner's offline runner does,
  so the graph reproduces the offline run; each observation is answered once, and a re-sent
  one gets the same action message again (no new draw). An observation of an attempt this
  executor did not start (after its own restart) gets a ``resync``: the sim restarts the epoch
  from its boundary. At most ``steps_per_epoch / N`` vector steps per attempt;
  ``deterministic: true`` acts with the Gaussian mean on every observation (deployment);
* publishes its status on ``/diagnostics`` every ``status_period`` (WARN after waiting
  ``peer_timeout`` for an observation or a policy, or with a second observation publisher;
  ERROR while a policy's settings contradict its own);
* ``policy_file``: load the policy from a run or checkpoint directory instead, and serve it
  latched on ``learner/policy`` so that a sim node starts without a learner.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.node import Node

from acpo_learner.config import option
from acpo_learner.core.policy import Policy, sampling_seed
from acpo_msgs_py import codec, params
from acpo_msgs_py.codec import MessageError, NodeStatus
from acpo_msgs_py.qos import qos_for, qos_report, quiet_events
from acpo_msgs_py.run import destroyed_on_error, run_node
from acpo_msgs_py.topics import TOPICS
from safe_sim_bridge.lockstep import (
    ExecutorCore,
    HeldPolicy,
    Watchdog,
    executor_mismatches,
    new_incarnation,
    peer_timeout_option,
    publisher_report,
    read_settings,
    status_line,
    status_period_option,
)


@dataclass(frozen=True)
class ExecutorConfig:
    """Parameters of the policy executor node."""

    deterministic: bool = option(False, "act with the Gaussian mean (deployment), not samples")
    steps_per_epoch: int = option(
        0, "env steps per policy version while training (0: the learner's announcement)", low=0
    )
    policy_file: str = option("", "serve and use the policy of this run/checkpoint directory")
    sim_id: int = option(
        0, "id of the sim served (its sampling stream; 0 = the offline one)", low=0
    )
    peer_timeout: float = peer_timeout_option()
    status_period: float = status_period_option()


class PolicyExecutor(Node):
    def __init__(self, name: str = "policy_executor", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        with destroyed_on_error(self):
            params.declare(self, ExecutorConfig)
            self.config = params.read(self, ExecutorConfig)
            self.node = new_incarnation()
            sim_id = self.config.sim_id
            self.core = ExecutorCore(
                lambda seed, version: sampling_seed(seed, version, sim_id),
                deterministic=self.config.deterministic,
            )
            self.policy: Policy | None = None  # the newest accepted policy
            self.version: int | None = None
            self.pending: tuple[codec.Header, np.ndarray] | None = None
            self.mismatch = ""
            self.counters = {
                "policies_accepted": 0,
                "policies_rejected": 0,
                "policies_mismatched": 0,
                "obs_malformed": 0,
                "obs_stale": 0,
                "obs_wrong_sim": 0,
                "obs_over_budget": 0,
                "obs_gap": 0,
                "obs_unknown_attempt": 0,
                "obs_conflict": 0,
                "actions_published": 0,
                "actions_resent": 0,
                "resyncs_sent": 0,
            }
            self._watch = Watchdog(self.config.peer_timeout, time.monotonic())
            self._crowd = ""
            self._lock = threading.Lock()  # policy and observation callbacks never overlap
            self.action_pub = self.create_publisher(
                codec.message_class(TOPICS["action"].msg_type),
                TOPICS["action"].name,
                qos_for("action"),
                event_callbacks=quiet_events(publisher=True),
            )
            self.status_pub = self.create_publisher(
                codec.message_class(TOPICS["diagnostics"].msg_type),
                TOPICS["diagnostics"].name,
                qos_for("diagnostics"),
            )
            self.obs_sub = self.create_subscription(  # serialized: the codec reads the bytes
                codec.message_class(TOPICS["observation"].msg_type),
                TOPICS["observation"].name,
                self._on_observation,
                qos_for("observation"),
                event_callbacks=quiet_events(publisher=False),
                raw=True,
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
            self.create_timer(self.config.status_period, self._on_tick)

    def _serve_file(self, path: str) -> None:
        from acpo_learner.cli.export import policy_parts
        from acpo_learner.runner import load_algorithm
        from safe_sim_bridge.lockstep import announced_settings

        algo, meta = load_algorithm(path)
        run = meta["run"]
        tensors, metadata = policy_parts(algo, meta)  # what acpo-export writes
        steps = int(meta["algorithm_config"]["steps_per_epoch"])
        metadata.update(
            announced_settings(run["task"], int(run["num_envs"]), 1, int(run["seed"]), steps)
        )
        msg = codec.encode_policy(tensors, int(meta["epoch"]), metadata, learner=self.node)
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
            label = (decoded.learner, decoded.version, codec.sha_key(decoded.sha256))
            if label in self.core.policies:
                return  # the same policy again (a re-announcement)
            policy, seed = Policy.from_message_parts(decoded.tensors, decoded.metadata)
        except (MessageError, ValueError) as err:
            self.counters["policies_rejected"] += 1
            self.get_logger().warning(f"policy rejected: {err}", throttle_duration_sec=5.0)
            return
        settings = read_settings(decoded.metadata)
        problems = executor_mismatches(
            self.config.steps_per_epoch, self.config.sim_id, decoded.metadata
        )
        if problems:
            self.counters["policies_mismatched"] += 1
            text = (
                f"settings mismatch with version {decoded.version} of learner "
                f"{decoded.learner:x}: {'; '.join(problems)}"
            )
            if text != self.mismatch:
                self.get_logger().error(f"{text}; refusing it")
            self.mismatch = text
            return
        self.mismatch = ""
        envs = settings["num_envs"] // settings["num_sims"]
        steps = settings["steps_per_epoch"] // settings["num_sims"] // envs
        self.core.hold(HeldPolicy(*label, policy, seed, envs, steps))
        self.policy, self.version = policy, decoded.version
        self.counters["policies_accepted"] += 1
        self._watch.progress(time.monotonic())
        pending, self.pending = self.pending, None
        if pending is not None:
            self._act(*pending)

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
        answer = self.core.answer(header, obs)
        if answer.kind == "act":
            action, logp = answer.held.policy.act(obs, self.config.deterministic)
            reply = codec.encode_action(
                action,
                logp,
                header.seq,
                header.policy,
                header.sim,
                header.step,
                learner=header.learner,
                sha=header.sha,
                attempt=header.attempt,
                raw=True,  # published serialized (acpo_msgs_py/cdr.py)
                node=self.node,
                crc=header.crc,
            )
            self.action_pub.publish(reply)
            self.core.answered(header, reply)
            self.counters["actions_published"] += 1
            self._watch.since = time.monotonic()  # progress (per step: one attribute)
        elif answer.kind == "resend":
            # The sim re-sent an observation it got no answer for: answer the same again
            # (no new sample, so the run stays the one the offline runner would make).
            self.counters["actions_resent"] += 1
            self.action_pub.publish(answer.reply)
        elif answer.kind == "resync":
            self.counters[answer.reason] += 1
            self.counters["resyncs_sent"] += 1
            why = {
                "obs_conflict": f"a second observation claims seq {header.seq} (forged?)",
                "obs_gap": f"the sim skipped to step {header.step}",
            }.get(answer.reason, f"this executor did not start attempt {header.attempt:x}")
            self.get_logger().info(
                f"observation of epoch {header.policy} step {header.step}: {why}; asking the "
                "sim to restart the epoch from its boundary",
                throttle_duration_sec=2.0,
            )
            ids = {"learner": header.learner, "sha": header.sha, "attempt": header.attempt}
            self.action_pub.publish(
                codec.encode_resync(
                    header.seq,
                    header.policy,
                    header.sim,
                    header.step,
                    raw=True,
                    node=self.node,
                    **ids,
                )
            )
        elif answer.kind == "wait":
            self.pending = (header, obs)  # wait for its policy
        else:
            self.counters[answer.reason] += 1

    # ------------------------------------------------------------------ status
    def _on_tick(self) -> None:
        with self._lock:
            now, log = time.monotonic(), self.get_logger()
            if self.pending is not None:
                h = self.pending[0]
                waiting = f"policy {h.policy} of learner {h.learner:x} (an observation waits)"
            elif not self.core.policies:
                waiting = "a policy from the learner"
            else:
                waiting = "an observation from the sim"
            waited = self._watch.waited(now)
            crowd = publisher_report(self, self.obs_sub, "sim")
            qos = qos_report(self, [(self.obs_sub, False), (self.action_pub, True)])
            crowd = "; ".join(r for r in (crowd, qos) if r)
            if crowd and crowd != self._crowd:
                log.warning(crowd)
            self._crowd = crowd
            if self._watch.overdue(now):
                log.warning(f"waited {waited:.1f} s for {waiting}")
            level, message = status_line(
                waiting, waited, self.config.peer_timeout, crowd, self.mismatch, True
            )
            values = {
                "incarnation": f"{self.node:x}",
                "version": str(self.version),
                "waited_s": f"{waited:.1f}",
                **{k: str(v) for k, v in self.counters.items()},
            }
            status = NodeStatus(level, self.get_fully_qualified_name(), message, "", values)
            self.status_pub.publish(codec.encode_status(status, self.get_clock().now().to_msg()))


def main(args: list[str] | None = None) -> int:
    return run_node(PolicyExecutor, args=args)


if __name__ == "__main__":
    sys.exit(main())
