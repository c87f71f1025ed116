"""``learner_node``: trains from transition chunks (``ros2 run acpo_learner learner_node``).

A lifecycle node around the offline runner's :class:`~acpo_learner.runner.TrainingSession`
(same run directory, metrics, checkpoints and resume as ``acpo-train``):

* parameters: every field of :class:`~acpo_learner.runner.RunConfig` (``algorithm`` picks any
  algorithm of the registry) and of that algorithm's config, read-only, plus
  :class:`LearnerNodeOptions`;
* **configure** builds the algorithm (resuming if asked); **activate** publishes the current
  policy, latched on ``learner/policy`` (version = epoch); **deactivate** pauses training and
  checkpoints (chunks keep being assembled); **cleanup**/**shutdown** checkpoint and close;
* ``sim/transitions`` chunks are checked (decoding, sim id, policy version, step index) and
  appended to the epoch; anything malformed, stale (older version), from the future,
  duplicated or out of order is counted in ``ros/*`` metrics and never trained on;
* when the epoch is complete, the update runs on the node's own update thread (message,
  parameter and lifecycle callbacks keep flowing on any executor), then the metrics go out as a
  ``diagnostic_msgs/DiagnosticArray`` on ``learner/metrics``, a checkpoint is written, and the
  next policy version is published. ``done`` completes when ``total_steps`` are trained.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.task import Future

from acpo_learner.algos import get_algorithm
from acpo_learner.config import option
from acpo_learner.core.buffer import Transition
from acpo_learner.runner import (
    RunConfig,
    TrainingSession,
    epoch_timing,
    progress_fields,
    task_spec,
)
from acpo_msgs_py import codec, params
from acpo_msgs_py.codec import MessageError
from acpo_msgs_py.qos import qos_for
from acpo_msgs_py.run import run_node
from acpo_msgs_py.topics import TOPICS

TRANSITION_FIELDS = tuple(f.name for f in dataclasses.fields(Transition))

#: RunConfig fields that belong to the sim or the CLI, not to the learner.
NOT_LEARNER = ("progress", "clip_actions")


@dataclass(frozen=True)
class LearnerNodeOptions:
    """Node-level parameters of the learner (beside the run and algorithm configs)."""

    autostart: bool = option(True, "configure and activate at start-up")
    num_sims: int = option(
        1,
        "sims feeding this learner (sim_id 0..num_sims-1); num_envs counts all their envs",
        low=1,
    )


COUNTERS = (
    "chunks_accepted",
    "chunks_malformed",
    "chunks_stale",
    "chunks_future",
    "chunks_duplicate",
    "chunks_out_of_order",
    "chunks_wrong_sim",
    "chunks_overflow",
)


class LearnerNode(LifecycleNode):
    def __init__(self, name: str = "acpo_learner", **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        params.declare(self, LearnerNodeOptions)
        params.declare(self, RunConfig, exclude=NOT_LEARNER)
        algorithm = self.get_parameter("algorithm").value
        params.declare(self, get_algorithm(algorithm).config_class)
        self.options = params.read(self, LearnerNodeOptions)
        self.session: TrainingSession | None = None
        self.done = Future()
        self.active = False
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.records: list[dict[str, Any]] = []  # this process's epochs, as written
        self._lock = threading.Lock()
        self._next_step: list[int] = []  # per sim: the epoch step index expected next
        self._staging: list[deque] = []  # per sim: steps waiting for the other sims' same step
        self._ready = False
        self._epoch_start = time.perf_counter()
        self._update_wanted = threading.Event()
        self._stopping = False
        self._worker: threading.Thread | None = None
        self._pubs: dict[str, Any] = {}
        self._sub = None
        # A failed configure leaves the node unconfigured (and says why in the log).
        if self.options.autostart and self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            run = params.read(self, RunConfig, progress=False, clip_actions=True)
            algo_config = params.read(self, get_algorithm(run.algorithm).config_class)
            self.spec = task_spec(run.task)
            self.session = TrainingSession(run, algo_config, self.spec)
        except (ValueError, KeyError, FileNotFoundError, gymnasium.error.Error) as err:
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        self.run = run
        self.steps_per_version = algo_config.steps_per_epoch // run.num_envs
        sims = self.options.num_sims
        if run.num_envs % sims:
            self.get_logger().error(f"num_envs={run.num_envs} is not a multiple of num_sims")
            return TransitionCallbackReturn.FAILURE
        self.envs_per_sim = run.num_envs // sims
        self._next_step = [0] * sims
        self._staging = [deque() for _ in range(sims)]
        for key in ("policy", "metrics"):
            self._pubs[key] = self.create_lifecycle_publisher(
                codec.message_class(TOPICS[key].msg_type), TOPICS[key].name, qos_for(key)
            )
        self._sub = self.create_subscription(
            codec.message_class(TOPICS["transitions"].msg_type),
            TOPICS["transitions"].name,
            self._on_transitions,
            qos_for("transitions"),
        )
        self._worker = threading.Thread(target=self._update_loop, name="acpo-update", daemon=True)
        self._worker.start()
        algo = self.session.algo
        self.get_logger().info(
            f"configured {run.algorithm} on {run.task} (epoch {algo.epoch}/"
            f"{self.session.total_epochs}, run dir {run.run_dir})"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        self.active = True
        if self.session.done:
            self.done.set_result(True)
        elif self._ready:
            self._update_wanted.set()
        else:
            self._publish_policy()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        if not self.session.updating and self.session.algo.epoch > self.session.saved_epoch:
            self.session.save()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        return TransitionCallbackReturn.SUCCESS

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
            algo = self.session.algo
            if h.sim >= self.options.num_sims:
                self._count("chunks_wrong_sim")
            elif h.policy < algo.epoch or (h.policy == algo.epoch and self._ready):
                self._count("chunks_stale")
            elif h.policy > algo.epoch:
                self._count("chunks_future")
            elif h.step < self._next_step[h.sim]:
                self._count("chunks_duplicate")
            elif h.step > self._next_step[h.sim]:
                self._count("chunks_out_of_order")
            elif h.step + chunk.steps > self.steps_per_version:
                self._count("chunks_overflow")
            else:
                self._record(chunk)
                if algo.epoch_ready:
                    self._ready = True
                    if self.active:
                        self._update_wanted.set()

    def _record(self, chunk: codec.TransitionChunk) -> None:
        """Stage the chunk's steps; record every vector step that all sims have delivered
        (sim j's envs are columns j*N .. j*N+N-1 of the learner's vector)."""
        sim = chunk.header.sim
        fields = TRANSITION_FIELDS
        self._staging[sim].extend(
            Transition(**{f: getattr(chunk, f)[t] for f in fields}) for t in range(chunk.steps)
        )
        self._next_step[sim] += chunk.steps
        self.counters["chunks_accepted"] += 1
        algo = self.session.algo
        while all(self._staging):
            steps = [queue.popleft() for queue in self._staging]
            if len(steps) == 1:
                algo.record(steps[0])
            else:
                algo.record(
                    Transition(
                        **{f: np.concatenate([getattr(s, f) for s in steps]) for f in fields}
                    )
                )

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
        if not (self._ready and self.active) or self.session is None:
            return
        session = self.session
        rollout_time = time.perf_counter() - self._epoch_start
        record = session.update()
        elapsed = time.perf_counter() - self._epoch_start
        record.update(epoch_timing(session.algo.config.steps_per_epoch, rollout_time, elapsed))
        record.update({f"ros/{k}": float(v) for k, v in self.counters.items()})
        session.end_epoch(record)
        with self._lock:
            self._next_step = [0] * self.options.num_sims
            self._ready = False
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
        algo = self.session.algo
        tensors, metadata = algo.policy.to_message_parts(self.run.seed)
        metadata["algorithm"] = algo.name
        self._epoch_start = time.perf_counter()
        self._pubs["policy"].publish(codec.encode_policy(tensors, algo.epoch, metadata))


def main(args: list[str] | None = None) -> int:
    # Spins until total_steps are trained (node.done); the update has its own thread.
    return run_node(
        LearnerNode, lambda node: not node.options.autostart or node.session is not None, args
    )


if __name__ == "__main__":
    sys.exit(main())
