"""``acpo-stack`` (also ``ros2 run acpo_learner stack``): the whole graph in one process.

The sim node, the policy executor and the learner node in one process, on one executor,
talking over the same topics as the three-process graph. The flags are those of
``acpo-train`` (every run and algorithm field), plus ``--namespace``; ROS
arguments after ``--ros-args`` are honoured too. This is what ``make train`` runs. Ctrl-C lets
a running update finish, then stops every node with a final checkpoint.

Recording: ``--record PATH`` records the namespace's topics and ``/diagnostics`` while
training, into the rosbag2 MCAP bag directory PATH (``acpo-record``'s recorder on a node of the
same context and executor, see :mod:`acpo_learner.cli.record`); ``--record true`` into
``<run-dir>/bags/rosbag2_YYYY_MM_DD-HH_MM_SS``. The bag is finalised when training ends or is
interrupted. Recording changes nothing in the run (tests/ros/test_record.py).

Watching: ``--image-period S`` has the sim publish a rendered frame of env 0 on ``sim/image``
(``sensor_msgs/Image``) every S seconds, for rqt_image_view, RViz or Foxglove (and the bag).
Rendering changes nothing in the run either (tests/ros/test_image.py).

Executor: :class:`acpo_msgs_py.executor.LeanExecutor`, rclpy's ``SingleThreadedExecutor``
with a cached wait set (2.5x less time per lock-step round trip). The learner trains on its
own update thread, so message, parameter and lifecycle callbacks are served during an update
(what a ``MultiThreadedExecutor`` with an update callback group would be for). rclpy 7.1.6's
``MultiThreadedExecutor`` was measured and rejected here (2 cores): it cost about twice as
much per lock-step exchange, and in 4 of 4 small HalfCheetah runs it stopped making progress
(it re-submits ready entities of busy callback groups faster than its two workers drain them).
``run_stack(executor_class=...)`` still takes another executor class for experiments, and
``ACPO_EXECUTOR=rclpy`` selects rclpy's own.

In-process delivery: on the lean executor the lock-step pair (``sim/observation`` from the sim
to the executor, ``executor/action`` back) is linked in-process
(:meth:`~acpo_msgs_py.executor.LeanExecutor.deliver_in_process`, as rclcpp's intra-process
communication links C++ nodes of one process): each message's serialized bytes go to the
other node's callback without a trip through DDS and an rcl wait, and to DDS as well while
another reader (``ros2 topic echo``, ``--record``) is matched. Messages other publishers send
on those topics are still taken and judged. ``ACPO_IN_PROCESS=0`` turns it off (every
message through DDS, as before; ``bench/ros_throughput.py --in-process on off``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from acpo_learner import config as config_lib
from acpo_learner.algos import OnPolicyConfig
from acpo_learner.nodes.learner_node import NOT_LEARNER, LearnerNode
from acpo_learner.nodes.policy_executor import PolicyExecutor
from acpo_learner.runner import RunConfig
from acpo_msgs_py import DEFAULT_NAMESPACE
from acpo_msgs_py.executor import make_executor
from acpo_msgs_py.middleware import use_stack_profile
from acpo_msgs_py.run import StopOnSignal, bring_up, spin_until
from safe_sim_bridge.sim_node import SimNode


class ConfigureError(RuntimeError):
    """A node of the stack could not configure (bad parameters, unknown task, no checkpoint)."""


def _parameters(values: dict[str, Any]) -> list[Parameter]:
    return [
        Parameter(k, value=list(v) if isinstance(v, tuple | list) else v)
        for k, v in values.items()
    ]


def node_parameters(run: RunConfig, algo_config: OnPolicyConfig) -> dict[str, list[Parameter]]:
    """The parameter overrides of each node for one training run (consistent by build)."""
    run_values = {k: v for k, v in config_lib.to_dict(run).items() if k not in NOT_LEARNER}
    steps = algo_config.steps_per_epoch
    return {
        "sim": _parameters(
            {
                "task": run.task,
                "num_envs": run.num_envs,
                "seed": run.seed,
                "clip_actions": run.clip_actions,
                "steps_per_epoch": steps,
                "autostart": True,
            }
        ),
        "executor": _parameters({"deterministic": False, "steps_per_epoch": steps}),
        "learner": _parameters(
            {**run_values, **config_lib.to_dict(algo_config), "autostart": True}
        ),
    }


def run_stack(
    run: RunConfig,
    algo_config: OnPolicyConfig,
    namespace: str = DEFAULT_NAMESPACE,
    context: Context | None = None,
    timeout_sec: float | None = None,
    executor_class: type | None = None,
    stop: StopOnSignal | None = None,
    record: str | os.PathLike | None = None,
    recorded: dict[str, int] | None = None,
    sim_options: dict[str, Any] | None = None,
    in_process: bool | None = None,
) -> list[dict[str, Any]]:
    """Train through the composed graph; return the learner's per-epoch records.

    ``context`` must be initialised by the caller (tests use one per run); without it the
    default context is used. Raises ``TimeoutError`` if training does not finish in time.
    ``stop`` (entered by the caller) ends training early on Ctrl-C/SIGTERM; the learner then
    checkpoints the last completed epoch and the records so far are returned. ``record``: a
    bag directory to record the namespace's topics into (:class:`acpo_learner.cli.record.
    Recorder`, on this executor), finalised on the way out, also after an error;
    ``recorded`` (a dict) receives its message count per topic. ``sim_options``: more sim
    node parameters (:class:`~safe_sim_bridge.sim_node.SimNodeOptions`, e.g. ``image_period``).
    ``in_process``: link the lock-step pair in-process (module docstring); None: unless
    ``ACPO_IN_PROCESS=0``.
    """
    if in_process is None:
        in_process = in_process_default()
    overrides = node_parameters(run, algo_config)
    overrides["sim"] += _parameters(sim_options or {})
    kwargs = {"namespace": namespace, "context": context}
    learner = LearnerNode(parameter_overrides=overrides["learner"], **kwargs)
    bring_up(learner)  # acpo-stack is the lifecycle manager of its nodes
    # The lock-step pair runs without parameter services: every entity costs the Python
    # executor time on each wait, twice per vector step (bench/ros_throughput.py). Their
    # parameters are all read-only and mirrored by the learner's.
    lean = {**kwargs, "start_parameter_services": False}
    nodes = [learner]
    recorder = None
    executor = (
        make_executor(context) if executor_class is None else executor_class(context=context)
    )
    try:
        if record is not None and learner.session is not None:
            # Before the sim and the executor: their first messages are recorded too (the
            # learner's policy is latched, the recorder gets it as a late joiner).
            from acpo_learner.cli.record import Recorder

            rec_node = rclpy.create_node(
                "recorder", enable_rosout=False, start_parameter_services=False, **kwargs
            )
            nodes.append(rec_node)
            recorder = Recorder(rec_node, record, namespace)
        policy_executor = PolicyExecutor(parameter_overrides=overrides["executor"], **lean)
        nodes.append(policy_executor)
        sim = SimNode(parameter_overrides=overrides["sim"], **lean)
        nodes.append(sim)
        bring_up(sim)
        for node in nodes:
            executor.add_node(node)
        if learner.session is None or sim.sim is None:
            raise ConfigureError("a node failed to configure (the reason is in its log)")
        if in_process and hasattr(executor, "deliver_in_process"):
            obs_pub, action_sub = sim.lockstep_endpoints()
            executor.deliver_in_process(obs_pub, policy_executor.obs_sub)
            executor.deliver_in_process(policy_executor.action_pub, action_sub)
        if stop is not None:
            stop.executor = executor
        finished = spin_until(executor, learner.done, stop, timeout_sec)
        if not finished and not (stop is not None and stop.requested):
            raise TimeoutError(f"training did not finish within {timeout_sec} s")
        return learner.records
    finally:
        learner.close()
        if recorder is not None:
            # The last epoch's metrics may still be queued for the recorder: take them.
            in_executor = recorder.node in executor.get_nodes()
            counts = recorder.finish(executor if in_executor else None)
            if recorded is not None:
                recorded.update(counts)
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


def in_process_default() -> bool:
    """``ACPO_IN_PROCESS`` (default on): whether ``acpo-stack`` links its lock-step pair."""
    try:
        return config_lib.parse_bool(os.environ.get("ACPO_IN_PROCESS", "1").strip())
    except argparse.ArgumentTypeError as error:
        raise ValueError(f"ACPO_IN_PROCESS: {error}") from None


def record_path(value: str | None, run_dir: str) -> Path | None:
    """``--record``: None for off (absent, ``false``), ``<run_dir>/bags/rosbag2_<time>`` for
    ``true``, else the path given."""
    if value is None or value.lower() in ("false", "0", "no", "off", ""):
        return None
    if value.lower() in ("true", "1", "yes", "on"):
        from acpo_learner.cli.record import default_bag_name

        return Path(run_dir) / "bags" / default_bag_name()
    return Path(value)


def main(argv: list[str] | None = None) -> int:
    from acpo_learner.cli import train as train_cli

    argv = sys.argv if argv is None else ["acpo-stack", *argv]
    cli_args = rclpy.utilities.remove_ros_args(argv)[1:]
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--namespace", default=DEFAULT_NAMESPACE)
    pre.add_argument("--record", default=None)
    pre.add_argument("--image-period", type=float, default=0.0)
    known, rest = pre.parse_known_args(cli_args)
    try:
        run, algo_config = train_cli.parse(rest, prog="acpo-stack")
    except ValueError as error:
        print(f"acpo-stack: error: {error}", file=sys.stderr)
        return 2
    bag = record_path(known.record, run.run_dir)
    if bag is not None and bag.exists():
        print(f"acpo-stack: error: --record: {bag} exists already", file=sys.stderr)
        return 2
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    use_stack_profile()  # before the participant exists (acpo_msgs_py/middleware.py)
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopOnSignal()
    try:
        with stop:
            images = {"image_period": known.image_period}  # 0: no frames (the sim's default)
            records = run_stack(
                run, algo_config, known.namespace, stop=stop, record=bag, sim_options=images
            )
    except ConfigureError as error:
        print(f"acpo-stack: error: {error}", file=sys.stderr)
        return 1
    except ExternalShutdownException:
        stop.requested = True
    except Exception as error:  # bad input (acpo_learner.cli.errors): one line, no traceback
        from acpo_learner.cli import errors

        if (status := errors.exit_status(error)) is None:
            raise
        return errors.report("acpo-stack", error, status)
    finally:
        rclpy.try_shutdown()
    if stop.requested:
        from acpo_learner.cli import errors

        status = errors.interrupted("acpo-stack", run.run_dir)
        if bag is not None:
            print(f"acpo-stack: the recording is finalised in {bag}", file=sys.stderr)
        return status
    if records:
        train_cli.print_summary(records[-1], run.run_dir)
    if bag is not None:
        print(f"acpo-stack: recorded the run's topics to {bag}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
