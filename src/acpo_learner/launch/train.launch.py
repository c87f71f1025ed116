"""Train with the three-process graph: ``ros2 launch acpo_learner train.launch.py [arg:=value]``.

Starts the learner (``learner_node``, node ``acpo_learner``) and, for each sim, a ``sim_node``
(safe_sim_bridge) + ``policy_executor`` pair. Parameters come from ``params_file`` (default: the
installed ``config/train.yaml``, generated from the config defaults); the launch arguments
below override it, each for every node that shares that value (task, num_envs and seed for the
sim and the learner; steps_per_epoch for all three), so the nodes always agree.

Arguments (an empty value keeps what ``params_file`` says):
  namespace        namespace of the graph (default /acpo)
  num_sims         number of independent training graphs (default 1, see below)
  params_file      parameter YAML (keys ``/**/sim_node``, ``/**/acpo_learner``,
                   ``/**/policy_executor``)
  task, num_envs, seed, run_dir, steps_per_epoch, total_steps

num_sims: the learner currently trains from sim_id 0 only. Aggregating several sims into one
learner is not implemented yet: a learner counts chunks of any other sim id as
``chunks_wrong_sim`` and never trains on them. So ``num_sims:=1`` (the default) puts the learner,
sim and executor together in ``<namespace>``, while ``num_sims:=K`` > 1 starts K separate,
complete trios, one per namespace ``<namespace>/sim_<i>``, each with its own learner, sim_id 0,
seed ``seed + i`` and run directory ``<run_dir>/sim_<i>`` (K independent seeds of one run).

The launch shuts down when every learner has exited (``total_steps`` trained); Ctrl-C stops all
nodes, and each learner leaves a checkpoint of its last completed epoch in its run directory.
"""

from __future__ import annotations

import yaml
from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

#: Launch arguments that override a parameter, and the nodes that take it.
OVERRIDES = {
    "task": ("sim", "learner"),
    "num_envs": ("sim", "learner"),
    "seed": ("sim", "learner"),
    "steps_per_epoch": ("sim", "learner", "executor"),
    "total_steps": ("learner",),
    "run_dir": ("learner",),
}
INTEGERS = ("num_envs", "seed", "steps_per_epoch", "total_steps")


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
    params_file = _argument(context, "params_file")
    given = {}
    for name in OVERRIDES:
        text = _argument(context, name)
        if text:
            given[name] = int(text) if name in INTEGERS else text

    remaining = [num_sims]

    def learner_exited(event, context):  # the launch ends with the last learner
        remaining[0] -= 1
        return [Shutdown(reason="training finished")] if remaining[0] == 0 else None

    if num_sims > 1:
        defaults = _learner_parameters(params_file)
        base_seed = given.get("seed", defaults.get("seed", 0))
        base_run_dir = given.get("run_dir", defaults.get("run_dir", "runs/default"))

    actions = []
    for i in range(num_sims):
        values = dict(given)
        ns = namespace
        if num_sims > 1:
            ns = f"{namespace.rstrip('/')}/sim_{i}"
            values.update(seed=base_seed + i, run_dir=f"{base_run_dir}/sim_{i}")
        per_node = {node: {} for node in ("sim", "learner", "executor")}
        for name, value in values.items():
            for node in OVERRIDES[name]:
                per_node[node][name] = value
        # Every trio has its own learner, which trains only from sim_id 0.
        per_node["sim"]["sim_id"] = 0
        common = {"namespace": ns, "output": "screen"}
        actions += [
            Node(
                package="acpo_learner",
                executable="learner_node",
                name="acpo_learner",
                parameters=_parameters(params_file, per_node["learner"]),
                on_exit=learner_exited,
                **common,
            ),
            Node(
                package="safe_sim_bridge",
                executable="sim_node",
                name="sim_node",
                parameters=_parameters(params_file, per_node["sim"]),
                **common,
            ),
            Node(
                package="acpo_learner",
                executable="policy_executor",
                name="policy_executor",
                parameters=_parameters(params_file, per_node["executor"]),
                **common,
            ),
        ]
    return actions


def generate_launch_description() -> LaunchDescription:
    default_params = PathJoinSubstitution(
        [FindPackageShare("acpo_learner"), "config", "train.yaml"]
    )
    arguments = [
        DeclareLaunchArgument("namespace", default_value="/acpo", description="graph namespace"),
        DeclareLaunchArgument(
            "num_sims",
            default_value="1",
            description="independent trios; > 1: one per <namespace>/sim_<i>, own learner each",
        ),
        DeclareLaunchArgument(
            "params_file", default_value=default_params, description="parameter YAML"
        ),
        DeclareLaunchArgument("task", default_value="", description="task id (sim + learner)"),
        DeclareLaunchArgument("num_envs", default_value="", description="envs per sim"),
        DeclareLaunchArgument("seed", default_value="", description="run seed (sim + learner)"),
        DeclareLaunchArgument("run_dir", default_value="", description="learner run directory"),
        DeclareLaunchArgument(
            "steps_per_epoch", default_value="", description="env steps per epoch (all nodes)"
        ),
        DeclareLaunchArgument("total_steps", default_value="", description="learner budget"),
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=_graph)])
