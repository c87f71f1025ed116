"""The three-process graph as subprocesses, for fault injection (tests/ros/test_faults.py and
the soak script ``tests/ros/soak.py``).

Each node runs its console script in a new session (its own process group, so the test kills
exactly what it started). As root the nodes share one private network namespace, entered with
``nsenter`` (a holder process keeps it alive); otherwise they rely on
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the graph's own ``ROS_DOMAIN_ID``. Every wait
has a deadline and fails saying what it waited for.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent
SCRIPTS = {"sim": "sim_node", "executor": "policy_executor", "learner": "learner_node"}


def role(name: str) -> str:
    """``sim_2`` -> ``sim``: the node a process name runs (several sims: ``sim_i``,
    ``executor_i``)."""
    return name.split("_")[0]


def _private_network() -> subprocess.Popen | None:
    """A process holding a fresh network namespace with ``lo`` up (root only), or None."""
    if os.geteuid() != 0 or not (shutil.which("unshare") and shutil.which("nsenter")):
        return None
    holder = subprocess.Popen(
        ["unshare", "-n", "bash", "-c", "ip link set lo up && echo up && exec sleep 100000"],
        stdout=subprocess.PIPE,
        start_new_session=True,
    )
    if holder.stdout.readline().strip() != b"up":
        holder.kill()
        holder.wait()
        return None
    return holder


class Graph:
    """sim_node, policy_executor and learner_node with the given ROS parameters, keyed by
    process name: ``learner``, and ``sim``/``executor`` or, for several sims, ``sim_i``/
    ``executor_i`` (their extra ROS arguments, e.g. namespace and remaps, in ``ros_args``)."""

    def __init__(
        self,
        workdir: Path,
        domain_id: int,
        params: dict[str, dict[str, Any]],
        ros_args: dict[str, list[str]] | None = None,
    ) -> None:
        self.workdir, self.params = workdir, params
        self.ros_args = ros_args or {}
        self.env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id)}
        self.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.procs: dict[str, subprocess.Popen] = {}
        self.starts: dict[str, list[float]] = {name: [] for name in params}
        self.holder = _private_network()
        self.run_dir = Path(params["learner"]["run_dir"])

    def log(self, name: str) -> Path:
        return self.workdir / f"{name}.log"

    def text(self, name: str) -> str:
        path = self.log(name)
        return path.read_text(errors="replace") if path.exists() else ""

    def start(self, name: str, **extra: Any) -> None:
        values = {**self.params[name], **extra}
        args = [str(BIN / SCRIPTS[role(name)]), "--ros-args", *self.ros_args.get(name, [])]
        for key, value in values.items():
            args += ["-p", f"{key}:={value}"]
        if self.holder is not None:
            args = ["nsenter", "-t", str(self.holder.pid), "-n", *args]
        out = self.log(name).open("a")
        out.write(f"\n=== start {time.time():.3f}\n")
        out.flush()
        self.procs[name] = subprocess.Popen(
            args, stdout=out, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )
        self.starts[name].append(time.time())

    def start_all(self) -> None:
        for name in sorted(self.params, key=lambda n: role(n) != "learner"):
            self.start(name)

    def signal(self, name: str, sig: int) -> None:
        os.killpg(self.procs[name].pid, sig)

    def kill(self, name: str) -> None:
        self.signal(name, signal.SIGKILL)
        self.procs[name].wait(timeout=30)

    def pause(self, name: str, seconds: float) -> None:
        self.signal(name, signal.SIGSTOP)
        time.sleep(seconds)
        self.signal(name, signal.SIGCONT)

    def epochs(self) -> int:
        path = self.run_dir / "metrics.jsonl"
        return len(path.read_text().splitlines()) if path.exists() else 0

    def metrics(self) -> list[dict[str, Any]]:
        path = self.run_dir / "metrics.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> float:
        """Poll ``predicate`` until true (returns when, ``time.time()``) or fail naming it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return time.time()
            time.sleep(0.05)
        raise AssertionError(f"waited {timeout:.0f} s for {what}\n{self.tails()}")

    def wait_for_log(self, name: str, text: str, timeout: float, after: int = 0) -> float:
        """Wait until ``name``'s log holds ``text`` beyond character ``after``."""
        return self.wait_for(
            lambda: text in self.text(name)[after:], timeout, f"{text!r} in {name}'s log"
        )

    def finish(self, timeout: float) -> int:
        """Wait for the learner to exit (training done); stop the others; its exit code."""
        proc = self.procs["learner"]
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        if proc.poll() is None:
            raise AssertionError(f"training did not finish in {timeout:.0f} s\n{self.tails()}")
        return proc.returncode

    def tails(self, chars: int = 3000) -> str:
        return "\n".join(f"--- {n}.log\n{self.text(n)[-chars:]}" for n in self.params)

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGCONT)
                    os.killpg(proc.pid, signal.SIGINT)
                    proc.wait(timeout=20)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=10)
        if self.holder is not None:
            os.killpg(self.holder.pid, signal.SIGKILL)
            self.holder.wait(timeout=10)

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
