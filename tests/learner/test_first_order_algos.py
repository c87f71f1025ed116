"""PPO, PPO-Lag, CPPOPID and P3O: their losses against hand computations
(``docs/algorithms.md`` §3–§5, §8) and one update of each on a tiny random epoch."""

from __future__ import annotations

import copy
import json
from dataclasses import fields

import numpy as np
import pytest
import torch

from acpo_learner.algos import ALGORITHMS
from acpo_learner.algos.algorithm import Algorithm
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.cppo_pid import CPPOPID, CPPOPIDConfig
from acpo_learner.algos.losses import clipped_reward_surrogate, plain_cost_surrogate
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.algos.p3o import P3OConfig, p3o_actor_loss
from acpo_learner.algos.ppo import PPO, PPOConfig, ppo_actor_loss
from acpo_learner.algos.ppo_lag import PPOLag, PPOLagConfig, lagrangian_actor_loss
from acpo_learner.core.buffer import Transition

CLIP = 0.2


def _batch(adv_r, adv_c) -> Batch:
    """A hand-built minibatch with logp_old = 0 (so ratio = exp(logp))."""
    adv_r = torch.tensor(adv_r, dtype=torch.float64)
    adv_c = torch.tensor(adv_c, dtype=torch.float64).reshape(len(adv_r), -1)
    n, k = adv_c.shape
    zeros = torch.zeros(n, dtype=torch.float64)
    return Batch(
        obs=zeros[:, None],
        act=zeros[:, None],
        logp_old=zeros,
        adv_r=adv_r,
        adv_c=adv_c,
        target_v=zeros[:, None].repeat(1, 1 + k),
        mean_old=zeros[:, None],
        log_std_old=torch.zeros(1, dtype=torch.float64),
    )


def _eval(ratio) -> tuple[PolicyEval, torch.Tensor]:
    logp = torch.log(torch.tensor(ratio, dtype=torch.float64)).requires_grad_(True)
    return PolicyEval(logp, torch.exp(logp), None, None), logp


# Ratios 1, 1.5 (above 1+ε), 0.5 (below 1−ε), 1.1; clip(r) = 1, 1.2, 0.8, 1.1.
RATIO = [1.0, 1.5, 0.5, 1.1]
ADV_R = [1.0, 2.0, -1.0, -2.0]
ADV_C = [0.5, -1.0, 2.0, 0.5]
# S_r: min(rA, clip(r)A) = [1, min(3, 2.4), min(−0.5, −0.8), −2.2] → mean 0.4/4 = 0.1
S_R = 0.1
# S^plain_c: rA_c = [0.5, −1.5, 1.0, 0.55] → mean 0.1375
S_C_PLAIN = 0.1375
# S_c pessimistic: max(rA_c, clip(r)A_c) = [0.5, −1.2, 1.6, 0.55] → mean 0.3625
S_C_PESSIMISTIC = 0.3625


# ------------------------------------------------------------------------------ P3O
def test_p3o_loss_by_hand_active_and_inactive():
    config = P3OConfig()  # OmniSafe form: κ = 20, plain cost ratio, offset scale 1
    mb = _batch(ADV_R, ADV_C)
    pe, _ = _eval(RATIO)
    # Active: 0.1375 + 0.5 > 0 → loss = −0.1 + 20 · 0.6375 = 12.65
    loss, stats = p3o_actor_loss(mb, pe, config, torch.tensor([0.5]))
    assert loss.item() == pytest.approx(-S_R + 20.0 * (S_C_PLAIN + 0.5))
    assert loss.item() == pytest.approx(12.65)
    assert float(stats["p3o/active"]) == 1.0 and float(stats["p3o/penalty"]) == pytest.approx(
        12.75
    )
    assert float(stats["p3o/cost_surrogate"]) == pytest.approx(S_C_PLAIN)
    # Inactive: 0.1375 − 1 < 0 → the penalty vanishes, loss = −S_r
    loss, stats = p3o_actor_loss(mb, pe, config, torch.tensor([-1.0]))
    assert loss.item() == pytest.approx(-S_R)
    assert float(stats["p3o/active"]) == 0.0 and float(stats["p3o/penalty"]) == 0.0


def test_p3o_paper_variant_by_hand():
    """Pessimistic clip and offset scale 0.01: 0.3625 + 0.01 · 5 = 0.4125 → 20 · 0.4125 = 8.25."""
    config = P3OConfig(p3o_cost_clip="pessimistic_max", p3o_offset_scale=0.01)
    pe, _ = _eval(RATIO)
    loss, _ = p3o_actor_loss(_batch(ADV_R, ADV_C), pe, config, torch.tensor([5.0]))
    assert loss.item() == pytest.approx(-S_R + 20.0 * (S_C_PESSIMISTIC + 0.05))
    assert loss.item() == pytest.approx(8.15)


def test_p3o_two_constraints_and_gradient():
    """K = 2: constraint 0 active (offset 0.5), constraint 1 inactive (A_c = −A_c0, offset 0):
    ∇Loss = −∇S_r + κ ∇S^plain_c,0 only."""
    config = P3OConfig(kappa=3.0)
    mb = _batch(ADV_R, np.stack([ADV_C, -np.array(ADV_C)], 1))
    pe, logp = _eval(RATIO)
    loss, stats = p3o_actor_loss(mb, pe, config, torch.tensor([0.5, 0.0]))
    assert loss.item() == pytest.approx(-S_R + 3.0 * (S_C_PLAIN + 0.5))
    assert float(stats["p3o/active/0"]) == 1.0 and float(stats["p3o/active/1"]) == 0.0
    (grad,) = torch.autograd.grad(loss, logp)
    ref_logp = logp.detach().clone().requires_grad_(True)
    ratio = torch.exp(ref_logp)
    ref = (
        -clipped_reward_surrogate(ratio, mb.adv_r, CLIP)
        + 3.0 * plain_cost_surrogate(ratio, mb.adv_c[:, :1]).sum()
    )
    (ref_grad,) = torch.autograd.grad(ref, ref_logp)
    torch.testing.assert_close(grad, ref_grad)
    # By hand: d/dlogp of r·x is r·x. Reward: only unclipped samples 0 and 3 carry gradient.
    by_hand = (
        -torch.tensor([1.0, 0.0, 0.0, -2.2]) / 4 + 3.0 * torch.tensor([0.5, -1.5, 1.0, 0.55]) / 4
    )
    torch.testing.assert_close(grad, by_hand.double())


# ------------------------------------------------------------------------------ PPO-Lag
def test_ppo_lag_loss_by_hand():
    """λ = 0.5: Â^L = (Â − 0.5 Â^c)/1.5 = [0.75, 2.5, −2, −2.25]/1.5; min-clip on Â^L:
    [0.75, min(3.75, 3), min(−1, −1.6), −2.475]/1.5 → S = (0.75 + 3 − 1.6 − 2.475)/6."""
    pe, _ = _eval(RATIO)
    loss, stats = lagrangian_actor_loss(_batch(ADV_R, ADV_C), pe, CLIP, torch.tensor([0.5]))
    expected = (0.75 + 3.0 - 1.6 - 2.475) / 6.0  # −0.0541667
    assert loss.item() == pytest.approx(-expected)
    assert float(stats["lagrange/surrogate"]) == pytest.approx(expected)


def test_ppo_lag_gradient_is_the_scaled_lagrangian_gradient():
    """Inside the clip range ∇Loss = (−∇S_r + λ ∇S_c)/(1 + λ) (§3), for K = 2 with Σλ."""
    rng = np.random.default_rng(0)
    ratio = rng.uniform(1.0 - 0.9 * CLIP, 1.0 + 0.9 * CLIP, size=12)
    mb = _batch(rng.normal(size=12), rng.normal(size=(12, 2)))
    lam = torch.tensor([0.7, 0.3], dtype=torch.float64)
    pe, logp = _eval(ratio)
    loss, _ = lagrangian_actor_loss(mb, pe, CLIP, lam)
    (grad,) = torch.autograd.grad(loss, logp)
    ref_logp = logp.detach().clone().requires_grad_(True)
    r = torch.exp(ref_logp)
    (g_r,) = torch.autograd.grad(clipped_reward_surrogate(r, mb.adv_r, CLIP), ref_logp)
    s_c = plain_cost_surrogate(torch.exp(ref_logp), mb.adv_c)
    g_c = [torch.autograd.grad(s_c[k], ref_logp, retain_graph=True)[0] for k in range(2)]
    torch.testing.assert_close(grad, (-g_r + 0.7 * g_c[0] + 0.3 * g_c[1]) / 2.0)


def test_ppo_lag_single_clip_on_the_combined_advantage():
    """r = 1.5 with Â^L > 0 is clipped (zero gradient) even though its cost term alone
    (Â^c > 0, pessimistic max) would keep flowing: there is one clip, on Â^L."""
    pe, logp = _eval([1.5])
    loss, _ = lagrangian_actor_loss(_batch([3.0], [1.0]), pe, CLIP, torch.tensor([0.5]))
    (grad,) = torch.autograd.grad(loss, logp)
    assert float(grad) == 0.0


def test_ppo_loss_is_the_negative_clipped_surrogate():
    pe, _ = _eval(RATIO)
    loss, stats = ppo_actor_loss(_batch(ADV_R, ADV_C), pe, CLIP)
    assert loss.item() == pytest.approx(-S_R)
    assert float(stats["ppo/reward_surrogate"]) == pytest.approx(S_R)


# ------------------------------------------------------------------------------ updates
NUM_ENVS, OBS_DIM, ACT_DIM = 4, 3, 2
TINY = dict(
    total_steps=640,
    steps_per_epoch=64,
    batch_size=16,
    update_iters=2,
    actor_hidden=(8, 8),
    critic_hidden=(8, 8),
)
#: algorithm -> its spec diagnostics (keys without the per-constraint suffix)
FIRST_ORDER = {
    "ppo": ["ppo/reward_surrogate"],
    "ppo_lag": ["lagrange/lambda", "lagrange/surrogate", "jc/violation"],
    "cppo_pid": ["lagrange/lambda", "pid/p", "pid/i", "pid/d", "pid/error"],
    "p3o": ["p3o/active", "p3o/penalty", "p3o/cost_surrogate"],
}
COMMON = ["loss/policy", "loss/value_reward", "policy/kl", "policy/passes", "episode/cost"]
PER_CONSTRAINT = ("lagrange/lambda", "pid/", "p3o/active", "p3o/penalty", "p3o/cost_s", "jc/")


def _make(name: str, num_costs: int = 1, seed: int = 0, **overrides) -> Algorithm:
    cls = ALGORITHMS[name]
    config = cls.config_class(**TINY, cost_limit=(1.0,), **overrides)
    return cls(config, OBS_DIM, ACT_DIM, NUM_ENVS, num_costs, seed)


def _feed(algo: Algorithm, seed: int, finish: bool = True, cost_scale: float = 1.0) -> None:
    """One random epoch: env data from ``seed``, actions from the algorithm's own policy."""
    rng = np.random.default_rng(seed)
    k = algo.core.num_costs
    while not algo.epoch_ready:
        obs = rng.normal(size=(NUM_ENVS, OBS_DIM)).astype(np.float32)
        action, logp = algo.act(obs)
        algo.record(
            Transition(
                obs=obs,
                action=action,
                logp=logp,
                reward=rng.normal(size=NUM_ENVS).astype(np.float32),
                cost=(rng.random((NUM_ENVS, k)) * cost_scale).astype(np.float32),
                terminated=(rng.random(NUM_ENVS) < 0.2) & finish,
                truncated=np.zeros(NUM_ENVS, bool),
                next_obs=rng.normal(size=(NUM_ENVS, OBS_DIM)).astype(np.float32),
            )
        )


def _expected_keys(name: str, num_costs: int) -> list[str]:
    keys = []
    for key in FIRST_ORDER[name] + COMMON:
        if (num_costs > 1 and key.startswith(PER_CONSTRAINT)) or key == "episode/cost":
            keys += [key + ("" if num_costs == 1 else f"/{k}") for k in range(num_costs)]
        else:
            keys.append(key)
    return keys


def _without_timing(stats: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in stats.items() if not k.startswith("time/")}


def test_registry_has_the_first_order_algorithms():
    assert {name: ALGORITHMS[name] for name in FIRST_ORDER} == {
        "ppo": PPO,
        "ppo_lag": PPOLag,
        "cppo_pid": CPPOPID,
        "p3o": ALGORITHMS["p3o"],
    }
    assert ALGORITHMS["p3o"].config_class().update_iters == 10  # §1.6: P3O runs 10 passes
    assert PPO.uses_cost is False and PPOLag.uses_cost is True


@pytest.mark.parametrize("num_costs", [1, 2])
@pytest.mark.parametrize("name", sorted(FIRST_ORDER))
def test_one_update_returns_finite_stats_with_the_diagnostics(name, num_costs):
    algo = _make(name, num_costs)
    _feed(algo, seed=1)
    stats = algo.update()
    assert all(np.isfinite(v) for v in stats.values()), stats
    missing = [key for key in _expected_keys(name, num_costs) if key not in stats]
    assert not missing, missing
    assert stats["policy/passes"] >= 1 and algo.epoch == 1


@pytest.mark.parametrize("name", sorted(FIRST_ORDER))
def test_state_round_trip_gives_identical_next_updates(name):
    """Save after one update; a fresh instance that loads it (algorithm state through JSON)
    repeats the next update exactly, while one that does not load it differs."""
    original = _make(name, num_costs=2)
    _feed(original, seed=1)
    original.update()
    state = copy.deepcopy(original.state_dict())
    state["algorithm"] = json.loads(json.dumps(state["algorithm"], allow_nan=False))
    restored, fresh = _make(name, num_costs=2), _make(name, num_costs=2)
    restored.load_state_dict(state)
    results = []
    for algo in (original, restored, fresh):
        _feed(algo, seed=2)
        results.append(_without_timing(algo.update()))
    assert results[1] == results[0]
    assert results[2] != results[0]
    for a, b in zip(
        original.core.actor.parameters(), restored.core.actor.parameters(), strict=True
    ):
        assert torch.equal(a, b)


def test_ppo_lag_lambda_step_direction():
    """One Adam step from λ0 = 0.001 with lr 0.035: ≈ +0.035 when the episodes violate the
    limit, clamped to 0 when they are far below it."""
    algo = _make("ppo_lag")
    _feed(algo, seed=1, cost_scale=10.0)  # U(0, 10) per step, ~5-step episodes ≫ limit 1
    stats = algo.update()
    assert stats["jc/violation"] > 0.0
    assert stats["lagrange/lambda"] == pytest.approx(0.001 + 0.035, abs=1e-8)
    algo = _make("ppo_lag")
    _feed(algo, seed=1, cost_scale=0.0)  # zero cost: Ĵ_c − b = −1
    assert algo.update()["lagrange/lambda"] == 0.0


def test_cppo_pid_first_update_by_hand():
    """First PID step from I0 = 0.001, P0 = J̄0 = 0 (§4): λ = K_p (1−α_p) e + (I0 + K_i e)
    + K_d (1−α_d) Ĵ_c, with Ĵ_c the window mean the update reports."""
    algo = _make("cppo_pid")
    _feed(algo, seed=1, cost_scale=10.0)
    stats = algo.update()
    jc = stats["jc/used"]
    e = jc - 1.0
    assert stats["pid/error"] == pytest.approx(e)
    assert stats["pid/p"] == pytest.approx(0.05 * e)
    assert stats["pid/i"] == pytest.approx(0.001 + 0.01 * e)
    assert stats["pid/d"] == pytest.approx(0.05 * jc)
    assert stats["lagrange/lambda"] == pytest.approx(
        0.1 * 0.05 * e + 0.001 + 0.01 * e + 0.01 * 0.05 * jc
    )


@pytest.mark.parametrize("name", ["ppo_lag", "cppo_pid"])
def test_multiplier_update_is_skipped_without_a_finished_episode(name):
    algo = _make(name)
    _feed(algo, seed=1, finish=False, cost_scale=10.0)
    stats = algo.update()
    assert stats["lagrange/skipped"] == 1.0 and stats["jc/valid"] == 0.0
    initial = algo.config.lambda_init if name == "ppo_lag" else 0.0
    assert stats["lagrange/lambda"] == initial


def test_ppo_does_not_train_the_cost_critic():
    algo = _make("ppo", num_costs=2)
    before = [p.detach().clone() for p in algo.core.critics.parameters()]
    _feed(algo, seed=1)
    algo.update()
    after = list(algo.core.critics.parameters())
    for b, a in zip(before, after, strict=True):
        assert torch.equal(a[1:], b[1:])  # cost heads untouched
    assert not all(torch.equal(a[0], b[0]) for b, a in zip(before, after, strict=True))


def test_configs_validate_their_ranges():
    with pytest.raises(ValueError, match="lambda_optimizer"):
        PPOLagConfig(lambda_optimizer="rmsprop")
    with pytest.raises(ValueError, match="pid_p_ema_alpha"):
        CPPOPIDConfig(pid_p_ema_alpha=1.5)
    with pytest.raises(ValueError, match="p3o_cost_clip"):
        P3OConfig(p3o_cost_clip="max")
    # PPO has exactly the shared table (§8); the others only add fields (P3O changes a default).
    assert [f.name for f in fields(PPOConfig)] == [f.name for f in fields(OnPolicyConfig)]


def test_per_epoch_combined_advantage_gives_the_per_minibatch_losses():
    """The updates form Â^L (and FOCOPS's Â^F / λ_T) once per epoch and slice it; every
    minibatch's loss and gradient equal the spec-form loss on the raw minibatch."""
    from acpo_learner.algos.focops import focops_actor_loss, focops_advantage, focops_scaled_loss
    from acpo_learner.algos.ppo_lag import clipped_advantage_loss, with_combined_advantage

    rng = np.random.default_rng(7)
    batch = _batch(rng.normal(size=12), rng.normal(size=(12, 2)))
    batch = batch._replace(
        mean_old=torch.tensor(rng.normal(size=(12, 1)) * 0.1),
        log_std_old=torch.tensor([0.05], dtype=torch.float64),
    )
    lam = torch.tensor([0.3, 1.2], dtype=torch.float64)
    epoch = with_combined_advantage(batch, lam)
    nu = lam[:1]
    focops_epoch = batch._replace(adv_c=batch.adv_c[:, :1])
    scaled = focops_advantage(focops_epoch, nu, True) / 1.5
    focops_epoch_scaled = focops_epoch._replace(adv_r=scaled)
    for rows in (slice(0, 5), slice(5, 12)):
        logp = torch.tensor(rng.normal(scale=0.2, size=7)[: rows.stop - rows.start])
        mean = torch.zeros(rows.stop - rows.start, 1, dtype=torch.float64)
        log_std = torch.zeros(1, dtype=torch.float64)

        inputs = (logp, mean, log_std)

        def grads(loss_fn, mb, inputs=inputs):
            leaves = [t.clone().requires_grad_() for t in inputs]
            pe = PolicyEval(leaves[0], torch.exp(leaves[0]), leaves[1], leaves[2])
            loss, _ = loss_fn(mb, pe)
            return loss.detach(), torch.autograd.grad(loss, leaves, allow_unused=True)

        spec = grads(lambda mb, pe: lagrangian_actor_loss(mb, pe, CLIP, lam), batch.select(rows))
        ours = grads(lambda mb, pe: clipped_advantage_loss(pe, mb.adv_r, CLIP), epoch.select(rows))
        torch.testing.assert_close(ours[0], spec[0])
        torch.testing.assert_close(ours[1][0], spec[1][0])

        spec = grads(
            lambda mb, pe: focops_actor_loss(mb, pe, nu, 1.5, 0.02, True),
            focops_epoch.select(rows),
        )
        ours = grads(
            lambda mb, pe: focops_scaled_loss(mb, pe, mb.adv_r, 0.02),
            focops_epoch_scaled.select(rows),
        )
        torch.testing.assert_close(ours[0], spec[0])
        for g_ours, g_spec in zip(ours[1], spec[1], strict=True):
            torch.testing.assert_close(g_ours, g_spec)
