"""Train with the three-process graph: ``ros2 launch acpo_learner train.launch.py [arg:=value]``.

Starts the learner (``learner_node``, node ``acpo_learner``) and, for each sim, a ``sim_node``
(safe_sim_bridge) + ``policy_executor`` pair. Parameters come from ``params_file`` (default: the
installed ``config/<algorithm>.yaml``, generated from that algorithm's defaults); the launch
arguments below override it, each for every node that shares that value (task, num_envs and
seed for the sim and the learner; steps_per_epoch for all three), so the nodes always agree.

Arguments (an empty value keeps what ``params_file`` says):
  namespace        namespace of the graph (default /acpo)
  num_sims         number of independent training graphs (default 1, see below)
  algorithm        acpo (default), ppo, ppo_lag, cppo_pid, p3o, focops or cpo: picks
                   ``config/<algorithm>.yaml``; with ``params_file`` it must name the
                   algorithm that file configures (an error otherwise: the file's values are
                   that algorithm's defaults)
  params_file      parameter YAML (keys ``/**/sim_node``, ``/**/acpo_learner``,
                   ``/**/policy_executor``)
  task, num_envs, seed, run_dir, steps_per_epoch, total_steps
  image_period     seconds between the sims' rendered frames of env 0 on ``sim/image``
                   (``sensor_msgs/Image``; 0, the default, for none)
  record           ``true``: also run ``acpo-record`` on the namespace, into
                   ``<run_dir>/bags/rosbag2_YYYY_MM_DD-HH_MM_SS``; a path: into that bag
                   directory; empty or ``false`` (default): no recording. The recorder starts
                   with the graph: it has the latched policy, and every message from when
                   its subscriptions matched (on a slow start, the first steps may be missing;
                   ``acpo-stack --record`` records in-process, from the first message).

num_sims: ``1`` (the default) puts the learner, sim and executor together in ``<namespace>``.
``K`` > 1 starts one learner in ``<namespace>`` (``num_sims: K``) and K sim + executor pairs in
``<namespace>/sim_<i>`` (``sim_id: i``), each stepping ``num_envs / K`` envs and
``steps_per_epoch / K`` steps per epoch, their transitions remapped onto the learner's
``<namespace>/sim/transitions`` and their policy subscription onto ``<namespace>/learner/policy``.
The same layout runs across machines (same ROS_DOMAIN_ID, discovery between the hosts).

The launch is the lifecycle manager of the learner and the sims (``launch_ros`` lifecycle
events; the nodes' own ``autostart`` is off): it configures each one when its process is up and
activates it once it is configured; a node that fails to configure ends the launch. The launch
shuts down when the learner exits (``total_steps`` trained); Ctrl-C stops all nodes, and the
learner leaves a checkpoint of its last completed epoch in its run directory.
"""

from __future__ import annotations

import time

import yaml
from launch import LaunchContext, LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    LogInfo,
    OpaqueFunction,
    RegisterEventHandler,
    Shutdown,
)
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from launch_ros.substitutions import FindPackageShare
from lifecycle_msgs.msg import Transition

#: Launch arguments that override a parameter, and the nodes that take it.
OVERRIDES = {
    "task": ("sim", "learner"),
    "num_envs": ("sim", "learner"),
    "seed": ("sim", "learner"),
    "steps_per_epoch": ("sim", "learner", "executor"),
    "total_steps": ("learner",),
    "run_dir": ("learner",),
    "image_period": ("sim",),
}
INTEGERS = ("num_envs", "seed", "steps_per_epoch", "total_steps")
FLOATS = ("image_period",)


def _argument(context: LaunchContext, name: str) -> str:
    return LaunchConfiguration(name).perform(context).strip()


def _learner_parameters(params_file: str) -> dict:
    """The learner's values in ``params_file`` (for seed / run_dir when num_sims > 1)."""
    with open(params_file) as stream:
        document = yaml.safe_load(stream) or {}
    values: dict = {}
    for key, section in document.items():
        if key == "/**" or str(key).endswith("acpo_learner"):
            values.update((section or {}).get("ros__parameters", {}))
    return values


def _params_file(context: LaunchContext) -> str:
    """``params_file``, or the installed ``config/<algorithm>.yaml``; refuses an ``algorithm``
    that contradicts the file (its algorithm fields would be another algorithm's defaults)."""
    algorithm = _argument(context, "algorithm")
    params_file = _argument(context, "params_file")
    if not params_file:
        share = FindPackageShare("acpo_learner").perform(context)
        return f"{share}/config/{algorithm or 'acpo'}.yaml"
    configured = _learner_parameters(params_file).get("algorithm", "acpo")
    if algorithm and algorithm != configured:
        raise ValueError(
            f"algorithm:={algorithm}, but {params_file} configures {configured}: use "
            f"config/{algorithm}.yaml (or a copy of it) as params_file"
        )
    return params_file


def _parameters(params_file: str, overrides: dict) -> list:
    """The node's ``parameters``: the file, then the launch-argument overrides (if any)."""
    return [params_file, overrides] if overrides else [params_file]


def _graph(context: LaunchContext) -> list:
    namespace = _argument(context, "namespace").rstrip("/") or "/"
    if not namespace.startswith("/"):
        raise ValueError(f"namespace must be absolute, got {namespace!r}")
    num_sims = int(_argument(context, "num_sims"))
    if num_sims < 1:
        raise ValueError(f"num_sims must be at least 1, got {num_sims}")
    params_file = _params_file(context)
    given = {}
    for name in OVERRIDES:
        text = _argument(context, name)
        if text:
            given[name] = (
                int(text) if name in INTEGERS else float(text) if name in FLOATS else text
            )
    per_node = {node: {} for node in ("sim", "learner", "executor")}
    for name, value in given.items():
        for node in OVERRIDES[name]:
            per_node[node][name] = value
    common = {"output": "screen"}
    # The launch is the lifecycle manager of the learner and the sims (autostart off).
    managed = {"autostart": False}
    learner = LifecycleNode(
        package="acpo_learner",
        executable="learner_node",
        name="acpo_learner",
        namespace=namespace,
        parameters=_parameters(
            params_file, {**per_node["learner"], "num_sims": num_sims, **managed}
        ),
        on_exit=[Shutdown(reason="training finished")],
        **common,
    )
    if num_sims == 1:
        pairs = [(namespace, 0, per_node["sim"], per_node["executor"], [])]
    else:
        # One learner, several sims: sim i (namespace <ns>/sim_<i>) steps num_envs/num_sims
        # envs and contributes steps_per_epoch/num_sims steps to each epoch, on the shared
        # transitions topic; the learner stitches their steps into one vector.
        defaults = _learner_parameters(params_file)
        total_envs = given.get("num_envs", defaults.get("num_envs", 8))
        total_steps = given.get("steps_per_epoch", defaults.get("steps_per_epoch", 20000))
        if total_envs % num_sims or total_steps % num_sims:
            raise ValueError("num_envs and steps_per_epoch must be multiples of num_sims")
        shared = {
            "num_envs": total_envs // num_sims,
            "steps_per_epoch": total_steps // num_sims,
        }
        root = namespace.rstrip("/")
        remaps = [
            ("sim/transitions", f"{root}/sim/transitions"),
            ("learner/policy", f"{root}/learner/policy"),
        ]
        pairs = [
            (
                f"{root}/sim_{i}",
                i,
                {**per_node["sim"], **shared},
                {**per_node["executor"], "steps_per_epoch": shared["steps_per_epoch"]},
                remaps,
            )
            for i in range(num_sims)
        ]
    actions = [*_brought_up(learner), *_recorder(context, namespace, params_file, given)]
    for ns, sim_id, sim_values, executor_values, remappings in pairs:
        sim = LifecycleNode(
            package="safe_sim_bridge",
            executable="sim_node",
            name="sim_node",
            namespace=ns,
            parameters=_parameters(params_file, {**sim_values, "sim_id": sim_id, **managed}),
            remappings=remappings,
            **common,
        )
        actions += [
            *_brought_up(sim),
            Node(
                package="acpo_learner",
                executable="policy_executor",
                name="policy_executor",
                namespace=ns,
                parameters=_parameters(params_file, {**executor_values, "sim_id": sim_id}),
                remappings=remappings,
                **common,
            ),
        ]
    return actions


def _brought_up(node: LifecycleNode) -> list:
    """``node`` and what brings it up: configure once it runs, activate once configured; a
    failed configure ends the launch (as the node's own autostart would have)."""

    def change(transition: int) -> EmitEvent:
        return EmitEvent(
            event=ChangeState(
                lifecycle_node_matcher=matches_action(node), transition_id=transition
            )
        )

    def on(goal: str, entities: list) -> RegisterEventHandler:
        return RegisterEventHandler(
            OnStateTransition(
                target_lifecycle_node=node,
                start_state="configuring",
                goal_state=goal,
                entities=entities,
            )
        )

    failed = "a node failed to configure (the reason is in its log)"
    return [
        on("inactive", [change(Transition.TRANSITION_ACTIVATE)]),
        on("unconfigured", [LogInfo(msg=failed), Shutdown(reason=failed)]),
        node,
        change(Transition.TRANSITION_CONFIGURE),
    ]


def _recorder(context: LaunchContext, namespace: str, params_file: str, given: dict) -> list:
    """``record``: an ``acpo-record`` process on the namespace, or nothing."""
    value = _argument(context, "record")
    if value.lower() in ("", "false", "0", "no", "off"):
        return []
    if value.lower() in ("true", "1", "yes", "on"):
        run_dir = given.get("run_dir") or _learner_parameters(params_file).get("run_dir", "runs")
        value = f"{run_dir}/bags/{time.strftime('rosbag2_%Y_%m_%d-%H_%M_%S')}"
    return [
        Node(
            package="acpo_learner",
            executable="acpo-record",
            name="recorder",
            arguments=["--output", value, "--namespace", namespace],
            output="screen",
        )
    ]


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("namespace", default_value="/acpo", description="graph namespace"),
        DeclareLaunchArgument(
            "num_sims",
            default_value="1",
            description="sims feeding the learner; > 1: sim/executor pairs in <namespace>/sim_<i>",
        ),
        DeclareLaunchArgument(
            "algorithm",
            default_value="",
            description="algorithm (default acpo): loads config/<algorithm>.yaml",
        ),
        DeclareLaunchArgument(
            "params_file",
            default_value="",
            description="parameter YAML (default: the installed config/<algorithm>.yaml)",
        ),
        DeclareLaunchArgument("task", default_value="", description="task id (sim + learner)"),
        DeclareLaunchArgument("num_envs", default_value="", description="envs per sim"),
        DeclareLaunchArgument("seed", default_value="", description="run seed (sim + learner)"),
        DeclareLaunchArgument("run_dir", default_value="", description="learner run directory"),
        DeclareLaunchArgument(
            "steps_per_epoch", default_value="", description="env steps per epoch (all nodes)"
        ),
        DeclareLaunchArgument("total_steps", default_value="", description="learner budget"),
        DeclareLaunchArgument(
            "image_period", default_value="", description="s between sim/image frames (0: off)"
        ),
        DeclareLaunchArgument(
            "record",
            default_value="",
            description="true: record the namespace to <run_dir>/bags/; a path: that bag",
        ),
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=_graph)])
