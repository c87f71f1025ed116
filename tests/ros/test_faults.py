"""Issue 13's fault matrix on the three-process graph (docs/protocol.md).

Each test runs sim_node, policy_executor and learner_node as separate processes (the console
scripts), injects one fault, and checks that the run completes with exactly the metrics and
final tensors of the offline runner (same seed and configuration), and that the logs say what
was recovered. Small config: 2 HalfCheetah envs, 4 epochs of 500 vector steps in chunks of
50, so a fault lands in the middle of an epoch. Every wait has a deadline (and says what it
waited for); nothing asserts on speed. The restart-to-progress times are printed (``-s``).
"""

from __future__ import annotations

import random
import signal
import time

import pytest
from graph_processes import Graph
from test_graph import assert_same_run

from acpo_learner.algos import ACPOConfig
from acpo_learner.runner import RunConfig, train

TASK = "SafetyHalfCheetahVelocity-v1"
SHARED = {"task": TASK, "num_envs": 2, "seed": 7, "steps_per_epoch": 1000}
ALGO = {"total_steps": 4000, "update_iters": 2, "batch_size": 250}
PEER_TIMEOUT = 1.5  # short, so that a pause is reported by the watchdogs
PAUSE = 6.0  # longer than an epoch's remainder + PEER_TIMEOUT, even on a loaded machine
#: Who waits for a paused node, and what its log then says.
WAITER = {
    "sim": ("executor", "for an observation from the sim"),
    "executor": ("sim", "from the executor"),
    "learner": ("sim", "from the learner"),
}
WAIT = 240.0  # generous deadlines: the machine may be loaded


def graph_params(run_dir) -> dict:
    timing = {"peer_timeout": PEER_TIMEOUT}
    return {
        "sim": {**SHARED, "chunk_steps": 50, **timing},
        "executor": {"steps_per_epoch": SHARED["steps_per_epoch"], **timing},
        "learner": {
            **SHARED,
            **ALGO,
            **timing,
            "run_dir": run_dir,
            "tensorboard": "false",
            "resume": "false",
        },
    }


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("offline")
    run = RunConfig(
        task=TASK,
        num_envs=SHARED["num_envs"],
        seed=SHARED["seed"],
        run_dir=str(run_dir),
        progress=False,
        tensorboard=False,
    )
    records = train(run, ACPOConfig(steps_per_epoch=SHARED["steps_per_epoch"], **ALGO))
    return records, run_dir


_DOMAINS = iter(random.Random().sample(range(101, 200), 40))


@pytest.fixture
def graph(tmp_path):
    with Graph(tmp_path, next(_DOMAINS), graph_params(tmp_path / "run")) as g:
        yield g


def _mid_epoch(graph: Graph, epoch: int) -> None:
    """Wait until the sim is into ``epoch`` (a chunk or two in). An epoch here is 10 chunks
    and takes ~0.4 s on a quiet machine (longer on a loaded one), so the wait stays well
    below that: a 0.4 s wait let the epoch finish before the kill."""
    graph.wait_for_log("sim", f"epoch {epoch}, attempt", WAIT)
    time.sleep(0.1)


def _finish_and_compare(graph: Graph, offline) -> list[dict]:
    assert graph.finish(WAIT) == 0, graph.tails()
    records, offline_dir = offline
    got = graph.metrics()
    assert_same_run(records, got, offline_dir, graph.run_dir)
    logs = "".join(graph.text(n) for n in ("sim", "executor", "learner"))
    assert "Traceback" not in logs, graph.tails()
    return got


def _moving_again(graph: Graph, restarted: str, after: int) -> float:
    """Seconds from ``restarted``'s (last) start to the sim starting an epoch again."""
    when = graph.wait_for_log("sim", ", attempt ", WAIT, after=after)
    return when - graph.starts[restarted][-1]


@pytest.mark.parametrize("node", ["sim", "executor", "learner"])
def test_kill_and_restart_a_node_mid_epoch(graph, offline, node):
    graph.start_all()
    _mid_epoch(graph, 1)
    graph.kill(node)
    mark = len(graph.text("sim"))
    graph.start(node, **({"resume": "true"} if node == "learner" else {}))
    print(f"\n{node} killed mid-epoch: moving again {_moving_again(graph, node, mark):.1f} s "
          "after its restart")  # fmt: skip
    got = _finish_and_compare(graph, offline)
    if node == "learner":
        assert "learner restarted (" in graph.text("sim")[mark:], graph.tails()
    if node == "executor":
        assert "cannot continue attempt" in graph.text("sim"), graph.tails()
    if node == "sim":
        # The restarted sim runs epoch 1 from its boundary; whatever of the dead sim's attempt
        # had reached the learner is discarded and said so (on a loaded machine the kill can
        # land before the first chunk left: then there is nothing to discard).
        assert "epoch 1, attempt" in graph.text("sim")[mark:], graph.tails()
        discarded = sum(r["ros/steps_discarded"] for r in got)
        logged = "restarted epoch 1 from its boundary" in graph.text("learner")
        assert logged == (discarded > 0), (discarded, graph.tails())


def test_kill_the_learner_during_its_update(graph, offline):
    graph.params["learner"]["update_iters"] = ALGO["update_iters"]
    graph.start_all()
    graph.wait_for_log("learner", "epoch 1: rollout complete, updating", WAIT)
    graph.kill("learner")
    mark = len(graph.text("sim"))
    graph.start("learner", resume="true")
    print(f"\nlearner killed in its update: moving again "
          f"{_moving_again(graph, 'learner', mark):.1f} s after its restart")  # fmt: skip
    _finish_and_compare(graph, offline)
    # Killed before its checkpoint, the learner resumes a version the sim ran ("restarted");
    # killed after it (a short update on a loaded machine), it announces the next one and is
    # followed once the dead writer's liveliness lapses ("replaced"). Both are recoveries.
    recovered = graph.text("sim")[mark:]
    assert "learner restarted (" in recovered or "learner replaced (" in recovered, graph.tails()


@pytest.mark.parametrize("node", ["sim", "executor", "learner"])
def test_pause_a_node_and_the_watchdogs_report_it(graph, offline, node):
    graph.start_all()
    _mid_epoch(graph, 1)
    waiter, text = WAITER[node]
    mark = len(graph.text(waiter))
    graph.pause(node, PAUSE)
    _finish_and_compare(graph, offline)
    # The peer waiting for the paused node said so (log; /diagnostics: test_hostile.py).
    assert "waited " in graph.text(waiter)[mark:] and text in graph.text(waiter)[mark:], (
        graph.tails()
    )


def test_truncated_checkpoints_give_one_error_line_and_exit_1(graph, offline):
    graph.params["learner"]["total_steps"] = 2000
    graph.start_all()
    assert graph.finish(WAIT) == 0, graph.tails()
    for path in (graph.run_dir / "checkpoints").glob("epoch_*/*.safetensors"):
        path.write_bytes(path.read_bytes()[:100])
    mark = len(graph.text("learner"))
    graph.start("learner", resume="true", total_steps=4000)
    assert graph.finish(WAIT) == 1
    out = graph.text("learner")[mark:]
    errors = [line for line in out.splitlines() if "[ERROR]" in line]
    assert len(errors) == 1 and "configure failed" in errors[0], out
    assert "checkpoint" in errors[0] and "Traceback" not in out, out
    graph.signal("sim", signal.SIGINT)  # the others are stopped by close()
