"""One rollout schema (acpo_msgs_py.transition) and the learner storing a block of steps.

Every holder of transitions uses the schema's fields in its order; ``RolloutBuffer.add_block``
and ``record_block`` (what the learner node does with an epoch of chunks) store exactly what
the same steps recorded one by one store: buffer rows, finished episodes in the same order,
the J_c window and the step count.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from acpo_learner.algos.acpo import ACPO, ACPOConfig
from acpo_learner.core.buffer import RolloutBuffer, Transition
from acpo_msgs_py import codec
from acpo_msgs_py.transition import FIELDS, TransitionSpec
from safe_sim_bridge.lockstep import Chunk

T, N, OBS, ACT, K = 40, 3, 2, 1, 2


def random_steps(seed: int, steps: int = T) -> dict[str, np.ndarray]:
    """``steps`` vector steps ``{field: (T, N, ...)}`` with episodes ending at random."""
    rng = np.random.default_rng(seed)
    spec = TransitionSpec(OBS, ACT, K)
    block = {
        name: rng.normal(size=spec.shape(name, steps, N)).astype(np.float32)
        for name in ("obs", "next_obs", "action", "logp")
    }
    block["reward"] = rng.normal(size=(steps, N)) * 3.0
    block["cost"] = rng.random((steps, N, K)) * 2.0
    block["terminated"] = rng.random((steps, N)) < 0.08
    block["truncated"] = rng.random((steps, N)) < 0.05
    return block


def step_of(block: dict[str, np.ndarray], t: int) -> Transition:
    return Transition(**{name: block[name][t] for name in FIELDS})


def test_every_holder_of_transitions_uses_the_one_schema() -> None:
    assert tuple(f.name for f in dataclasses.fields(Transition)) == FIELDS
    assert codec.TransitionChunk._fields == ("header", *FIELDS)
    assert Chunk._fields[: len(FIELDS)] == FIELDS
    message = codec.encode_transitions(**random_steps(0, 2), seq=0, policy=0)
    label = message.layout.dim[3].label
    assert [part.split(":")[0] for part in label.split(",")] == list(FIELDS)
    assert label == codec.fields_label(TransitionSpec(OBS, ACT, K).widths())


def test_spec_shapes_and_the_shape_check() -> None:
    spec = TransitionSpec(OBS, ACT, K)
    assert spec.shape("obs", N) == (N, OBS) and spec.shape("logp", T, N) == (T, N)
    assert spec.shape("cost", N) == (N, K) and spec.shape("truncated", N) == (N,)
    good = random_steps(1, 1)
    spec.check_shapes(good, 1, N)
    with pytest.raises(ValueError, match="'cost' has shape"):
        spec.check_shapes({**good, "cost": np.zeros((1, N, K + 1))}, 1, N)


@pytest.mark.parametrize("splits", [[T], [1] * T, [7, 13, 20], [25, 15]])
def test_a_block_stores_what_its_steps_store_one_by_one(splits: list[int]) -> None:
    data = random_steps(2)
    one, blocks = RolloutBuffer(T, N, OBS, ACT, K, 0.99), RolloutBuffer(T, N, OBS, ACT, K, 0.99)
    by_step = [ep for t in range(T) for ep in one.add(step_of(data, t))]
    by_block, start = [], 0
    for size in splits:
        by_block += blocks.add_block({k: v[start : start + size] for k, v in data.items()})
        start += size
    assert by_step == by_block and len(by_step) > 5
    for name in (*FIELDS, "rows", "signals"):
        np.testing.assert_array_equal(getattr(one, name), getattr(blocks, name), err_msg=name)
    assert one.ptr == blocks.ptr == T


def test_a_block_with_a_non_finite_value_stores_nothing() -> None:
    data = random_steps(3)
    buffer = RolloutBuffer(T, N, OBS, ACT, K, 0.99)
    buffer.add_block({k: v[:10] for k, v in data.items()})
    bad = {k: v[10:20].copy() for k, v in data.items()}
    bad["reward"][9, 1] = np.nan
    with pytest.raises(ValueError, match="'reward' has non-finite"):
        buffer.add_block(bad)
    assert buffer.ptr == 10
    with pytest.raises(RuntimeError, match="more steps"):
        buffer.add_block({k: v[:31] for k, v in data.items()})


def test_record_block_equals_recording_step_by_step() -> None:
    config = ACPOConfig(total_steps=T * N, steps_per_epoch=T * N, jc_window=4)
    one, block = (ACPO(config, OBS, ACT, N, K, seed=0) for _ in range(2))
    data = random_steps(4)
    finished = [ep for t in range(T) for ep in one.record(step_of(data, t))]
    assert block.record_block(data) == finished
    assert one.core.env_steps == block.core.env_steps == T * N
    assert one.core.epoch_episodes == block.core.epoch_episodes
    assert one.core.window.mean_cost().tolist() == block.core.window.mean_cost().tolist()
    assert one.epoch_ready and block.epoch_ready
    with pytest.raises(ValueError, match="'action' has shape"):
        ACPO(config, OBS, ACT, N, K, seed=0).record_block({**data, "action": data["obs"]})
