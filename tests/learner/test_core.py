"""Known answers for the shared learner pieces: normalizer, Adam/clipping, episode bookkeeping,
advantage post-processing, networks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acpo_learner.algos import get_algorithm, on_policy_core
from acpo_learner.algos.acpo import ACPO, ACPOConfig
from acpo_learner.core.buffer import RolloutBuffer, Transition
from acpo_learner.core.episodes import EpisodeWindow
from acpo_learner.core.networks import StackedCritics, gaussian_kl, gaussian_log_prob
from acpo_learner.core.normalizer import RunningNormalizer
from acpo_learner.core.optim import Adam, clip_grad_norm_


def test_normalizer_matches_numpy_in_any_chunking():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(1000, 4)) * np.array([1.0, 10.0, 0.1, 5.0])
    whole, pieces = RunningNormalizer(4), RunningNormalizer(4)
    whole.update(data)
    for chunk in np.array_split(data, [1, 7, 300, 301, 999]):
        pieces.update(chunk)
    for norm in (whole, pieces):
        np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-12)
        np.testing.assert_allclose(norm.var, data.var(0), rtol=1e-10)
        assert norm.count == 1000
    z = whole.normalize(data)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z.std(0), 1.0, atol=1e-4)


def test_normalizer_clips_and_round_trips():
    norm = RunningNormalizer(2, clip=5.0)
    norm.update(np.array([[0.0, 0.0], [2.0, 2.0]]))  # mean 1, var 1
    assert norm.normalize(np.array([100.0, 1.0])).tolist() == pytest.approx([5.0, 0.0])
    other = RunningNormalizer(2)
    other.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(other.mean, norm.mean)
    with pytest.raises(ValueError, match="shape"):
        RunningNormalizer(3).load_state_dict(norm.state_dict())


def test_adam_and_clip_match_pytorch():
    torch.manual_seed(0)
    ours = [torch.randn(5, 3, requires_grad=True), torch.randn(3, requires_grad=True)]
    theirs = [p.detach().clone().requires_grad_(True) for p in ours]
    opt_ours, opt_theirs = Adam(ours, lr=1e-2), torch.optim.Adam(theirs, lr=1e-2)
    x = torch.randn(8, 5)
    for step in range(25):
        for params in (ours, theirs):
            loss = ((x @ params[0] + params[1]).tanh() ** 2).sum() * (step + 1)
            loss.backward()
        n_ours = clip_grad_norm_(ours, 1.0)
        n_theirs = torch.nn.utils.clip_grad_norm_(theirs, 1.0)
        torch.testing.assert_close(n_ours, n_theirs)
        opt_ours.step()
        opt_theirs.step()
        opt_ours.zero_grad()
        opt_theirs.zero_grad()
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_stacked_critics_are_independent_mlps():
    torch.manual_seed(0)
    critics = StackedCritics(3, 4, (8, 8))
    obs = torch.randn(5, 4)
    out = critics(obs)
    assert out.shape == (3, 5)
    for h in range(3):
        x = obs
        for i, (w, b) in enumerate(zip(critics.weights, critics.biases, strict=True)):
            x = x @ w[h] + b[h, 0]
            x = torch.tanh(x) if i < 2 else x
        torch.testing.assert_close(out[h], x[:, 0])
    # Per-head clipping: each head's gradient norm is bounded on its own.
    (out * torch.tensor([[1.0], [100.0], [0.0]])).sum().backward()
    norms = critics.clip_grad_norm_per_head(1.0)
    after = torch.cat([p.grad.reshape(3, -1) for p in critics.parameters()], 1).norm(dim=1)
    assert norms[2] == 0 and after[1] == pytest.approx(1.0, rel=1e-5)
    assert after[0] == pytest.approx(min(1.0, float(norms[0])), rel=1e-5)


def test_gaussian_log_prob_and_kl_against_torch_distributions():
    torch.manual_seed(0)
    mean, log_std, act = torch.randn(6, 3), torch.randn(3) * 0.3, torch.randn(6, 3)
    dist = torch.distributions.Normal(mean, log_std.exp())
    torch.testing.assert_close(gaussian_log_prob(act, mean, log_std), dist.log_prob(act).sum(-1))
    mean2, log_std2 = torch.randn(6, 3), torch.randn(3) * 0.3
    dist2 = torch.distributions.Normal(mean2, log_std2.exp())
    torch.testing.assert_close(
        gaussian_kl(mean, log_std, mean2, log_std2),
        torch.distributions.kl_divergence(dist, dist2).sum(-1),
    )


def _step(n, obs_dim=2, k=1, reward=1.0, cost=0.0, term=(), trunc=()):
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    terminated[list(term)] = True
    truncated[list(trunc)] = True
    return Transition(
        obs=np.zeros((n, obs_dim), np.float32),
        action=np.zeros((n, 1), np.float32),
        logp=np.zeros(n, np.float32),
        reward=np.full(n, reward),
        cost=np.full((n, k), cost),
        terminated=terminated,
        truncated=truncated,
        next_obs=np.zeros((n, obs_dim), np.float32),
    )


def test_buffer_reports_only_finished_episodes_with_raw_sums():
    buf = RolloutBuffer(steps=4, num_envs=2, obs_dim=2, act_dim=1, num_costs=1, cost_gamma=0.5)
    assert buf.add(_step(2, cost=1.0)) == []
    finished = buf.add(_step(2, reward=2.0, cost=1.0, term=[1]))
    assert len(finished) == 1
    assert finished[0].ret == 3.0 and finished[0].cost == (2.0,) and finished[0].length == 2
    assert finished[0].discounted_cost == (1.5,)  # 1 + 0.5 * 1
    finished = buf.add(_step(2, cost=0.0, trunc=[0, 1]))
    assert [(e.ret, e.length) for e in finished] == [(4.0, 3), (1.0, 1)]
    buf.add(_step(2))
    assert buf.full
    with pytest.raises(RuntimeError, match="full"):
        buf.add(_step(2))


def test_episode_window_keeps_the_last_episodes():
    window = EpisodeWindow(size=3, num_costs=2)
    assert len(window) == 0 and window.mean_cost().tolist() == [0.0, 0.0]
    from acpo_learner.core.buffer import Episode

    for i in range(5):
        window.add(Episode(float(i), (float(i), 2.0 * i), (0.0, 0.0), 10))
    assert window.mean_cost().tolist() == pytest.approx([3.0, 6.0])  # episodes 2, 3, 4
    clone = EpisodeWindow(size=3, num_costs=2)
    clone.load_state_dict(window.state_dict())
    assert clone.mean_cost().tolist() == window.mean_cost().tolist()


def _filled(seed: int = 0) -> ACPO:
    """An ACPO learner with one recorded epoch of random transitions (64 steps, 2 costs)."""
    config = ACPOConfig(total_steps=64, steps_per_epoch=64)
    algo = ACPO(config, obs_dim=2, act_dim=1, num_envs=4, num_costs=2, seed=seed)
    rng = np.random.default_rng(seed)
    while not algo.epoch_ready:
        obs = rng.normal(size=(4, 2)).astype(np.float32)
        action, logp = algo.act(obs)
        algo.record(
            Transition(
                obs=obs,
                next_obs=obs,
                action=action,
                logp=logp,
                reward=rng.normal(size=4) * 3.0,
                cost=rng.random((4, 2)) * 5.0,
                terminated=np.zeros(4, bool),
                truncated=rng.random(4) < 0.1,
            )
        )
    return algo


def test_advantages_reward_standardized_cost_centered_only():
    batch, stats = _filled().core.prepare_batch()
    assert float(batch.adv_r.mean()) == pytest.approx(0.0, abs=1e-5)
    assert float(batch.adv_r.std(unbiased=False)) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(batch.adv_c.mean(0).numpy(), 0.0, atol=1e-5)
    assert float(batch.adv_c.std()) > 2.0  # not rescaled: costs are in [0, 5]
    assert stats["policy/behaviour_logp_gap"] < 1e-5  # acting and learning agree


def test_the_critics_evaluate_the_batch_in_blocks_to_the_same_values(monkeypatch):
    """Blocks of 24 rows over 64 (a short last one) and one block give the same batch, bit for
    bit: a row's value depends on that row alone. Blocks of a handful of rows take another
    matrix-product kernel, and agree to float rounding."""
    from acpo_learner.algos import on_policy_core

    whole, _ = _filled().core.prepare_batch()
    for rows, exact in ((24, True), (5, False)):
        monkeypatch.setattr(on_policy_core, "EVAL_BLOCK_ROWS", rows)
        blocked, _ = _filled().core.prepare_batch()
        for name, a, b in zip(whole._fields, whole, blocked, strict=True):
            if exact:
                assert torch.equal(a, b), name
            else:
                torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5, msg=name)


def test_a_blocked_evaluation_frees_each_block_before_the_next(monkeypatch):
    """Each block's result goes into ``out`` and is freed before the next block runs, so the
    blocks reuse one block's memory (results kept for a concatenation made each block take
    fresh heap pages: bench/RESULTS.md)."""
    import weakref

    from acpo_learner.algos import on_policy_core

    monkeypatch.setattr(on_policy_core, "EVAL_BLOCK_ROWS", 3)
    results: list[weakref.ref] = []

    def doubled(block: torch.Tensor) -> torch.Tensor:
        assert all(r() is None for r in results), "an earlier block's result is alive"
        y = (block * 2).T  # (features, rows): written along dim 1
        results.append(weakref.ref(y))
        return y

    rows = torch.arange(20.0).reshape(10, 2)
    out = torch.full((2, 10), float("nan"))
    assert on_policy_core.in_blocks(doubled, rows, out, dim=1) is out
    assert len(results) == 4  # 3 + 3 + 3 + 1 rows
    assert torch.equal(out, rows.T * 2)


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_record_rejects_malformed_transitions():
    algo = ACPO(ACPOConfig(total_steps=64, steps_per_epoch=64), 2, 1, 4, 1, 0)
    good = _step(4)
    with pytest.raises(ValueError, match="'cost' has shape"):
        algo.record(Transition(**{**good.__dict__, "cost": np.zeros((4, 2))}))
    with pytest.raises(ValueError, match="'reward' has non-finite"):
        algo.record(Transition(**{**good.__dict__, "reward": np.array([0, np.nan, 0, 0])}))
    # Finite in float64 but beyond float32's range, the precision the buffer keeps.
    with pytest.raises(ValueError, match="'next_obs' has non-finite"):
        algo.record(Transition(**{**good.__dict__, "next_obs": np.full((4, 2), 1e39)}))
    with pytest.raises(ValueError, match="'truncated' has non-finite"):
        algo.record(Transition(**{**good.__dict__, "truncated": np.array([0, 0, np.nan, 0])}))
    assert algo.core.buffer.ptr == 0  # nothing was stored
    assert algo.core.epoch_episodes == [] and algo.core.env_steps == 0
    algo.record(good)
    assert algo.core.buffer.ptr == 1
    np.testing.assert_array_equal(algo.core.buffer.next_obs[0], good.next_obs)


def test_single_constraint_guard_and_config_validation():
    with pytest.raises(ValueError, match="clip"):
        ACPOConfig(clip=-0.1)
    with pytest.raises(ValueError, match="sigma_schedule"):
        ACPOConfig(sigma_schedule="cosine")
    with pytest.raises(ValueError, match="multiple of num_envs"):
        ACPO(ACPOConfig(steps_per_epoch=100), 2, 1, 3, 1, 0)


def test_policy_act_matches_the_torch_actor_and_follows_weight_changes():
    from acpo_learner.core.networks import gaussian_log_prob
    from acpo_learner.core.optim import Adam
    from acpo_learner.core.policy import Policy

    policy = Policy(5, 3, (8, 8), obs_clip=5.0)
    obs = np.random.default_rng(0).normal(size=(4, 5)).astype(np.float32) * 3

    def torch_mean():
        with torch.no_grad():
            return policy.actor(policy.normalize(torch.from_numpy(obs)))

    for step in range(3):
        mean, log_std = torch_mean()
        action, logp = policy.act(obs)
        np.testing.assert_allclose(policy.act(obs, deterministic=True)[0], mean.numpy(), atol=1e-6)
        with torch.no_grad():
            ref = gaussian_log_prob(torch.from_numpy(action), mean, log_std).numpy()
        np.testing.assert_allclose(logp, ref, atol=1e-5)
        # An optimizer step (in place) and new normalizer statistics must both be picked up.
        optimizer = Adam(policy.actor.parameters(), lr=0.1)
        for p in policy.actor.parameters():
            p.grad = torch.ones_like(p)
        optimizer.step()
        policy.set_normalizer(np.full(5, 0.1 * step), np.full(5, 1.0 + step))
    policy.reseed(7)
    first = policy.act(obs)[0]
    policy.reseed(7)
    np.testing.assert_array_equal(policy.act(obs)[0], first)


def test_flat_parameters_train_exactly_like_separate_ones():
    from acpo_learner.core.networks import GaussianActor
    from acpo_learner.core.optim import Adam, flatten_parameters

    torch.manual_seed(0)
    separate = GaussianActor(5, 3, (8, 8))
    flat_net = GaussianActor(5, 3, (8, 8))
    flat_net.load_state_dict(separate.state_dict())
    flat = flatten_parameters(list(flat_net.parameters()))
    opt_a, opt_b = Adam(separate.parameters(), lr=0.01), Adam([flat], lr=0.01)
    x = torch.randn(16, 5)
    for _ in range(5):
        for net, opt in ((separate, opt_a), (flat_net, opt_b)):
            opt.zero_grad()
            mean, log_std = net(x)
            (mean.square().sum() + log_std.sum()).backward()
            opt.step()
    for a, b in zip(separate.parameters(), flat_net.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        assert b.data_ptr() >= flat.data_ptr()  # still a view of the flat buffer
    # Moments saved per parameter (before flattening) load into the flat optimizer.
    opt_c = Adam([flatten_parameters(list(GaussianActor(5, 3, (8, 8)).parameters()))], lr=0.01)
    opt_c.load_state_dict(opt_a.state_dict())
    torch.testing.assert_close(opt_c.exp_avg[0], opt_b.exp_avg[0], rtol=0, atol=1e-7)


def test_flat_per_head_clipping_matches_the_critics_own():
    from acpo_learner.algos.on_policy_config import OnPolicyConfig
    from acpo_learner.algos.on_policy_core import OnPolicyCore

    core = OnPolicyCore(OnPolicyConfig(steps_per_epoch=8), 4, 2, 2, 2, seed=0)
    reference = [p.detach().clone() for p in core.critics.parameters()]
    core.critic_flat.grad.copy_(torch.randn_like(core.critic_flat) * 10)
    grads = [p.grad.clone() for p in core.critics.parameters()]
    core._clip_critic_heads(1.0)
    clipped = [p.grad.clone() for p in core.critics.parameters()]
    for p, g in zip(core.critics.parameters(), grads, strict=True):
        p.grad.copy_(g)
    norms = core.critics.clip_grad_norm_per_head(1.0)
    assert (norms > 1.0).all()  # the test clips every head
    for p, c in zip(core.critics.parameters(), clipped, strict=True):
        torch.testing.assert_close(p.grad, c, rtol=1e-5, atol=1e-6)
    for p, r in zip(core.critics.parameters(), reference, strict=True):
        assert torch.equal(p, r)  # clipping touches gradients only


def test_updates_flush_denormals_and_restore_the_mode_afterwards():
    from acpo_learner.algos.algorithm import Algorithm
    from acpo_learner.algos.on_policy_config import OnPolicyConfig

    def denormal_product() -> float:
        return float(torch.tensor([1e-30], dtype=torch.float32) * 1e-10)  # 1e-40 < tiny

    class Probe(Algorithm):
        name = "probe"

        def _update(self):
            return {"product": denormal_product()}

    probe = Probe(OnPolicyConfig(steps_per_epoch=8), 3, 2, 2)
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush denormals")
    assert denormal_product() != 0.0
    assert probe.update()["product"] == 0.0  # flushed during the update
    assert denormal_product() != 0.0  # and the rollout's mode is back


@pytest.mark.parametrize("rows", [on_policy_core.EVAL_BLOCK_ROWS * 2 + 517, 300])
def test_the_actor_on_a_batch_in_blocks_is_the_actor_on_it_at_once(rows):
    """Bit for bit: a row's mean depends on that row alone, and no block is a handful of
    rows."""
    cls = get_algorithm("ppo_lag")
    algo = cls(cls.config_class(steps_per_epoch=64, total_steps=64), 17, 6, 1, 1, seed=3)
    obs = torch.randn(rows, 17, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        mean, log_std = algo.core.actor(obs)
    blocked_mean, blocked_log_std = algo.core.actor_on(obs)
    assert torch.equal(blocked_mean, mean)
    assert torch.equal(blocked_log_std, log_std)
