"""``sim_node``: the simulation node of the graph (``ros2 run safe_sim_bridge sim_node``).

A lifecycle node around :class:`~safe_sim_bridge.lockstep.LockstepSim`:

* **configure** reads the parameters (the fields of :class:`SimConfig`, read-only: change them
  by cleanup + configure) and builds the vector env; **activate** starts the lock-step
  exchange; **deactivate** pauses it (incoming actions are refused and counted); **cleanup**
  frees the env. ``autostart`` (default true) runs configure + activate at start-up, so a bare
  ``ros2 run`` works.
* subscribes ``executor/action`` and ``learner/policy`` (latched; verified like the executor
  does, then only its version is used); publishes ``sim/observation``, ``sim/transitions``,
  ``sim/reward``, ``sim/cost`` and ``sim/episodes`` (topic names relative to the node's
  namespace, QoS from :mod:`acpo_msgs_py.qos`).

Every decision is the core's; callbacks decode, make one call and publish what it returns.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import gymnasium
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from acpo_msgs_py import codec, params
from acpo_msgs_py.codec import MessageError
from acpo_msgs_py.qos import qos_for
from acpo_msgs_py.run import run_node
from acpo_msgs_py.topics import TOPICS
from safe_sim_bridge.lockstep import LockstepSim, SimConfig, StepOutput, option


@dataclass(frozen=True)
class SimNodeOptions:
    """Node-level parameters of the sim node (beside :class:`SimConfig`)."""

    autostart: bool = option(True, "configure and activate at start-up")
    inspection: bool = option(True, "publish per-step sim/reward and sim/cost")
    resend_period: float = option(
        1.0, "re-send an unanswered observation after this many seconds (0: never)", low=0.0
    )


class SimNode(LifecycleNode):
    def __init__(self, name: str = "sim_node", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        params.declare(self, SimConfig)
        params.declare(self, SimNodeOptions)
        self.options = params.read(self, SimNodeOptions)
        self.sim: LockstepSim | None = None
        self.active = False
        self.pending_version: int | None = None
        self.counters = {
            "actions_malformed": 0,
            "policy_malformed": 0,
            "actions_paused": 0,
            "observations_resent": 0,
        }
        self._last_publish = 0.0
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._lock = threading.Lock()  # callbacks and lifecycle transitions never overlap
        # A failed configure leaves the node unconfigured (and says why in the log).
        if self.options.autostart and self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            config = params.read(self, SimConfig)
            self.sim = LockstepSim(config)
        except (ValueError, KeyError, gymnasium.error.Error) as err:  # bad parameters/task
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        keys = ["observation", "transitions", "episodes"]
        if self.options.inspection:
            keys += ["reward", "cost"]
        for key in keys:
            msg_type = codec.message_class(TOPICS[key].msg_type)
            self._pubs[key] = self.create_lifecycle_publisher(
                msg_type, TOPICS[key].name, qos_for(key)
            )
        self._subs = [
            self.create_subscription(
                codec.message_class(TOPICS["action"].msg_type),
                TOPICS["action"].name,
                self._on_action,
                qos_for("action"),
            ),
            self.create_subscription(
                codec.message_class(TOPICS["policy"].msg_type),
                TOPICS["policy"].name,
                self._on_policy,
                qos_for("policy", reader=True),
            ),
        ]
        if self.options.resend_period > 0:
            # An executor that joins late (or a lost message) must not stall the lock-step.
            self._timers = [self.create_timer(self.options.resend_period, self._on_resend)]
        env = self.sim.env
        self.get_logger().info(
            f"configured {config.task} x{config.num_envs} (obs {env.obs_dim}, act {env.act_dim},"
            f" costs {list(env.cost_names)}), sim_id {config.sim_id}"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        with self._lock:
            self.active = True
            if self.pending_version is not None:
                self._start(self.pending_version)
            elif self.sim is not None and (obs := self.sim.current_observation()) is not None:
                self._publish_observation(obs)  # resume after a pause: re-send the waiting obs
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _teardown(self) -> None:
        self.active = False
        for sub in self._subs:
            self.destroy_subscription(sub)
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        for timer in getattr(self, "_timers", []):
            self.destroy_timer(timer)
        self._subs, self._pubs, self._timers = [], {}, []
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    # ------------------------------------------------------------------ callbacks
    def _on_policy(self, msg: Any) -> None:
        with self._lock:
            self._handle_policy(msg)

    def _handle_policy(self, msg: Any) -> None:
        try:  # fully verified (sha256, safetensors), so garbage cannot restart an epoch
            version = codec.decode_policy(msg).version
        except MessageError as err:
            self._reject("policy_malformed", err)
            return
        if not self.active:
            self.pending_version = version
            return
        self._start(version)

    def _start(self, version: int) -> None:
        self.pending_version = None
        obs = self.sim.start_epoch(version)
        if obs is not None:
            self._publish_observation(obs)

    def _on_action(self, msg: Any) -> None:
        with self._lock:
            self._handle_action(msg)

    def _handle_action(self, msg: Any) -> None:
        if self.sim is None:
            return
        env = self.sim.env
        try:
            header, action, logp = codec.decode_action(msg, env.num_envs, env.act_dim)
        except MessageError as err:
            self._reject("actions_malformed", err)
            return
        if not self.active:
            self.counters["actions_paused"] += 1
            return
        reason = self.sim.check(header.seq, header.policy, header.sim)
        if reason is not None:
            self.sim.counters[reason] += 1
            return
        self._publish_step(self.sim.apply(action, logp))

    def _on_resend(self) -> None:
        with self._lock:
            if not self.active or self.sim is None:
                return
            waited = time.monotonic() - self._last_publish
            obs = self.sim.current_observation()
            if obs is not None and waited >= self.options.resend_period:
                self.counters["observations_resent"] += 1
                self._publish_observation(obs)

    # ------------------------------------------------------------------ publishing
    def _publish_observation(self, obs: Any) -> None:
        sim_id = self.sim.config.sim_id
        msg = codec.encode_observation(obs.obs, obs.seq, obs.policy, sim_id, obs.step)
        self._pubs["observation"].publish(msg)
        self._last_publish = time.monotonic()

    def _publish_step(self, out: StepOutput) -> None:
        sim = self.sim
        sim_id, version = sim.config.sim_id, int(sim.version)
        if self.options.inspection:
            self._pubs["reward"].publish(codec.encode_reward(out.reward, out.seq, version, sim_id))
            self._pubs["cost"].publish(codec.encode_cost(out.cost, out.seq, version, sim_id))
        if out.chunk is not None:
            c = out.chunk
            self._pubs["transitions"].publish(
                codec.encode_transitions(
                    c.obs,
                    c.next_obs,
                    c.action,
                    c.logp,
                    c.reward,
                    c.cost,
                    c.terminated,
                    c.truncated,
                    seq=c.seq,
                    policy=c.policy,
                    sim=sim_id,
                    step=c.step,
                )
            )
        if out.episodes:
            records = [
                codec.EpisodeRecord(sim_id, e.env, e.policy, e.ret, e.length, e.cost)
                for e in out.episodes
            ]
            stamp = self.get_clock().now().to_msg()
            self._pubs["episodes"].publish(
                codec.encode_episodes(records, sim.env.cost_names, stamp)
            )
        if out.observation is not None:
            self._publish_observation(out.observation)
        elif sim.epoch_complete:
            self.get_logger().info(
                f"epoch of policy {version} complete; counters {self.all_counters()}"
            )

    def _reject(self, counter: str, err: Exception) -> None:
        self.counters[counter] += 1
        self.get_logger().warning(f"{counter}: {err}", throttle_duration_sec=5.0)

    def all_counters(self) -> dict[str, int]:
        core = self.sim.counters if self.sim is not None else {}
        return {**self.counters, **core}


def main(args: list[str] | None = None) -> int:
    return run_node(SimNode, lambda node: not node.options.autostart or node.sim is not None, args)


if __name__ == "__main__":
    sys.exit(main())
