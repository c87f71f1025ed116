"""``train.launch.py`` and the Jazzy CI workflow, checked without ``launch`` (not installable
here, docs/ros2.md): the launch file compiles, defines ``generate_launch_description``, starts
executables that ``setup.py`` really installs under the node names the parameter file is keyed
by, declares the documented arguments, and overrides only parameters its nodes have; the
workflow parses and runs the Jazzy build, tests and ``ros2 launch`` smoke check.
"""

from __future__ import annotations

import ast
import json
import py_compile
import re
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"
LAUNCH = SRC / "acpo_learner" / "launch" / "train.launch.py"
CONFIG = SRC / "acpo_learner" / "config"
PARAMS = CONFIG / "acpo.yaml"
WORKFLOW = REPO / ".github" / "workflows" / "jazzy.yml"
#: launch file node role -> (package, executable, node name, params-file key)
ROLES = {
    "learner": ("acpo_learner", "learner_node", "acpo_learner", "/**/acpo_learner"),
    "sim": ("safe_sim_bridge", "sim_node", "sim_node", "/**/sim_node"),
    "executor": ("acpo_learner", "policy_executor", "policy_executor", "/**/policy_executor"),
}
PACKAGES = ("acpo_msgs_py", "safe_sim_bridge", "acpo_learner")
ARGUMENTS = (
    "namespace",
    "num_sims",
    "algorithm",
    "params_file",
    "task",
    "num_envs",
    "seed",
    "run_dir",
    "image_period",
    "record",
)


def tree() -> ast.Module:
    return ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))


def calls(module: ast.AST, name: str) -> list[ast.Call]:
    """Calls of ``name(...)`` (a plain name or an attribute ending in it)."""
    found = []
    for node in ast.walk(module):
        if isinstance(node, ast.Call):
            func = node.func
            called = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
            if called == name:
                found.append(node)
    return found


def keyword(call: ast.Call, name: str) -> object:
    for kw in call.keywords:
        if kw.arg == name:
            return ast.literal_eval(kw.value) if isinstance(kw.value, ast.Constant) else kw.value
    return None


def console_scripts(package: str) -> set[str]:
    """Script names of ``entry_points['console_scripts']`` in ``src/<package>/setup.py``."""
    module = ast.parse((SRC / package / "setup.py").read_text())
    (setup,) = calls(module, "setup")
    entry_points = ast.literal_eval(keyword(setup, "entry_points"))
    return {line.split("=")[0].strip() for line in entry_points["console_scripts"]}


def test_launch_file_compiles(tmp_path: Path) -> None:
    py_compile.compile(str(LAUNCH), cfile=str(tmp_path / "train.pyc"), doraise=True)


def test_defines_generate_launch_description() -> None:
    functions = {n.name: n for n in tree().body if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in functions
    assert not functions["generate_launch_description"].args.args
    assert calls(tree(), "OpaqueFunction"), "num_sims must be read in an OpaqueFunction"


def test_nodes_are_installed_executables_under_the_parameter_file_names() -> None:
    """Every ``Node(package=..., executable=...)`` is a console script of that package's
    setup.py, and the name of each training node is one the parameter file has a section for
    (the recorder, ``record:=...``, takes no parameters)."""
    nodes = calls(tree(), "Node") + calls(tree(), "LifecycleNode")
    started = {
        (keyword(n, "package"), keyword(n, "executable"), keyword(n, "name")) for n in nodes
    }
    recorder = ("acpo_learner", "acpo-record", "recorder")
    assert started == {role[:3] for role in ROLES.values()} | {recorder}
    for package, executable, _name in started:
        assert executable in console_scripts(package), f"{package} has no {executable}"
    keys = set(yaml.safe_load(PARAMS.read_text()))
    assert {role[3] for role in ROLES.values()} <= keys
    for node in nodes:
        if keyword(node, "name") != "recorder":
            assert keyword(node, "parameters") is not None


def test_declares_the_documented_arguments() -> None:
    declared = {}
    for call in calls(tree(), "DeclareLaunchArgument"):
        name = ast.literal_eval(call.args[0])
        declared[name] = keyword(call, "default_value")
    assert set(ARGUMENTS) <= set(declared)
    assert declared["namespace"] == "/acpo"
    assert declared["num_sims"] == "1"
    for name in ("task", "num_envs", "seed", "run_dir", "algorithm", "params_file", "record"):
        assert declared[name] == "", f"{name}: empty default keeps the params_file value"


def test_overrides_name_parameters_of_the_nodes_that_get_them() -> None:
    """The launch file's OVERRIDES table: each argument goes to nodes whose params-file section
    has that parameter, and a shared value goes to every node that has it (so they agree)."""
    (assign,) = [
        n
        for n in tree().body
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", None) == "OVERRIDES"
    ]
    overrides = ast.literal_eval(assign.value)
    sections = {
        role: set(yaml.safe_load(PARAMS.read_text())[spec[3]]["ros__parameters"])
        for role, spec in ROLES.items()
    }
    for name, roles in overrides.items():
        assert set(roles) == {role for role, keys in sections.items() if name in keys}, name


def load_with_stub_launch(monkeypatch):
    """Import the launch file against minimal stand-ins for ``launch``/``launch_ros`` that
    record what it builds (the real packages are not installable here)."""
    import importlib.util
    import sys
    import types

    class Recorded:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class Node(Recorded):
        pass

    class LifecycleNode(Node):
        pass

    class Matcher:  # launch.events.matches_action(action): which action an event is for
        def __init__(self, action):
            self.action = action

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]

    class FindPackageShare:  # the source tree's acpo_learner stands in for the install
        def __init__(self, package):
            assert package == "acpo_learner"

        def perform(self, context):
            return str(CONFIG.parent)

    stubs = {
        "launch": {"LaunchContext": dict, "LaunchDescription": Recorded},
        "launch.actions": {
            name: Recorded
            for name in (
                "DeclareLaunchArgument",
                "EmitEvent",
                "LogInfo",
                "OpaqueFunction",
                "RegisterEventHandler",
                "Shutdown",
            )
        },
        "launch.events": {"matches_action": Matcher},
        "launch.substitutions": {
            "LaunchConfiguration": LaunchConfiguration,
        },
        "launch_ros.actions": {"Node": Node, "LifecycleNode": LifecycleNode},
        "launch_ros.event_handlers": {"OnStateTransition": Recorded},
        "launch_ros.events.lifecycle": {"ChangeState": Recorded},
        "launch_ros.substitutions": {"FindPackageShare": FindPackageShare},
    }
    for name, attrs in {"launch_ros": {}, "launch_ros.events": {}, **stubs}.items():
        module = types.ModuleType(name)
        module.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("train_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def launched(monkeypatch, **arguments) -> tuple[Any, list]:
    """(the stubbed launch module, every action ``_graph`` returns)."""
    module = load_with_stub_launch(monkeypatch)
    context = {name: "" for name in module.OVERRIDES}
    context.update(namespace="/acpo", num_sims="1", algorithm="", params_file="", record="")
    context.update({k: str(v) for k, v in arguments.items()})
    return module, module._graph(context)


def graph(monkeypatch, **arguments) -> list:
    """The processes ``_graph`` starts (its Node and LifecycleNode actions), in order."""
    module, actions = launched(monkeypatch, **arguments)
    return [a for a in actions if isinstance(a, module.Node)]


def test_one_sim_puts_the_three_nodes_in_the_namespace(monkeypatch) -> None:
    nodes = [n.kwargs for n in graph(monkeypatch, task="SafetyPointGoal1-v0")]
    assert [(n["name"], n["namespace"]) for n in nodes] == [
        ("acpo_learner", "/acpo"),
        ("sim_node", "/acpo"),
        ("policy_executor", "/acpo"),
    ]
    learner, sim, _ = nodes
    assert learner["parameters"][1]["task"] == sim["parameters"][1]["task"]
    assert learner["parameters"][1]["num_sims"] == 1 and sim["parameters"][1]["sim_id"] == 0
    assert learner["parameters"][1]["autostart"] is False  # the launch brings them up
    assert sim["parameters"][1]["autostart"] is False


def test_several_sims_feed_one_learner_over_remapped_topics(monkeypatch) -> None:
    nodes = [n.kwargs for n in graph(monkeypatch, num_sims=2, num_envs=8, steps_per_epoch=2000)]
    learner, *pairs = nodes
    assert learner["namespace"] == "/acpo"
    assert learner["parameters"][1] == {
        "num_envs": 8,
        "steps_per_epoch": 2000,
        "num_sims": 2,
        "autostart": False,
    }
    assert [(n["name"], n["namespace"]) for n in pairs] == [
        ("sim_node", "/acpo/sim_0"),
        ("policy_executor", "/acpo/sim_0"),
        ("sim_node", "/acpo/sim_1"),
        ("policy_executor", "/acpo/sim_1"),
    ]
    for i, (sim, executor) in enumerate(zip(pairs[::2], pairs[1::2], strict=True)):
        assert sim["parameters"][1] == {
            "num_envs": 4,
            "steps_per_epoch": 1000,
            "sim_id": i,
            "autostart": False,
        }
        assert executor["parameters"][1] == {"steps_per_epoch": 1000, "sim_id": i}
        remaps = dict(sim["remappings"])
        assert remaps == {
            "sim/transitions": "/acpo/sim/transitions",
            "learner/policy": "/acpo/learner/policy",
        }
        assert dict(executor["remappings"])["learner/policy"] == "/acpo/learner/policy"
    with pytest.raises(ValueError, match="multiples"):
        graph(monkeypatch, num_sims=3, num_envs=8)


@pytest.mark.parametrize("algorithm", ["", "acpo", "cpo", "ppo_lag"])
def test_algorithm_picks_its_own_parameter_file(monkeypatch, algorithm) -> None:
    """``algorithm:=cpo`` loads config/cpo.yaml, whose learner section is CPO's defaults (not
    ACPO's update_iters 40 or critic_lr 3e-4); no argument is ACPO's file."""
    nodes = [n.kwargs for n in graph(monkeypatch, algorithm=algorithm)]
    expected = CONFIG / f"{algorithm or 'acpo'}.yaml"
    for node in nodes:
        assert node["parameters"][0] == str(expected)
    learner = yaml.safe_load(expected.read_text())["/**/acpo_learner"]["ros__parameters"]
    assert learner["algorithm"] == (algorithm or "acpo")


def test_an_algorithm_that_contradicts_the_params_file_is_refused(monkeypatch) -> None:
    with pytest.raises(ValueError, match="configures acpo"):
        graph(monkeypatch, algorithm="cpo", params_file=str(PARAMS))
    nodes = graph(monkeypatch, algorithm="cpo", params_file=str(CONFIG / "cpo.yaml"))
    assert nodes[0].kwargs["parameters"][0] == str(CONFIG / "cpo.yaml")


# --------------------------------------------------------------------------------------------
# the Jazzy workflow


@pytest.fixture(scope="module")
def workflow() -> dict:
    return yaml.safe_load(WORKFLOW.read_text())


def steps(workflow: dict) -> list[dict]:
    return [step for job in workflow["jobs"].values() for step in job["steps"]]


def uses(workflow: dict, action: str) -> dict:
    (step,) = [s for s in steps(workflow) if s.get("uses", "").startswith(action + "@")]
    return step


def test_workflow_parses_and_targets_jazzy(workflow: dict) -> None:
    triggers = workflow.get("on", workflow.get(True))  # YAML 1.1 reads a bare `on` as True
    assert triggers and "pull_request" in triggers
    setup = uses(workflow, "ros-tooling/setup-ros")
    assert setup["uses"].endswith("@v0.7")
    assert setup["with"]["required-ros-distributions"] == "jazzy"
    ci = uses(workflow, "ros-tooling/action-ros-ci")
    assert ci["uses"].endswith("@v0.4")
    assert ci["with"]["target-ros2-distro"] == "jazzy"
    assert ci["with"]["package-name"].split() == list(PACKAGES)
    assert ci["with"]["vcs-repo-file-url"] == ""
    assert "pytest-args" in json.loads(ci["with"]["colcon-defaults"])["test"]
    assert workflow["env"]["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert str(workflow["env"]["ROS_DOMAIN_ID"]).isdigit()


def test_workflow_installs_requirements_and_smoke_tests_the_launch(workflow: dict) -> None:
    scripts = "\n".join(step.get("run", "") for step in steps(workflow))
    assert "-r requirements.txt" in scripts
    assert "--extra-index-url https://download.pytorch.org/whl/cpu" in scripts
    assert "requirements-ros.txt" not in scripts  # Jazzy's own rclpy, not the PyPI wheels
    (launch,) = re.findall(r"ros2 launch acpo_learner train\.launch\.py([^&]*)&", scripts)
    declared = {ast.literal_eval(c.args[0]) for c in calls(tree(), "DeclareLaunchArgument")}
    given = set(re.findall(r"(\w+):=", launch))
    assert given and given <= declared, given - declared
    for command in (
        "ros2 topic list",
        "ros2 topic hz /acpo/sim/observation",
        "ros2 topic echo --once /acpo/learner/metrics",
        "ros2 lifecycle get /acpo/acpo_learner",
        "kill -INT",
        "checkpoints/latest.json",
    ):
        assert command in scripts, command


def test_image_period_reaches_every_sim_as_a_float(monkeypatch) -> None:
    nodes = [n.kwargs for n in graph(monkeypatch, num_sims=2, image_period="0.5")]
    sims = [n for n in nodes if n["name"] == "sim_node"]
    assert len(sims) == 2 and all(n["parameters"][1]["image_period"] == 0.5 for n in sims)
    assert all("image_period" not in n["parameters"][1] for n in nodes if n not in sims)


@pytest.mark.parametrize("value", ["", "false"])
def test_no_recorder_unless_asked(monkeypatch, value) -> None:
    nodes = [n.kwargs for n in graph(monkeypatch, record=value)]
    assert [n["name"] for n in nodes] == ["acpo_learner", "sim_node", "policy_executor"]


def test_record_true_runs_acpo_record_into_the_run_directory(monkeypatch) -> None:
    nodes = [n.kwargs for n in graph(monkeypatch, record="true", run_dir="runs/hc", num_sims=2)]
    (recorder,) = [n for n in nodes if n["name"] == "recorder"]
    assert recorder["package"] == "acpo_learner"
    assert recorder["executable"] in console_scripts("acpo_learner")
    output, namespace = recorder["arguments"][1], recorder["arguments"][3]
    assert recorder["arguments"][0::2] == ["--output", "--namespace"]
    assert re.fullmatch(r"runs/hc/bags/rosbag2_\d{4}_\d\d_\d\d-\d\d_\d\d_\d\d", output)
    assert namespace == "/acpo"  # the root: the sims' sub-namespaces are recorded too
    # Without run_dir: the params file's.
    nodes = [n.kwargs for n in graph(monkeypatch, record="true")]
    (recorder,) = [n for n in nodes if n["name"] == "recorder"]
    assert recorder["arguments"][1].startswith("runs/default/bags/rosbag2_")
    nodes = [n.kwargs for n in graph(monkeypatch, record="my/bag")]
    (recorder,) = [n for n in nodes if n["name"] == "recorder"]
    assert recorder["arguments"][1] == "my/bag"


def test_the_launch_is_the_lifecycle_manager_of_the_learner_and_the_sims(monkeypatch) -> None:
    """Each lifecycle node is started with a configure event for it, an activate event once it
    has gone configuring -> inactive, and a shutdown if it went configuring -> unconfigured
    (a failed configure); the executors are plain nodes."""
    from lifecycle_msgs.msg import Transition

    module, actions = launched(monkeypatch, num_sims=2)
    lifecycle = [a for a in actions if isinstance(a, module.LifecycleNode)]
    assert [(n.kwargs["name"], n.kwargs["namespace"]) for n in lifecycle] == [
        ("acpo_learner", "/acpo"),
        ("sim_node", "/acpo/sim_0"),
        ("sim_node", "/acpo/sim_1"),
    ]
    emitted = [a.kwargs["event"] for a in actions if "event" in a.kwargs]
    handlers = [
        a.args[0].kwargs
        for a in actions
        if a.args and "target_lifecycle_node" in getattr(a.args[0], "kwargs", {})
    ]
    for node in lifecycle:
        configure = [
            e.kwargs["transition_id"]
            for e in emitted
            if e.kwargs["lifecycle_node_matcher"].action is node
        ]
        assert configure == [Transition.TRANSITION_CONFIGURE]
        mine = {h["goal_state"]: h for h in handlers if h["target_lifecycle_node"] is node}
        assert set(mine) == {"inactive", "unconfigured"}
        assert all(h["start_state"] == "configuring" for h in mine.values())
        (activate,) = mine["inactive"]["entities"]
        assert activate.kwargs["event"].kwargs["transition_id"] == Transition.TRANSITION_ACTIVATE
        assert activate.kwargs["event"].kwargs["lifecycle_node_matcher"].action is node
        assert any("reason" in e.kwargs for e in mine["unconfigured"]["entities"])  # Shutdown
        # The node comes after its handlers and before its configure event.
        at = actions.index(node)
        assert actions[at + 1].kwargs["event"].kwargs["transition_id"] == (
            Transition.TRANSITION_CONFIGURE
        )
    executors = [a for a in actions if isinstance(a, module.Node) and a not in lifecycle]
    assert {n.kwargs["name"] for n in executors} == {"policy_executor"}
