"""The colcon workspace: package manifests, a real ``colcon build``, and no machine paths.

Pins the ROS 2 Jazzy ``ament_python`` conventions of docs/ros2.md §2.1–2.3 and the colcon
behaviour measured in ros2.md §1 row 13: format-3 manifests that catkin_pkg accepts (an invalid
maintainer e-mail makes colcon silently treat a package as plain Python), identification as
``ros.ament_python``, and the install layout ``ros2 run`` / the ament index rely on.
"""

from __future__ import annotations

import ast
import configparser
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from catkin_pkg.package import InvalidPackage, Package, parse_package, parse_package_string

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"
PACKAGES = ("acpo_msgs_py", "safe_sim_bridge", "acpo_learner", "acpo_runtime")

#: Dependencies each manifest must declare (more may be added): ros2.md §2.1 and the package
#: roles of architecture.md §1 (learner uses sim tasks and msgs; sim uses msgs; the robot-side
#: runtime uses msgs' parameter helpers and nothing of the training packages).
REQUIRED_DEPENDS: dict[str, dict[str, set[str]]] = {
    "acpo_msgs_py": {"exec": {"python3-numpy"}, "test": {"python3-pytest"}},
    "safe_sim_bridge": {
        "build": {"acpo_msgs_py"},
        "exec": {"acpo_msgs_py", "python3-numpy"},
        "test": {"python3-pytest"},
    },
    "acpo_learner": {
        "build": {"acpo_msgs_py", "safe_sim_bridge"},
        "exec": {"acpo_msgs_py", "safe_sim_bridge", "python3-numpy"},
        "test": {"python3-pytest"},
    },
    "acpo_runtime": {
        "build": {"acpo_msgs_py"},
        "exec": {"acpo_msgs_py", "python3-numpy", "rclpy", "std_msgs", "diagnostic_msgs"},
        "test": {"python3-pytest"},
    },
}

#: Console scripts that must land in ``lib/<pkg>/`` for ``ros2 run`` (ros2.md §2.2).
CONSOLE_SCRIPTS: dict[str, tuple[str, ...]] = {
    "acpo_msgs_py": (),
    "safe_sim_bridge": (),
    "acpo_learner": (
        "acpo-train",
        "acpo-eval",
        "acpo-plot",
        "acpo-export",
        "acpo-inspect",
        "acpo-record",
    ),
    "acpo_runtime": ("deploy_node",),
}

#: Per-command limit. The whole build measured ~2.5 s on our 2-core machines, so the colcon tests
#: are not marked slow.
COLCON_TIMEOUT_S = 300


def _manifest(package: str) -> Package:
    """The validated catkin_pkg model of ``src/<pkg>/package.xml``."""
    return parse_package(str(SRC / package / "package.xml"))


def _names(dependencies: list) -> set[str]:
    """Names of catkin_pkg dependency objects."""
    return {dependency.name for dependency in dependencies}


def _setup_keywords(package: str) -> dict[str, object]:
    """Literal keyword arguments of the ``setup(...)`` call in ``src/<pkg>/setup.py``."""
    tree = ast.parse((SRC / package / "setup.py").read_text())
    constants = {
        node.targets[0].id: node.value.value
        for node in tree.body
        if isinstance(node, ast.Assign)
        and isinstance(node.targets[0], ast.Name)
        and isinstance(node.value, ast.Constant)
    }
    calls = [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "setup"
    ]
    assert len(calls) == 1, f"{package}/setup.py: expected one setup() call"
    keywords: dict[str, object] = {}
    for keyword in calls[0].keywords:
        if isinstance(keyword.value, ast.Name) and keyword.value.id in constants:
            keywords[keyword.arg] = constants[keyword.value.id]
        else:
            try:
                keywords[keyword.arg] = ast.literal_eval(keyword.value)
            except ValueError:
                keywords[keyword.arg] = None  # computed (e.g. data_files with glob)
    return keywords


# --------------------------------------------------------------------------------------------
# (a) manifests


def test_workspace_has_exactly_its_packages() -> None:
    """src/ holds the packages of the architecture (:data:`PACKAGES`), each with a
    package.xml."""
    assert sorted(path.parent.name for path in SRC.glob("*/package.xml")) == sorted(PACKAGES)


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml(package: str) -> None:
    """ros2.md §2.1: catkin_pkg parses and validates the manifest (valid maintainer e-mail),
    format 3, name = directory, SPDX license, build_type ament_python, required deps present,
    and every workspace package it depends on exists in src/."""
    manifest = _manifest(package)
    assert manifest.package_format == 3
    assert manifest.name == package
    assert manifest.maintainers and all(m.email for m in manifest.maintainers)
    assert manifest.licenses == ["Apache-2.0"]
    assert manifest.get_build_type() == "ament_python"
    declared = {
        "build": _names(manifest.build_depends),
        "exec": _names(manifest.exec_depends),
        "test": _names(manifest.test_depends),
    }
    for kind, required in REQUIRED_DEPENDS[package].items():
        assert required <= declared[kind], (
            f"{package}: missing {kind} deps {required - declared[kind]}"
        )
    internal = (declared["build"] | declared["exec"]) & set(os.listdir(SRC))
    for dependency in internal:
        assert (SRC / dependency / "package.xml").is_file()


def test_invalid_maintainer_email_is_rejected() -> None:
    """The check above has teeth: catkin_pkg rejects the e-mail ``a@b.c`` (ros2.md §2.1)."""
    text = (SRC / "acpo_msgs_py" / "package.xml").read_text()
    assert 'email="maintainers@acpo-stack.org"' in text
    with pytest.raises(InvalidPackage):
        parse_package_string(text.replace("maintainers@acpo-stack.org", "a@b.c"))


@pytest.mark.parametrize("package", PACKAGES)
def test_setup_files_agree_with_manifest(package: str) -> None:
    """ros2.md §2.2: setup.py name, version, license, description and maintainer e-mail equal
    package.xml's; the empty ament marker ``resource/<pkg>`` exists; setup.cfg puts scripts
    in ``$base/lib/<pkg>`` (where ``ros2 run`` looks)."""
    manifest = _manifest(package)
    keywords = _setup_keywords(package)
    assert keywords["name"] == manifest.name
    assert keywords["version"] == manifest.version
    assert keywords["license"] == manifest.licenses[0]
    assert keywords["description"] == manifest.description
    assert keywords["maintainer_email"] == manifest.maintainers[0].email
    marker = SRC / package / "resource" / package
    assert marker.is_file() and marker.stat().st_size == 0
    config = configparser.ConfigParser(interpolation=None)
    config.read(SRC / package / "setup.cfg")
    assert config["develop"]["script_dir"] == f"$base/lib/{package}"
    assert config["install"]["install_scripts"] == f"$base/lib/{package}"


# --------------------------------------------------------------------------------------------
# (b) colcon build


def _colcon() -> list[str]:
    """The colcon of this interpreter's environment (the venv), else the one on PATH."""
    beside = Path(sys.executable).with_name("colcon")
    found = str(beside) if beside.is_file() else shutil.which("colcon")
    if found is None:
        pytest.fail("colcon not found: install requirements-colcon.txt (make install)")
    return [found]


def _run_colcon(workspace: Path, *args: str) -> str:
    """stdout of ``colcon <args> --base-paths src`` run in ``workspace``; fails on error."""
    env = {
        key: value
        for key, value in os.environ.items()
        if key not in {"AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "COLCON_DEFAULTS_FILE"}
    }
    env["COLCON_HOME"] = str(workspace / ".colcon_home")  # no user-level metas or defaults
    result = subprocess.run(
        [*_colcon(), *args, "--base-paths", "src"],
        cwd=workspace,
        env=env,
        capture_output=True,
        text=True,
        timeout=COLCON_TIMEOUT_S,
        check=False,
    )
    assert result.returncode == 0, f"colcon {args[0]} failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of src/ and colcon.meta, as a user would check them out, built with colcon."""
    root = tmp_path_factory.mktemp("colcon_ws")
    shutil.copytree(
        SRC,
        root / "src",
        ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "build", "*.pyc"),
    )
    shutil.copy2(REPO / "colcon.meta", root / "colcon.meta")
    _run_colcon(root, "build")
    return root


def test_colcon_identifies_ament_python(workspace: Path) -> None:
    """ros2.md §1 row 13: colcon lists every package as ``ros.ament_python`` (a manifest
    catkin_pkg rejects would show up as plain ``python``)."""
    listed = {}
    for line in _run_colcon(workspace, "list").splitlines():
        name, _path, kind = line.split("\t")
        listed[name] = kind
    assert listed == dict.fromkeys(PACKAGES, "(ros.ament_python)")


def _colcon_info(workspace: Path) -> dict[str, dict[str, set[str]]]:
    """``colcon info``'s dependency lists: package -> {"build"|"run"|"test": names}."""
    info: dict[str, dict[str, set[str]]] = {}
    package = None
    for line in _run_colcon(workspace, "info").splitlines():
        stripped = line.strip()
        if stripped.startswith("name:"):
            package = stripped.split(":", 1)[1].strip()
            info[package] = {}
        elif package and stripped.split(":", 1)[0] in {"build", "run", "test"}:
            kind, names = stripped.split(":", 1)
            info[package][kind] = set(names.split())
    return info


def test_colcon_meta_adds_no_phantom_dependencies(workspace: Path) -> None:
    """ros2.md §2.3: colcon.meta may add dependency edges; every dependency colcon ends up with
    must be a real package or rosdep key declared in package.xml (a colcon.meta typo such as a
    dict under ``dependencies`` adds its keys, e.g. a package named "run")."""
    info = _colcon_info(workspace)
    assert set(info) == set(PACKAGES)
    for package in PACKAGES:
        manifest = _manifest(package)
        declared = (
            _names(manifest.build_depends)
            | _names(manifest.exec_depends)
            | _names(manifest.test_depends)
            | _names(manifest.build_export_depends)
        )
        for kind, names in info[package].items():
            assert names <= declared, f"{package} {kind}: undeclared {names - declared}"


@pytest.mark.parametrize("package", PACKAGES)
def test_colcon_install_layout(workspace: Path, package: str) -> None:
    """ros2.md §1 row 13, §2.2: colcon installs ``lib/<pkg>/<console script>`` (executable),
    the ament index marker, ``share/<pkg>/package.xml`` (identical), exactly the source's
    ``config/*.yaml`` and ``launch/*.launch.py``, and every module of the package (a subpackage
    without ``__init__.py`` would be missed by find_packages)."""
    prefix = workspace / "install" / package
    for script in CONSOLE_SCRIPTS[package]:
        path = prefix / "lib" / package / script
        assert path.is_file() and os.access(path, os.X_OK), f"missing {path}"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / package).is_file()
    source = workspace / "src" / package
    share = prefix / "share" / package
    assert (share / "package.xml").read_bytes() == (source / "package.xml").read_bytes()
    for folder, pattern in (("config", "*.yaml"), ("launch", "*.launch.py")):
        wanted = sorted(p.name for p in (source / folder).glob(pattern))
        installed = sorted(p.name for p in (share / folder).glob("*")) if wanted else []
        assert installed == wanted, f"share/{package}/{folder}"
    site_packages = list(prefix.glob("lib/python3*/site-packages"))
    assert len(site_packages) == 1
    modules = sorted(str(p.relative_to(source)) for p in (source / package).rglob("*.py"))
    installed_modules = sorted(
        str(p.relative_to(site_packages[0])) for p in (site_packages[0] / package).rglob("*.py")
    )
    missing = sorted(set(modules) - set(installed_modules))
    assert not missing, f"not installed (a folder without __init__.py?): {missing}"
    assert installed_modules == modules


# --------------------------------------------------------------------------------------------
# (c) no machine paths


def test_no_tracked_file_holds_an_absolute_path_of_this_machine() -> None:
    """No tracked file names this machine's checkout or home (the two roots are spelled in
    pieces here so that this file does not match itself)."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    listed = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True
    ).stdout
    needles = [b"/" + root + b"/" for root in (b"work", b"root")]
    offenders = []
    for name in filter(None, listed.split(b"\0")):
        path = REPO / os.fsdecode(name)
        if not path.is_file():
            continue  # deleted in the working tree
        for number, line in enumerate(path.read_bytes().splitlines(), start=1):
            if any(needle in line for needle in needles):
                offenders.append(f"{os.fsdecode(name)}:{number}")
    assert not offenders, f"absolute paths in tracked files: {offenders[:20]}"
