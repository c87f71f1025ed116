"""The protocol's state machines without ROS (safe_sim_bridge.lockstep, docs/protocol.md):
which announcement the sim follows, how the executor answers, how the learner assembles an
epoch, and that an epoch restarted from its boundary replays exactly."""

from __future__ import annotations

import numpy as np
import pytest

from acpo_msgs_py.transition import FIELDS
from safe_sim_bridge.episodes import EpisodeTotals, RunningEpisodes
from safe_sim_bridge.lockstep import (
    Announcement,
    EpochAssembly,
    ExecutorCore,
    HeldPolicy,
    LockstepSim,
    PolicyFollower,
    SimConfig,
    Watchdog,
    announced_settings,
    executor_mismatches,
    sim_mismatches,
)

CONFIG = SimConfig(task="SafetyToyBudget-v0", num_envs=2, seed=3, steps_per_epoch=20)
META = announced_settings("SafetyToyBudget-v0", 2, 1, 3, 20)


def ann(learner=11, version=0, sha="a" * 64, announce=0, meta=META) -> Announcement:
    return Announcement(learner, version, sha, int(sha[:15], 16), announce, dict(meta))


def follower() -> PolicyFollower:
    return PolicyFollower(lambda metadata: sim_mismatches(CONFIG, metadata))


def test_settings_mismatches_name_both_values():
    assert sim_mismatches(CONFIG, META) == []
    bad = sim_mismatches(CONFIG, announced_settings("SafetyToyBudget-v0", 4, 1, 9, 20))
    assert bad == [
        "seed: this sim has 3, the learner 9",
        "num_envs: this sim steps 2 (x 1 sims = 2), the learner trains 4",
    ]
    assert "announces no task" in sim_mismatches(CONFIG, {})[0]
    two_sims = announced_settings("SafetyToyBudget-v0", 4, 2, 3, 40)
    assert sim_mismatches(CONFIG, two_sims) == []
    assert executor_mismatches(20, 0, two_sims) == executor_mismatches(0, 1, two_sims) == []
    assert executor_mismatches(30, 5, two_sims) == [
        "steps_per_epoch: this executor has 30 (x 2 sims = 60), the learner 40",
        "sim_id: this executor serves 5, the learner has sims 0..1",
    ]


def test_the_follower_takes_the_next_version_and_refuses_what_fits_no_restart():
    f = follower()
    assert f.offer(ann(), False, True).kind == "start"
    assert f.offer(ann(), False, True).kind == "ignore"  # a re-announcement
    assert f.offer(ann(sha="b" * 64), False, True).kind == "refuse"  # same claim, other payload
    assert f.offer(ann(version=5), False, True).kind == "refuse"  # far future, same learner
    assert f.offer(ann(announce=1), False, True).kind == "start"  # "epoch 0 again, please"
    assert f.offer(ann(version=1, sha="c" * 64), False, True).kind == "start"
    # Another incarnation: a resumed learner re-announces a version this sim ran, same payload.
    assert f.offer(ann(learner=12, version=1, sha="c" * 64), False, False).kind == "start"
    # ... but not another payload for it, nor a far-future version (forged, or rogue).
    assert f.offer(ann(learner=13, version=1, sha="d" * 64), True, True).kind == "refuse"
    assert f.offer(ann(learner=13, version=99, sha="d" * 64), True, True).kind == "refuse"
    # The next version of a completed epoch from another learner: only once it is alone.
    assert f.offer(ann(learner=13, version=2, sha="d" * 64), False, True).kind == "refuse"
    assert f.offer(ann(learner=13, version=2, sha="d" * 64), True, False).kind == "defer"
    assert f.retry(True, False)[0].kind == "defer"
    decision, offered = f.retry(True, True)
    assert (decision.kind, offered.learner, f.followed.learner) == ("start", 13, 13)
    mismatch = f.offer(ann(meta={**META, "run/seed": "4"}), True, True)
    assert mismatch == ("mismatch", "seed: this sim has 3, the learner 4")


def _rollout(sim: LockstepSim, obs, rng, steps=None):
    """Drive ``sim`` with random actions; return the observations it issued."""
    seen = []
    while obs is not None and (steps is None or len(seen) < steps):
        seen.append(obs.obs.copy())
        h = type("H", (), {**obs._asdict(), "sim": 0, "crc": sim.obs_crc})
        assert sim.check(h) is None
        out = sim.apply(rng.uniform(-1, 1, (2, sim.env.act_dim)), np.zeros(2))
        obs = out.observation
    return seen


def test_an_epoch_restarted_from_its_boundary_replays_exactly():
    sim = LockstepSim(CONFIG)
    _, first = sim.offer_policy(ann())
    whole = _rollout(sim, first, np.random.default_rng(0))
    assert len(whole) == 10 and sim.epoch_complete
    again = LockstepSim(CONFIG)
    _, obs = again.offer_policy(ann())
    _rollout(again, obs, np.random.default_rng(5), steps=4)  # half an epoch, other actions
    old = again.attempt
    _, obs = again.offer_policy(ann(announce=1))  # the learner asks for the epoch again
    assert again.attempt != old and obs.step == 0
    replay = _rollout(again, obs, np.random.default_rng(0))
    np.testing.assert_array_equal(np.stack(replay), np.stack(whole))
    assert again.counters["epochs_restarted"] == 1 and again.counters["epochs_abandoned"] == 1


def test_the_sim_refuses_actions_of_another_attempt_or_observation_and_honours_resync():
    sim = LockstepSim(CONFIG)
    _, obs = sim.offer_policy(ann())
    base = {**obs._asdict(), "sim": 0, "crc": sim.obs_crc}
    header = lambda **kw: type("H", (), {**base, **kw})  # noqa: E731
    assert sim.check(header()) is None
    assert sim.check(header(attempt=obs.attempt + 1)) == "actions_wrong_epoch"
    assert sim.check(header(crc=sim.obs_crc ^ 1)) == "actions_wrong_obs"
    assert sim.check(header(seq=obs.seq - 1)) == "actions_stale"
    assert sim.resync(header(attempt=obs.attempt + 1)) is None  # not the waiting observation
    fresh = sim.resync(header())
    assert fresh.step == 0 and fresh.attempt != obs.attempt and fresh.seq == obs.seq + 1


class FakePolicy:
    obs_dim = 2

    def __init__(self) -> None:
        self.seeds: list[int] = []

    def reseed(self, seed: int) -> None:
        self.seeds.append(seed)


def obs_header(step, seq, attempt=7, learner=11, policy=0, sha=5, crc=0):
    return type("H", (), dict(step=step, seq=seq, attempt=attempt, learner=learner,
                              policy=policy, sha=sha, crc=crc))  # fmt: skip


def test_the_executor_answers_once_resends_the_same_and_resyncs_unknown_attempts():
    core = ExecutorCore(lambda seed, version: seed * 100 + version)
    policy = FakePolicy()
    obs = np.zeros((2, 2), np.float32)
    assert core.answer(obs_header(0, 1), obs).kind == "wait"  # no policy yet
    core.hold(HeldPolicy(11, 0, 5, policy, 3, envs=2, steps=3))
    assert core.answer(obs_header(0, 1), obs).kind == "act" and policy.seeds == [300]
    core.answered(obs_header(0, 1), "reply-1")
    resent = core.answer(obs_header(0, 1), obs)
    assert (resent.kind, resent.reply) == ("resend", "reply-1")
    forged = core.answer(obs_header(0, 1, crc=1), obs)  # other data under the answered seq
    assert (forged.kind, forged.reason) == ("resync", "obs_conflict")
    assert core.answer(obs_header(1, 2), obs).kind == "act"
    core.answered(obs_header(1, 2), "reply-2")
    assert core.answer(obs_header(0, 1), obs).reason == "obs_stale"
    assert core.answer(obs_header(3, 4), obs).kind == "resync"  # a gap
    assert core.answer(obs_header(2, 3), obs).kind == "act"
    core.answered(obs_header(2, 3), "reply-3")
    assert core.answer(obs_header(3, 4), obs).reason == "obs_over_budget"
    assert core.answer(obs_header(1, 9, attempt=8), obs).kind == "resync"  # not started here
    assert core.answer(np_header := obs_header(0, 9, attempt=8), obs).kind == "act"
    assert policy.seeds == [300, 300] and np_header.attempt == core.stream.attempt
    assert core.answer(obs_header(0, 1), np.zeros((3, 2))).reason == "obs_malformed"
    assert core.answer(obs_header(0, 1, sha=6), obs).kind == "wait"  # another payload


def test_the_executor_keeps_the_policy_in_use_when_forged_ones_pile_up():
    core = ExecutorCore(lambda seed, version: 0, keep=2)
    real = HeldPolicy(11, 0, 5, FakePolicy(), 3, 2, 10)
    core.hold(real)
    assert core.answer(obs_header(0, 1), np.zeros((2, 2), np.float32)).kind == "act"
    for i in range(10):
        core.hold(HeldPolicy(99, i, i, FakePolicy(), 3, 2, 10))
    assert (11, 0, 5) in core.policies and len(core.policies) == 2


def chunk_header(step, attempt=1, sim=0, policy=0, learner=11, sha=5):
    return type("H", (), dict(step=step, attempt=attempt, sim=sim, policy=policy,
                              learner=learner, sha=sha))  # fmt: skip


def fake_chunk(values: np.ndarray):
    """A chunk whose every transition field holds ``values`` ``(T, N)``."""
    return type("C", (), {"steps": len(values), **{name: values for name in FIELDS}})


def test_the_assembly_discards_a_dead_attempt_and_hands_over_only_complete_epochs():
    a = EpochAssembly(num_sims=1, steps_per_sim=4)
    a.expect(11, 0, 5)
    chunk = fake_chunk(np.arange(4).reshape(2, 2))
    assert a.add(chunk_header(0), chunk, 2) == ("chunks_accepted", 0)
    assert a.add(chunk_header(2, attempt=2), chunk, 2) == ("chunks_wrong_attempt", 0)
    assert a.add(chunk_header(0, learner=12), chunk, 2) == ("chunks_foreign", 0)
    assert a.add(chunk_header(0, sha=6), chunk, 2) == ("chunks_foreign", 0)
    assert a.add(chunk_header(0, policy=1), chunk, 2) == ("chunks_future", 0)
    assert a.add(chunk_header(0), chunk, 2) == ("chunks_duplicate", 0)
    assert a.add(chunk_header(0, attempt=2), chunk, 2) == ("chunks_restarted", 2)
    assert not a.ready and a.steps == [2]
    assert a.add(chunk_header(3, attempt=2), chunk, 2) == ("chunks_out_of_order", 0)
    assert a.add(chunk_header(2, attempt=2), chunk, 2) == ("chunks_accepted", 0)
    assert a.ready and a.epoch_block()["obs"].shape == (4, 2)
    assert a.add(chunk_header(2, attempt=2), chunk, 2) == ("chunks_repeated", 0)
    a.expect(11, 1, 8)
    assert a.add(chunk_header(2, attempt=2), chunk, 2) == ("chunks_repeated", 0)
    assert a.add(chunk_header(0, attempt=3), chunk, 2) == ("chunks_stale", 0)


def test_two_sims_are_stitched_step_by_step():
    a = EpochAssembly(num_sims=2, steps_per_sim=2)
    a.expect(11, 0, 5)
    c0 = fake_chunk(np.array([[0, 0], [1, 1]]))
    c1 = fake_chunk(np.array([[2, 2], [3, 3]]))
    a.add(chunk_header(0, sim=1), c1, 2)
    assert not a.ready
    a.add(chunk_header(0, sim=0), c0, 2)
    block = a.epoch_block()
    assert sorted(block) == sorted(FIELDS)
    assert block["reward"].tolist() == [[0, 0, 2, 2], [1, 1, 3, 3]]


@pytest.mark.parametrize("timeout", [0.0, 2.0])
def test_the_watchdog_reports_once_per_timeout(timeout):
    w = Watchdog(timeout, now=0.0)
    reports = [t for t in np.arange(0.0, 7.0, 0.5) if w.overdue(float(t))]
    assert reports == ([] if not timeout else [2.0, 4.0, 6.0])
    w.progress(7.0)
    assert not w.overdue(8.0) and w.waited(8.0) == 1.0


def test_running_episode_totals_end_with_their_episode_and_start_again():
    """safe_sim_bridge.episodes: totals per env, reported on the step that ends the episode,
    by env index, and zeroed for the next one (the sim's and acpo-eval's episode sums)."""
    running = RunningEpisodes(2, 2)
    steps = [
        ([1.0, 10.0], [[1, 0], [0, 0]], [False, False]),
        ([2.0, 20.0], [[0, 1], [1, 0]], [True, False]),
        ([3.0, 30.0], [[1, 1], [0, 1]], [False, True]),
        ([4.0, 40.0], [[0, 0], [1, 1]], [True, True]),
    ]
    got = [running.step(np.array(r), np.array(c, float), np.array(d)) for r, c, d in steps]
    assert got == [
        [],
        [EpisodeTotals(0, 3.0, (1.0, 1.0), 2)],
        [EpisodeTotals(1, 60.0, (1.0, 1.0), 3)],
        [EpisodeTotals(0, 7.0, (1.0, 1.0), 2), EpisodeTotals(1, 40.0, (1.0, 1.0), 1)],
    ]
    running.step(np.array([5.0, 5.0]), np.zeros((2, 2)), np.array([False, False]))
    running.reset()
    assert running.step(np.ones(2), np.zeros((2, 2)), np.array([True, False])) == [
        EpisodeTotals(0, 1.0, (0.0, 0.0), 1)
    ]
