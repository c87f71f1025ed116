"""``learner_node``: trains from transition chunks (``ros2 run acpo_learner learner_node``).

A lifecycle node around the offline runner's :class:`~acpo_learner.runner.TrainingSession`
(same run directory, metrics, checkpoints and resume as ``acpo-train``):

* parameters: every field of :class:`~acpo_learner.runner.RunConfig` (``algorithm`` picks any
  algorithm of the registry) and of that algorithm's config, read-only, plus
  :class:`LearnerNodeOptions`;
* **configure** builds the algorithm (resuming if asked); **activate** publishes the current
  policy, latched on ``learner/policy`` (version = epoch); **deactivate** pauses training and
  checkpoints (chunks keep being assembled); **cleanup**/**shutdown** checkpoint, close and
  destroy what configure created; configure after a cleanup resumes the run directory from its
  newest checkpoint as a new incarnation (the sims restart the epoch from its boundary);
* every policy it publishes carries its incarnation (random, new at each start) and the
  shared settings (task, num_envs, num_sims, seed, steps_per_epoch) that sim and executor check;
* ``sim/transitions`` chunks are checked (decoding, sim id, learner incarnation, policy version
  and digest, epoch attempt, step index) and assembled per sim
  (:class:`~safe_sim_bridge.lockstep.EpochAssembly`); anything malformed, stale (older version),
  from the future, from another learner, from a dead attempt, duplicated or out of order is
  counted in ``ros/*`` metrics and never trained on. A sim that restarts its epoch discards its
  old attempt's steps; a gap (a lost chunk) makes the learner re-announce its policy with a
  higher ``announce``, which restarts the epoch from its boundary;
* when the epoch is complete, the update runs on the node's own update thread (message,
  parameter and lifecycle callbacks keep flowing on any executor), then the metrics go out as a
  ``diagnostic_msgs/DiagnosticArray`` on ``learner/metrics``, a checkpoint is written, and the
  next policy version is published. ``done`` completes when ``total_steps`` are trained;
* its status goes to ``/diagnostics`` every ``status_period``; without a chunk for
  ``resend_period`` it re-publishes its policy, after ``peer_timeout`` it says so (log, WARN).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import gymnasium
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.task import Future

from acpo_learner.algos import get_algorithm
from acpo_learner.config import option
from acpo_learner.runner import (
    RunConfig,
    TrainingSession,
    checkpoint_dirs,
    epoch_timing,
    progress_fields,
    task_spec,
)
from acpo_msgs_py import codec, params
from acpo_msgs_py.codec import MessageError, NodeStatus
from acpo_msgs_py.qos import qos_for, qos_report, quiet_events
from acpo_msgs_py.run import destroyed_on_error, run_node
from acpo_msgs_py.topics import TOPICS
from safe_sim_bridge.lockstep import (
    EpochAssembly,
    Watchdog,
    announced_settings,
    new_incarnation,
    peer_timeout_option,
    publisher_report,
    status_period_option,
)

#: RunConfig fields that belong to the sim or the CLI, not to the learner.
NOT_LEARNER = ("progress", "clip_actions")


@dataclass(frozen=True)
class LearnerNodeOptions:
    """Node-level parameters of the learner (beside the run and algorithm configs)."""

    autostart: bool = option(
        True, "configure and activate at start-up (learner_node's main does; acpo-stack always)"
    )
    num_sims: int = option(
        1,
        "sims feeding this learner (sim_id 0..num_sims-1); num_envs counts all their envs",
        low=1,
    )
    resend_period: float = option(
        2.0,
        "re-publish the current policy after this many seconds without a transition chunk "
        "(a flood may have pushed it out of a reader's queue; 0: never)",
        low=0.0,
    )
    peer_timeout: float = peer_timeout_option("transitions")
    status_period: float = status_period_option()


COUNTERS = (
    "chunks_accepted",
    "chunks_malformed",
    "chunks_stale",
    "chunks_future",
    "chunks_foreign",
    "chunks_wrong_attempt",
    "chunks_restarted",
    "chunks_duplicate",
    "chunks_out_of_order",
    "chunks_wrong_sim",
    "chunks_overflow",
    "steps_discarded",
    "policy_reannounced",
    "epochs_restarted",
)
ACCEPTED = ("chunks_accepted", "chunks_restarted")


class LearnerNode(LifecycleNode):
    def __init__(self, name: str = "acpo_learner", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        with destroyed_on_error(self):
            params.declare(self, LearnerNodeOptions)
            params.declare(self, RunConfig, exclude=NOT_LEARNER)
            algorithm = self.get_parameter("algorithm").value
            params.declare(self, get_algorithm(algorithm).config_class)
            self.options = params.read(self, LearnerNodeOptions)
            self.session: TrainingSession | None = None
            self.done = Future()
            self.active = False
            self.node = new_incarnation()
            self.counters = dict.fromkeys(COUNTERS, 0)
            self.repeated = 0  # chunks re-sent by a sim waiting for the next policy
            self.records: list[dict[str, Any]] = []  # this process's epochs, as written
            self._lock = threading.Lock()
            self.assembly: EpochAssembly | None = None
            self._policy_msg: Any = None  # the policy announced last (re-announced as it is)
            self._announce = 0
            self._watch = Watchdog(self.options.peer_timeout, time.monotonic())
            self._crowd = ""
            self._last_status = 0.0
            self._last_resend = 0.0
            self._status_pub = None
            self._epoch_start = time.perf_counter()
            self._update_wanted = threading.Event()
            self._stopping = False
            self._worker: threading.Thread | None = None
            self._pubs: dict[str, Any] = {}
            self._sub = None
            self._timer = None
            self._cleaned_up = False  # configure after a cleanup continues this process's run

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        again = {}
        if self._cleaned_up:  # the run directory is this process's own: continue it
            self._reset_for_configure()
            run_dir = self.get_parameter("run_dir").value
            again = {"resume": True} if checkpoint_dirs(run_dir) else {"overwrite": True}
        try:
            run = params.read(self, RunConfig, progress=False, clip_actions=True, **again)
            algo_config = params.read(self, get_algorithm(run.algorithm).config_class)
            self.spec = task_spec(run.task)
            self.session = TrainingSession(run, algo_config, self.spec)
        except (ValueError, KeyError, FileNotFoundError, gymnasium.error.Error) as err:
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        except Exception as err:  # e.g. an unreadable checkpoint: say so, in one line
            self.get_logger().error(f"configure failed: {type(err).__name__}: {err}")
            return TransitionCallbackReturn.FAILURE
        self.run = run
        self.steps_per_version = algo_config.steps_per_epoch // run.num_envs
        sims = self.options.num_sims
        if run.num_envs % sims:
            self.get_logger().error(f"num_envs={run.num_envs} is not a multiple of num_sims")
            return TransitionCallbackReturn.FAILURE
        self.envs_per_sim = run.num_envs // sims
        self.assembly = EpochAssembly(sims, self.steps_per_version)
        for key in ("policy", "metrics"):
            self._pubs[key] = self.create_lifecycle_publisher(
                codec.message_class(TOPICS[key].msg_type), TOPICS[key].name, qos_for(key)
            )
        self._status_pub = self.create_publisher(
            codec.message_class(TOPICS["diagnostics"].msg_type),
            TOPICS["diagnostics"].name,
            qos_for("diagnostics"),
        )
        self._timer = self.create_timer(self.options.status_period, self._on_tick)
        self._sub = self.create_subscription(
            codec.message_class(TOPICS["transitions"].msg_type),
            TOPICS["transitions"].name,
            self._on_transitions,
            qos_for("transitions"),
            event_callbacks=quiet_events(False),
        )
        self._worker = threading.Thread(target=self._update_loop, name="acpo-update", daemon=True)
        self._worker.start()
        algo = self.session.algo
        self.get_logger().info(
            f"configured {run.algorithm} on {run.task} "
            f"{'again, resumed at ' if again.get('resume') else ''}(epoch {algo.epoch}/"
            f"{self.session.total_epochs}, run dir {run.run_dir}, incarnation {self.node:x})"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        self.active = True
        self._watch.progress(time.monotonic())
        if self.session.done:
            self.done.set_result(True)
        elif self.assembly.ready:
            self._update_wanted.set()
        elif self._policy_msg is None:
            self._publish_policy()
        else:
            self._reannounce(restart=False, why="activated again")
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.session.save_recorded()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        self._teardown()
        self._cleaned_up = True
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _teardown(self) -> None:
        """Destroy what configure created (so that configure can create it again)."""
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        if self._status_pub is not None:
            self.destroy_publisher(self._status_pub)
        if self._sub is not None:
            self.destroy_subscription(self._sub)
        if self._timer is not None:
            self.destroy_timer(self._timer)
        self._pubs, self._status_pub, self._sub, self._timer = {}, None, None, None

    def _reset_for_configure(self) -> None:
        """The state of a fresh start: a new incarnation (its policies are told apart from
        the last one's), nothing announced, the update thread allowed to run."""
        self.node = new_incarnation()
        self._policy_msg, self._announce = None, 0
        self._stopping = False
        self._update_wanted.clear()
        self._watch = Watchdog(self.options.peer_timeout, time.monotonic())

    def close(self) -> None:
        """Let a running update finish, then a final checkpoint (if the last completed epoch
        is not on disk yet) and close the files. Safe to call more than once."""
        self.active = False
        self._stopping = True
        self._update_wanted.set()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join()
            self._worker = None
        if self.session is not None:
            self.session.close()
            self.session = None

    # ------------------------------------------------------------------ transitions
    def _on_transitions(self, msg: Any) -> None:
        if self.session is None:
            return
        spec, n = self.spec, self.envs_per_sim
        try:
            chunk = codec.decode_transitions(msg, n, spec.obs_dim, spec.act_dim, spec.num_costs)
        except MessageError as err:
            self._count("chunks_malformed", err)
            return
        h = chunk.header
        with self._lock:
            assembly = self.assembly
            outcome, lost = assembly.add(h, chunk, chunk.steps)
            if outcome == "chunks_repeated":  # a harmless re-send of the last epoch's tail
                self.repeated += 1
                return
            self.counters[outcome] += 1
            if outcome in ACCEPTED:
                self.counters["chunks_accepted"] += outcome == "chunks_restarted"
                self._watch.progress(time.monotonic())
            if outcome == "chunks_restarted":
                self.counters["steps_discarded"] += lost
                self.get_logger().info(
                    f"sim {h.sim} (incarnation {h.node:x}) restarted epoch {h.policy} from its "
                    f"boundary (attempt {h.attempt:x}): discarded {lost} vector steps of its "
                    "previous attempt"
                )
            elif outcome == "chunks_out_of_order":
                self._reannounce(
                    restart=True,
                    why=f"sim {h.sim} skipped to step {h.step} (at {assembly.steps[h.sim]})",
                )
            if assembly.ready and outcome in ACCEPTED and self.active:
                self._update_wanted.set()

    def _count(self, counter: str, err: Exception | None = None) -> None:
        self.counters[counter] += 1
        if err is not None:
            self.get_logger().warning(f"{counter}: {err}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ the update
    def _update_loop(self) -> None:
        """The update thread: trains whenever an epoch is complete, so the executor keeps
        serving message, parameter and lifecycle callbacks meanwhile (whatever executor)."""
        while True:
            self._update_wanted.wait()
            self._update_wanted.clear()
            if self._stopping:
                return
            try:
                self._on_update()
            except Exception as err:  # a failed update must not die silently
                self.get_logger().fatal(f"update failed: {err!r}")
                if not self.done.done():
                    self.done.set_exception(err)
                return

    def _on_update(self) -> None:
        if self.session is None or not (self.assembly.ready and self.active):
            return
        session = self.session
        rollout_time = time.perf_counter() - self._epoch_start
        self.get_logger().info(f"epoch {session.algo.epoch}: rollout complete, updating")
        # Complete parts are never changed again (every chunk of this version is stale now).
        session.algo.record_block(self.assembly.epoch_block())  # the chunks as one block
        record = session.update()
        elapsed = time.perf_counter() - self._epoch_start
        record.update(epoch_timing(session.algo.config.steps_per_epoch, rollout_time, elapsed))
        record.update({f"ros/{k}": float(v) for k, v in self.counters.items()})
        session.end_epoch(record)
        with self._lock:  # the epoch is trained: its chunks are repeats from now on
            self.assembly.expect(self.node, session.algo.epoch, 0)
        self.records.append(record)
        stats = {k: v for k, v in record.items() if k != "epoch"}
        self._pubs["metrics"].publish(
            codec.encode_metrics(
                stats,
                record["epoch"],
                session.algo.epoch,
                hardware_id=self.get_fully_qualified_name(),
                stamp=self.get_clock().now().to_msg(),
            )
        )
        fields = " ".join(f"{k} {v}" for k, v in progress_fields(record).items())
        self.get_logger().info(f"epoch {record['epoch']}/{session.total_epochs} {fields}")
        if session.done:
            if not self.done.done():
                self.done.set_result(True)
        else:
            self._publish_policy()

    def _publish_policy(self) -> None:
        algo, run = self.session.algo, self.run
        tensors, metadata = algo.policy.to_message_parts(
            run.seed,
            task=run.task,
            algorithm=algo.name,
            action_low=self.spec.action_low,
            action_high=self.spec.action_high,
        )
        metadata.update(
            announced_settings(
                run.task,
                run.num_envs,
                self.options.num_sims,
                run.seed,
                algo.config.steps_per_epoch,
            )
        )
        msg = codec.encode_policy(tensors, algo.epoch, metadata, learner=self.node)
        with self._lock:
            self._announce = 0
            self._policy_msg = msg
            sha = codec.sha_key(codec.decode_policy_label(msg).sha256)
            self.assembly.expect(self.node, algo.epoch, sha)
            self._watch.progress(time.monotonic())
            self._epoch_start = time.perf_counter()
        self._pubs["policy"].publish(msg)

    def _reannounce(self, restart: bool, why: str) -> None:
        """Publish the current policy again; ``restart``: with a higher ``announce``, which
        makes every sim restart the epoch from its boundary (the partial epoch is dropped)."""
        if self._policy_msg is None:
            return
        self.counters["policy_reannounced"] += 1
        if restart:
            self._announce += 1
            self.counters["epochs_restarted"] += 1
            lost = self.assembly.discard()
            self.counters["steps_discarded"] += lost
            self._policy_msg = codec.reannounce_policy(self._policy_msg, self._announce)
        self.get_logger().warning(
            f"{why}: re-announcing policy {self.assembly.version}"
            + (
                f" asking for the epoch from its boundary (dropped {lost} steps)"
                if restart
                else ""
            )
        )
        self._pubs["policy"].publish(self._policy_msg)

    # ------------------------------------------------------------------ status
    def _on_tick(self) -> None:
        with self._lock:
            if self.session is None:
                return
            now, log = time.monotonic(), self.get_logger()
            assembly = self.assembly
            updating = assembly.ready or self.session.updating
            waited = self._watch.waited(now)
            steps = "/".join(str(k) for k in assembly.steps)
            if not self.active:
                waiting = "activation (lifecycle inactive)"
            elif updating:
                waiting = f"nothing (updating epoch {assembly.version})"
            else:
                waiting = (
                    f"transitions of epoch {assembly.version} (have {steps} of "
                    f"{self.steps_per_version} vector steps per sim)"
                )
            level, message = "OK", f"waiting for {waiting}"
            crowd = self._publishers_report()
            if crowd and crowd != self._crowd:
                log.warning(crowd)
            self._crowd = crowd
            if self.active and not updating:
                resend = self.options.resend_period
                since = max(self._watch.since, self._last_resend)
                if resend and self._policy_msg is not None and now - since >= resend:
                    self._last_resend = now
                    self.counters["policy_reannounced"] += 1
                    self._pubs["policy"].publish(self._policy_msg)
                if self._watch.overdue(now):
                    # Only a reminder: a slow graph (a flood, a loaded machine) must not lose
                    # its progress to a timeout. Lost chunks show as a gap, or the sim's
                    # re-sent last chunk fills the tail.
                    self._reannounce(False, f"waited {waited:.1f} s for {waiting}")
                if self.options.peer_timeout and waited >= self.options.peer_timeout:
                    level, message = "WARN", f"waited {waited:.1f} s for {waiting}"
            else:
                self._watch.progress(now)
            if crowd:
                level, message = "WARN", f"{message}; {crowd}"
            values = {
                "incarnation": f"{self.node:x}",
                "epoch": str(self.session.algo.epoch),
                "announce": str(self._announce),
                "steps": steps,
                "waited_s": f"{waited:.1f}",
                **{k: str(v) for k, v in self.counters.items()},
            }
            status = NodeStatus(level, self.get_fully_qualified_name(), message, "", values)
            self._status_pub.publish(codec.encode_status(status, self.get_clock().now().to_msg()))

    def _publishers_report(self) -> str:
        """Who else publishes policies, or more transition streams than there are sims."""
        policy = self._pubs["policy"].topic_name
        report = ""
        if self.count_publishers(policy) > 1:
            infos = self.get_publishers_info_by_topic(policy)
            names = sorted(f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos)
            report = f"{len(names)} publishers on {policy} (only this learner may publish): "
            report += ", ".join(names)
        if self._sub is not None and self._sub.get_publisher_count() > self.options.num_sims:
            extra = publisher_report(self, self._sub, "sims")
            report = f"{report}; {extra}" if report else extra
        qos = qos_report(self, [(self._sub, False)]) if self._sub is not None else ""
        return "; ".join(r for r in (report, qos) if r)


def main(args: list[str] | None = None) -> int:
    # Spins until total_steps are trained (node.done); the update has its own thread.
    return run_node(LearnerNode, args)


if __name__ == "__main__":
    sys.exit(main())
