"""``sim_node``: the simulation node of the graph (``ros2 run safe_sim_bridge sim_node``).

A lifecycle node around :class:`~safe_sim_bridge.lockstep.LockstepSim`:

* **configure** reads the parameters (the fields of :class:`SimConfig`, read-only: change them
  by cleanup + configure) and builds the vector env; **activate** starts the lock-step
  exchange; **deactivate** pauses it (incoming actions are refused and counted); **cleanup**
  frees the env. ``autostart`` (default true) has ``sim_node``'s main bring it up (configure
  + activate) at start-up, so a bare ``ros2 run`` works; the node never drives its own
  transitions (``acpo-stack`` and a lifecycle manager do).
* subscribes ``executor/action`` (actions, and the executor's ``resync`` requests) and
  ``learner/policy`` (latched; verified like the executor does; :class:`PolicyFollower` decides
  which announcement is in force); publishes ``sim/observation``, ``sim/transitions``,
  ``sim/reward``, ``sim/cost``, ``sim/episodes`` and, with ``image_period`` > 0, env 0's
  rendered frames on ``sim/image`` (``sensor_msgs/Image``) (topic names relative to the node's
  namespace, QoS from :mod:`acpo_msgs_py.qos`), and its status on ``/diagnostics`` every
  ``status_period``: what it waits for, WARN past ``peer_timeout`` or with a second publisher
  of the policy or of actions, ERROR while a policy's settings contradict its own.

Every decision is the core's; callbacks decode, make one call and publish what it returns.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import gymnasium
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from acpo_msgs_py import codec, params
from acpo_msgs_py.codec import MessageError, NodeStatus
from acpo_msgs_py.qos import LOCKSTEP_TOPICS, ReaderCount, qos_for, qos_report, quiet_events
from acpo_msgs_py.run import destroyed_on_error, run_node
from acpo_msgs_py.topics import TOPICS
from safe_sim_bridge.lockstep import (
    Announcement,
    Decision,
    LockstepSim,
    Observation,
    SimConfig,
    StepOutput,
    Watchdog,
    option,
    peer_timeout_option,
    publisher_report,
    status_line,
    status_period_option,
)


@dataclass(frozen=True)
class SimNodeOptions:
    """Node-level parameters of the sim node (beside :class:`SimConfig`)."""

    autostart: bool = option(
        True, "configure and activate at start-up (sim_node's main does; acpo-stack always)"
    )
    inspection: bool = option(True, "publish per-step sim/reward and sim/cost")
    resend_period: float = option(
        0.25,
        "re-send an unanswered observation (or, waiting for the next policy, the epoch's last "
        "chunk) after this many seconds (0: never)",
        low=0.0,
    )
    peer_timeout: float = peer_timeout_option()
    status_period: float = status_period_option()
    image_period: float = option(
        0.0,
        "publish a rendered frame of env 0 on sim/image, each this many seconds after the "
        "last one was drawn (0: off); rendering reads the simulator and never changes the "
        "run, but it holds the lock-step while it draws (bench/RESULTS.md)",
        low=0.0,
    )
    image_width: int = option(320, "width of sim/image frames (pixels)", low=1)
    image_height: int = option(240, "height of sim/image frames (pixels)", low=1)


def announcement(msg: Any) -> Announcement:
    """Decode and fully verify a policy message (sha256, safetensors) into an announcement."""
    p = codec.decode_policy(msg)
    return Announcement(p.learner, p.version, p.sha256, codec.sha_key(p.sha256), p.announce,
                        p.metadata)  # fmt: skip


#: Who may publish on the sim's subscriptions (in their order): one each.
ROLES = ("executor", "learner")


class SimNode(LifecycleNode):
    def __init__(self, name: str = "sim_node", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        with destroyed_on_error(self):
            params.declare(self, SimConfig)
            params.declare(self, SimNodeOptions)
            self.options = params.read(self, SimNodeOptions)
            self.sim: LockstepSim | None = None
            self.active = False
            self.pending_policy: Announcement | None = None
            self.counters = {
                "actions_malformed": 0,
                "policy_malformed": 0,
                "policy_refused": 0,
                "policy_mismatch": 0,
                "actions_paused": 0,
                "observations_resent": 0,
                "chunks_resent": 0,
            }
            self._last_chunk: Any = None  # the epoch's last chunk, re-sent while waiting
            self.mismatch = ""  # the settings disagreement that stops this sim, if any
            self._last_publish = 0.0
            self._watch = Watchdog(self.options.peer_timeout, time.monotonic())
            self._last_status = 0.0
            self._crowd = ""  # the last second-publisher report
            self._pubs: dict[str, Any] = {}
            self._readers: dict[str, ReaderCount] = {}  # of the per-step inspection topics
            self._subs: list[Any] = []
            self._alive_policy_writers: int | None = None  # from the policy's liveliness events
            self._timers: list[Any] = []
            self._status_pub = None
            self._last_image = 0.0
            self._lock = threading.Lock()  # callbacks and lifecycle transitions never overlap

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            config = params.read(self, SimConfig)
            opts = self.options
            size = (opts.image_width, opts.image_height) if opts.image_period > 0 else None
            self.sim = LockstepSim(config, render_size=size)
        except (ValueError, KeyError, gymnasium.error.Error) as err:  # bad parameters/task
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        keys = ["observation", "transitions", "episodes"]
        if self.options.inspection:
            keys += ["reward", "cost"]
        if self.options.image_period > 0:
            keys.append("image")
        for key in keys:
            msg_type = codec.message_class(TOPICS[key].msg_type)
            events = {"event_callbacks": quiet_events(True)} if key in LOCKSTEP_TOPICS else {}
            self._pubs[key] = self.create_lifecycle_publisher(
                msg_type, TOPICS[key].name, qos_for(key), **events
            )
            if key in ("reward", "cost"):
                self._readers[key] = ReaderCount(self._pubs[key])
        self._status_pub = self.create_publisher(
            codec.message_class(TOPICS["diagnostics"].msg_type),
            TOPICS["diagnostics"].name,
            qos_for("diagnostics"),
        )
        self._subs = [
            self.create_subscription(  # serialized: the codec reads the bytes (cdr.py)
                codec.message_class(TOPICS["action"].msg_type),
                TOPICS["action"].name,
                self._on_action,
                qos_for("action"),
                event_callbacks=quiet_events(False),
                raw=True,
            ),
            self.create_subscription(
                codec.message_class(TOPICS["policy"].msg_type),
                TOPICS["policy"].name,
                self._on_policy,
                qos_for("policy", reader=True),
                event_callbacks=SubscriptionEventCallbacks(liveliness=self._on_policy_liveliness),
            ),
        ]
        # One timer: re-sends (an executor that joins late, a lost message must not stall the
        # lock-step), the watchdog and the status on /diagnostics.
        opts = self.options
        periods = [p for p in (opts.resend_period, opts.status_period, opts.image_period) if p > 0]
        self._timers = [self.create_timer(min(periods), self._on_tick)]
        env = self.sim.env
        self.get_logger().info(
            f"configured {config.task} x{config.num_envs} (obs {env.obs_dim}, act {env.act_dim},"
            f" costs {list(env.cost_names)}), sim_id {config.sim_id}, incarnation "
            f"{self.sim.node:x}"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        with self._lock:
            self.active = True
            self._watch.progress(time.monotonic())
            if self.pending_policy is not None:
                pending, self.pending_policy = self.pending_policy, None
                self._offer(pending)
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
        for timer in self._timers:
            self.destroy_timer(timer)
        if self._status_pub is not None:
            self.destroy_publisher(self._status_pub)
        self._subs, self._pubs, self._timers, self._status_pub = [], {}, [], None
        self._readers = {}
        self._alive_policy_writers = None
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    # ------------------------------------------------------------------ callbacks
    def _on_policy(self, msg: Any) -> None:
        with self._lock:
            self._handle_policy(msg)

    def _handle_policy(self, msg: Any) -> None:
        if self.sim is None:
            return
        try:  # fully verified (sha256, safetensors), so garbage cannot restart an epoch
            offered = announcement(msg)
        except MessageError as err:
            self._reject("policy_malformed", err)
            return
        if not self.active:
            self.pending_policy = offered
            return
        self._offer(offered)

    def _on_policy_liveliness(self, info: Any) -> None:
        self._alive_policy_writers = info.alive_count

    def _sole_policy_publisher(self) -> bool:
        """At most one live writer on the policy topic. Liveliness (lease ``POLICY_LEASE_S``)
        says a killed learner's writer is gone within seconds; the graph keeps it ~20 s."""
        if self._alive_policy_writers is not None:
            return self._alive_policy_writers <= 1
        return self._subs[1].get_publisher_count() <= 1

    def _offer(self, offered: Announcement) -> None:
        decision, obs = self.sim.offer_policy(offered, self._sole_policy_publisher())
        self._decided(decision, offered, obs)

    def _decided(self, decision: Decision, offered: Announcement, obs: Any) -> None:
        log = self.get_logger()
        if decision.kind == "start":
            self.mismatch = ""
            self._watch.progress(time.monotonic())
            log.info(f"epoch {offered.version}, attempt {self.sim.attempt:x}: {decision.reason}")
            self._publish_observation(obs)
        elif decision.kind == "mismatch":
            self.counters["policy_mismatch"] += 1
            text = f"settings mismatch with {offered.describe()}: {decision.reason}"
            if text != self.mismatch:
                log.error(f"{text}; refusing it (nothing is trained until the settings agree)")
            self.mismatch = text
        elif decision.kind in ("refuse", "defer"):
            self.counters["policy_refused"] += decision.kind == "refuse"
            log.warning(f"policy {decision.kind}d: {decision.reason}", throttle_duration_sec=5.0)

    def _on_action(self, msg: Any) -> None:
        with self._lock:
            self._handle_action(msg)

    def _handle_action(self, msg: Any) -> None:
        if self.sim is None:
            return
        env = self.sim.env
        try:
            if codec.header_kind(msg) == "resync":
                self._handle_resync(codec.decode_resync(msg))
                return
            header, action, logp = codec.decode_action(msg, env.num_envs, env.act_dim)
        except MessageError as err:
            self._reject("actions_malformed", err)
            return
        if not self.active:
            self.counters["actions_paused"] += 1
            return
        reason = self.sim.check(header)
        if reason is not None:
            self.sim.counters[reason] += 1
            return
        self._publish_step(self.sim.apply(action, logp))

    def _handle_resync(self, header: codec.Header) -> None:
        if not self.active:
            self.counters["actions_paused"] += 1
            return
        old = self.sim.attempt
        obs = self.sim.resync(header)
        if obs is not None:
            self.get_logger().info(
                f"executor {header.node:x} cannot continue attempt {old:x} at step "
                f"{header.step}: epoch {obs.policy} restarted from its boundary (attempt "
                f"{obs.attempt:x})"
            )
            self._publish_observation(obs)

    def _on_tick(self) -> None:
        with self._lock:
            if self.sim is None:
                return
            now = time.monotonic()
            if self.active:
                retried = self.sim.retry_policy(self._sole_policy_publisher())
                if retried is not None:
                    self._decided(*retried)
                obs = self.sim.current_observation()
                period = self.options.resend_period
                if period > 0 and now - self._last_publish >= period:
                    if obs is not None:
                        self.counters["observations_resent"] += 1
                        self._publish_observation(obs, progress=False)
                    elif self.sim.epoch_complete and self._last_chunk is not None:
                        # A learner that lost the epoch's tail sees it now (or a gap).
                        self.counters["chunks_resent"] += 1
                        self._pubs["transitions"].publish(self._last_chunk)
                        self._last_publish = now
            if now - self._last_status >= self.options.status_period:
                self._last_status = now
                self._report(now)
            if "image" in self._pubs and now - self._last_image >= self.options.image_period:
                self._publish_image()
                # The period runs from the end of the draw: a renderer slower than the period
                # (software GL on a loaded CPU) still leaves the lock-step a period per frame.
                self._last_image = time.monotonic()

    # ------------------------------------------------------------------ status
    def _waiting_for(self) -> str:
        sim = self.sim
        if not self.active:
            return "inactive (lifecycle): refusing actions"
        if sim.awaiting:
            return (
                f"an action for seq {sim.seq} (epoch {sim.version}, step {sim.step_index}/"
                f"{sim.steps_per_version}, attempt {sim.attempt:x}) from the executor"
            )
        if sim.version is None:
            return f"a policy on {self._subs[1].topic_name}"
        return f"policy {sim.version + 1} (epoch {sim.version} complete) from the learner"

    def _report(self, now: float) -> None:
        sim, log = self.sim, self.get_logger()
        waiting = self._waiting_for()
        waited = self._watch.waited(now)
        reports = [
            publisher_report(self, sub, role) for sub, role in zip(self._subs, ROLES, strict=True)
        ]
        lockstep = [(self._subs[0], False)]
        lockstep += [(self._pubs[k], True) for k in LOCKSTEP_TOPICS if k in self._pubs]
        reports.append(qos_report(self, lockstep))
        crowd = "; ".join(r for r in reports if r)
        if crowd and crowd != self._crowd:
            log.warning(crowd)
        self._crowd = crowd
        if self.active and self._watch.overdue(now):
            log.warning(f"waited {waited:.1f} s for {waiting}")
        level, message = status_line(
            waiting, waited, self.options.peer_timeout, crowd, self.mismatch, self.active
        )
        values = {
            "incarnation": f"{sim.node:x}",
            "epoch": str(sim.version),
            "learner": f"{sim.learner:x}",
            "attempt": f"{sim.attempt:x}",
            "step": str(sim.step_index),
            "seq": str(sim.seq),
            "waited_s": f"{waited:.1f}",
            **{k: str(v) for k, v in self.all_counters().items()},
        }
        status = NodeStatus(level, self.get_fully_qualified_name(), message, "sim", values)
        self._status_pub.publish(codec.encode_status(status, self.get_clock().now().to_msg()))

    # ------------------------------------------------------------------ publishing
    def _publish_observation(self, obs: Observation, progress: bool = True) -> None:
        sim = self.sim
        msg = codec.encode_observation(  # serialized (cdr.py): no message object per step
            obs.obs,
            obs.seq,
            obs.policy,
            sim.config.sim_id,
            obs.step,
            raw=True,
            node=sim.node,
            **obs.ids(),
        )
        self._pubs["observation"].publish(msg)
        self._last_publish = now = time.monotonic()
        if progress:
            self._watch.progress(now)

    def _publish_step(self, out: StepOutput) -> None:
        sim = self.sim
        sim_id, version = sim.config.sim_id, int(sim.version)
        ids = {"learner": sim.learner, "sha": sim.sha, "attempt": sim.attempt, "node": sim.node}
        if self.options.inspection:
            # Encoded and published only while a reader is matched: these topics are volatile,
            # so DDS would deliver the message to no one else (the lock-step rollout runs ~20 %
            # faster without them; bench/RESULTS.md).
            reward_pub, cost_pub = self._pubs["reward"], self._pubs["cost"]
            if self._readers["reward"]():
                reward_pub.publish(
                    codec.encode_reward(out.reward, out.seq, version, sim_id, **ids)
                )
            if self._readers["cost"]():
                cost_pub.publish(codec.encode_cost(out.cost, out.seq, version, sim_id, **ids))
        if out.chunk is not None:
            c = out.chunk
            self._last_chunk = chunk_msg = codec.encode_transitions(
                **c.fields(),
                seq=c.seq,
                policy=c.policy,
                sim=sim_id,
                step=c.step,
                **ids,
            )
            self._pubs["transitions"].publish(chunk_msg)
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
            self._watch.progress(time.monotonic())
            self.get_logger().info(
                f"epoch of policy {version} complete; counters {self.all_counters()}"
            )

    def _publish_image(self) -> None:
        """Env 0's frame on ``sim/image``; a renderer that fails turns images off, once.
        Before the first epoch (no policy yet, so no reset) there is no scene: no frame."""
        sim = self.sim
        if not sim.env.ready:
            return
        try:
            frame = sim.env.render_first()
        except Exception as err:  # no GL here, say: the sim trains on without images
            self.get_logger().error(f"sim/image off: rendering failed: {err}")
            self.destroy_lifecycle_publisher(self._pubs.pop("image"))
            return
        stamp = self.get_clock().now().to_msg()
        msg = codec.encode_image(frame, stamp, frame_id=f"sim{sim.config.sim_id}/env0")
        self._pubs["image"].publish(msg)

    def _reject(self, counter: str, err: Exception) -> None:
        self.counters[counter] += 1
        self.get_logger().warning(f"{counter}: {err}", throttle_duration_sec=5.0)

    def lockstep_endpoints(self) -> tuple[Any, Any] | None:
        """The lock-step pair's sim side, ``(sim/observation publisher, executor/action
        subscription)``, while configured (``acpo-stack`` links them in-process); else None."""
        if not self._subs:
            return None
        return self._pubs["observation"], self._subs[0]

    def all_counters(self) -> dict[str, int]:
        core = self.sim.counters if self.sim is not None else {}
        return {**self.counters, **core}


def main(args: list[str] | None = None) -> int:
    return run_node(SimNode, args)


if __name__ == "__main__":
    sys.exit(main())
