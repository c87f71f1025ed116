"""The training loop's hand-written gradients against autograd.

The update computes the MLP trunks' backward passes, the log-probability chain, the clipped
surrogates' derivatives and every algorithm's actor-loss gradient by hand (``core/networks.py``,
``algos/``); every one of them must equal what autograd derives from the plain forward
formulas, the differentiable reference forms the algorithm modules keep.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from acpo_learner.algos.acpo import ACPOConfig, acpo_actor_loss, acpo_loss_and_gradient
from acpo_learner.algos.batch import Batch, PolicyEval
from acpo_learner.algos.focops import (
    FOCOPSConfig,
    focops_actor_loss,
    focops_advantage,
    focops_hand_loss,
    focops_loss_and_gradient,
)
from acpo_learner.algos.losses import (
    HandActorLoss,
    clipped_reward_surrogate,
    clipped_surrogate_and_slope,
    pessimistic_cost_surrogate,
    plain_cost_surrogate,
    plain_surrogate_and_slope,
)
from acpo_learner.algos.on_policy_config import OnPolicyConfig
from acpo_learner.algos.on_policy_core import OnPolicyCore
from acpo_learner.algos.p3o import P3OConfig, p3o_actor_loss, p3o_loss_and_gradient
from acpo_learner.algos.ppo import PPOConfig, ppo_actor_loss, ppo_hand_loss
from acpo_learner.algos.ppo_lag import (
    PPOLagConfig,
    clipped_advantage_hand_loss,
    clipped_advantage_loss,
)
from acpo_learner.core.networks import (
    DenseMLP,
    StackedCritics,
    gaussian_entropy,
    gaussian_log_prob,
)
from acpo_learner.core.optim import flatten_parameters


def _autograd_grads(module: torch.nn.Module, loss: torch.Tensor) -> list[torch.Tensor]:
    return list(torch.autograd.grad(loss, list(module.parameters())))


@pytest.mark.parametrize("hidden", [(8,), (8, 5), (7, 6, 4)])
def test_dense_mlp_backward_matches_autograd(hidden):
    torch.manual_seed(0)
    net = DenseMLP(5, hidden, 3).double()
    x, grad_y = torch.randn(11, 5, dtype=torch.float64), torch.randn(11, 3, dtype=torch.float64)
    outputs = net.forward_saving(x)
    torch.testing.assert_close(outputs[-1], net(x))
    net.backward_into(outputs, grad_y)
    expected = _autograd_grads(net, (net(x) * grad_y).sum())
    for p, g in zip(net.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, g, rtol=1e-12, atol=1e-12)


def test_stacked_critics_backward_matches_autograd_on_a_head_major_buffer():
    torch.manual_seed(1)
    critics = StackedCritics(3, 4, (6, 5)).double()
    flat = flatten_parameters(list(critics.parameters()), heads=3)
    obs = torch.randn(9, 4, dtype=torch.float64)
    grad_v = torch.randn(3, 9, dtype=torch.float64)
    outputs = critics.forward_saving(obs)
    torch.testing.assert_close(outputs[-1].squeeze(-1), critics(obs))
    critics.backward_into(outputs, grad_v.unsqueeze(-1))
    expected = _autograd_grads(critics, (critics(obs) * grad_v).sum())
    for p, g in zip(critics.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, g, rtol=1e-12, atol=1e-12)
    # Head-major: row h of the flat gradient is head h's gradient, parameter after parameter.
    rows = flat.grad.view(3, -1)
    for h in range(3):
        torch.testing.assert_close(rows[h], torch.cat([g[h].reshape(-1) for g in expected]))


def _ratios_with_clipped_and_boundary_values() -> torch.Tensor:
    # Inside the clip range, outside on both sides, and exactly on both boundaries.
    values = [0.5, 0.79, 0.8, 0.95, 1.0, 1.1, 1.2, 1.21, 1.7, 0.3, 1.05, 0.81]
    return torch.tensor(values, dtype=torch.float64)


def test_surrogate_slopes_are_autograds_derivative_of_the_reference_forms():
    rng = np.random.default_rng(3)
    ratio0 = _ratios_with_clipped_and_boundary_values()
    adv = torch.tensor(rng.normal(size=12))
    adv_c = torch.tensor(rng.normal(size=(12, 2)))
    clip = 0.2
    weights = torch.tensor([0.7, -1.3], dtype=torch.float64)

    cases = [
        (lambda x: clipped_reward_surrogate(x, adv, clip), (adv, clip, False), None),
        (lambda x: pessimistic_cost_surrogate(x, adv_c, clip), (adv_c, clip, True), weights),
    ]
    for reference, args, w in cases:
        r = ratio0.clone().requires_grad_()
        theirs = reference(r)
        (g_theirs,) = torch.autograd.grad(theirs if w is None else (theirs * w).sum(), r)
        value, slope = clipped_surrogate_and_slope(ratio0, *args)
        torch.testing.assert_close(value, theirs.detach())
        torch.testing.assert_close(slope if w is None else slope @ w, g_theirs)
        assert (slope == 0).any() and (slope != 0).any()  # clipped and unclipped samples

    r = ratio0.clone().requires_grad_()
    (g_theirs,) = torch.autograd.grad((plain_cost_surrogate(r, adv_c) * weights).sum(), r)
    value, slope = plain_surrogate_and_slope(ratio0, adv_c)
    torch.testing.assert_close(value, plain_cost_surrogate(ratio0, adv_c))
    torch.testing.assert_close(slope @ weights, g_theirs)

    # And the reference forms against finite differences away from the kinks.
    r = torch.tensor([0.5, 0.9, 1.1, 1.5], dtype=torch.float64, requires_grad=True)
    a = torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: clipped_reward_surrogate(x, a, clip), (r,))
    assert torch.autograd.gradcheck(
        lambda x: pessimistic_cost_surrogate(x, a.unsqueeze(-1), clip), (r,)
    )


def _core_and_minibatch(config: OnPolicyConfig, train_cost_critics: bool = True):
    core = OnPolicyCore(config, 5, 3, 2, 2, seed=0, train_cost_critics=train_cost_critics)
    torch.manual_seed(4)
    with torch.no_grad():
        core.actor.log_std.copy_(torch.tensor([0.2, -0.3, 0.1]))
        obs = torch.randn(13, 5)
        mean_old, log_std_old = core.actor(obs)
        mean_old, log_std_old = mean_old.detach(), log_std_old.detach().clone()
    mb = Batch(
        obs=obs,
        act=mean_old + torch.randn(13, 3),
        logp_old=torch.randn(13) * 0.1 - 4.0,
        adv_r=torch.randn(13),
        adv_c=torch.randn(13, 2),
        target_v=torch.randn(13, 3),
        mean_old=mean_old + 0.05 * torch.randn(13, 3),
        log_std_old=log_std_old + 0.05,
    )
    return core, mb


@pytest.mark.parametrize("hand_loss", [False, True], ids=["autograd_loss", "hand_loss"])
def test_actor_gradient_matches_autograd_through_the_whole_actor(hand_loss):
    # FOCOPS's loss uses the ratio and the mean and log-std directly (its KL term); the
    # entropy bonus adds another direct log-std term. Its update uses the hand-written form
    # (no autograd at all), fed Â^F / λ_T in the reward-advantage slot.
    config = FOCOPSConfig(steps_per_epoch=8, entropy_coef=0.05)
    core, mb = _core_and_minibatch(config)
    nu, eta = torch.tensor(0.3), 0.0105  # eta: KL(new||old) is 0.007-0.017 on this batch

    def loss_fn(batch, pe):
        return focops_actor_loss(batch, pe, nu, temperature=1.5, eta=eta, adv_norm=True)

    if hand_loss:
        scaled = mb._replace(adv_r=focops_advantage(mb, nu, adv_norm=True) / 1.5)
        hand = focops_hand_loss(eta, torch.exp(-2.0 * mb.log_std_old))
        row, keys = core._actor_gradient(scaled, hand)
    else:
        row, keys = core._actor_gradient(mb, loss_fn)
    ours = [p.grad.clone() for p in core.actor.parameters()]
    assert 0.0 < float(row[keys.index("focops/masked_fraction")]) < 1.0

    mean, log_std = core.actor(mb.obs)
    logp = gaussian_log_prob(mb.act, mean, log_std)
    ratio = torch.exp(logp - mb.logp_old)
    loss, _ = loss_fn(mb, PolicyEval(logp, ratio, mean, log_std))
    loss = loss - config.entropy_coef * gaussian_entropy(log_std)
    expected = _autograd_grads(core.actor, loss)
    for g_ours, g_ref in zip(ours, expected, strict=True):
        torch.testing.assert_close(g_ours, g_ref, rtol=1e-5, atol=1e-6)
    assert keys[-1] == "loss/policy"
    assert float(row[-1]) == pytest.approx(float(loss.detach()), rel=1e-6)


def _hand_and_reference_losses(name: str, cost_clip: str):
    """(config, reference autograd loss, the hand loss the update runs) of an algorithm."""
    shift = torch.tensor([0.5, -0.3])
    offset = torch.tensor([0.4, -5.0])  # P3O: one penalty active, one not
    if name == "ppo":
        return PPOConfig(), lambda mb, pe: ppo_actor_loss(mb, pe, 0.2), ppo_hand_loss(0.2)
    if name == "ppo_lag":  # (and CPPOPID): the combined advantage rides in adv_r
        reference = lambda mb, pe: clipped_advantage_loss(pe, mb.adv_r, 0.2)  # noqa: E731
        return PPOLagConfig(), reference, clipped_advantage_hand_loss(0.2)
    if name.startswith("acpo"):
        # "acpo_exact_<sigma>": the jointly minimised slack; with rho 0.3 and these shifts,
        # sigma 0.2 puts constraint 0 in the quadratic band and sigma 0.12 at the cap
        # (constraint 1 is in the zero band for both).
        exact = name.startswith("acpo_exact")
        sigma = float(name.rsplit("_", 1)[1]) if exact else 0.0
        cfg = ACPOConfig(cost_clip=cost_clip, rho=0.3, policy_slack="exact" if exact else "fixed")
        reference = lambda mb, pe: acpo_actor_loss(mb, pe, cfg, shift, sigma)  # noqa: E731
        hand = HandActorLoss(lambda mb, pe: acpo_loss_and_gradient(mb, pe, cfg, shift, sigma))
        return cfg, reference, hand
    cfg = P3OConfig(p3o_cost_clip=cost_clip, kappa=1.5)
    reference = lambda mb, pe: p3o_actor_loss(mb, pe, cfg, offset)  # noqa: E731
    return cfg, reference, HandActorLoss(lambda mb, pe: p3o_loss_and_gradient(mb, pe, cfg, offset))


@pytest.mark.parametrize(
    ("name", "cost_clip"),
    [
        ("ppo", ""),
        ("ppo_lag", ""),
        ("acpo", "pessimistic_max"),
        ("acpo", "none"),
        ("acpo_exact_0.2", "pessimistic_max"),
        ("acpo_exact_0.12", "pessimistic_max"),
        ("acpo_exact_0.2", "none"),
        ("p3o", "pessimistic_max"),
        ("p3o", "none"),
    ],
)
def test_hand_losses_give_the_reference_losses_value_statistics_and_gradient(name, cost_clip):
    config, reference, hand = _hand_and_reference_losses(name, cost_clip)
    config = dataclasses.replace(config, steps_per_epoch=8, entropy_coef=0.02)
    core, mb = _core_and_minibatch(config)
    with torch.no_grad():  # ratios inside and outside the clip range
        mean, log_std = core.actor(mb.obs)
        logp = gaussian_log_prob(mb.act, mean, log_std)
    noise = torch.randn(13, generator=torch.Generator().manual_seed(6))
    mb = mb._replace(logp_old=logp + 0.3 * noise)
    ratio = torch.exp(logp - mb.logp_old)
    assert ((ratio - 1).abs() > 0.2).any() and ((ratio - 1).abs() < 0.2).any()

    rows = []
    for loss in (reference, hand):
        row, keys = core._actor_gradient(mb, loss)
        rows.append((row, keys, [p.grad.clone() for p in core.actor.parameters()]))
    (row_ref, keys_ref, g_ref), (row_hand, keys_hand, g_hand) = rows
    assert keys_hand == keys_ref
    torch.testing.assert_close(row_hand, row_ref)
    for a, b in zip(g_hand, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    if name == "p3o":
        assert [float(row_ref[keys_ref.index(f"p3o/active/{k}")]) for k in (0, 1)] == [1.0, 0.0]


@pytest.mark.parametrize("name", ["acpo", "p3o"])
def test_hand_losses_work_in_float64_like_their_reference_forms(name):
    _, reference, hand = _hand_and_reference_losses(name, "none")
    torch.manual_seed(7)
    b, a = 9, 2
    mb = Batch(
        obs=torch.zeros(b, 1, dtype=torch.float64),
        act=torch.zeros(b, a, dtype=torch.float64),
        logp_old=torch.zeros(b, dtype=torch.float64),
        adv_r=torch.randn(b, dtype=torch.float64),
        adv_c=torch.randn(b, 2, dtype=torch.float64),
        target_v=torch.zeros(b, 3, dtype=torch.float64),
        mean_old=torch.zeros(b, a, dtype=torch.float64),
        log_std_old=torch.zeros(a, dtype=torch.float64),
    )
    ratio = (1.0 + 0.3 * torch.randn(b, dtype=torch.float64)).requires_grad_()
    logp = torch.log(ratio.detach())
    pe = PolicyEval(logp, ratio, mb.mean_old, mb.log_std_old)
    loss, _ = reference(mb, pe)
    (g_ratio,) = torch.autograd.grad(loss, ratio)
    value, _, g_logp, _, _ = hand(mb, pe._replace(ratio=ratio.detach()))
    assert g_logp.dtype == torch.float64
    torch.testing.assert_close(value, loss.detach())
    torch.testing.assert_close(g_logp, g_ratio * ratio.detach())  # dL/dlogp = dL/dr * r


@pytest.mark.parametrize("train_cost_critics", [True, False])
def test_critic_gradient_matches_autograd_with_l2_and_untrained_heads(train_cost_critics):
    config = OnPolicyConfig(steps_per_epoch=8, critic_l2=0.01)
    core, mb = _core_and_minibatch(config, train_cost_critics)
    mse = core._critic_gradient(mb)
    ours = [p.grad.clone() for p in core.critics.parameters()]

    values = core.critics(mb.obs)  # (3, B)
    per_head = ((values - mb.target_v.T) ** 2).mean(1)
    torch.testing.assert_close(mse, per_head.detach())
    mask = torch.tensor([1.0, float(train_cost_critics), float(train_cost_critics)])
    l2 = sum((p.reshape(3, -1) ** 2).sum(1) for p in core.critics.parameters())
    loss = ((per_head + config.critic_l2 * l2) * mask).sum()
    expected = _autograd_grads(core.critics, loss)
    for g_ours, g_ref in zip(ours, expected, strict=True):
        torch.testing.assert_close(g_ours, g_ref, rtol=1e-5, atol=1e-6)
    if not train_cost_critics:
        assert all(float(g[1:].abs().max()) == 0.0 for g in ours)


@pytest.mark.parametrize("mask", ["per_state", "omnisafe"])
def test_focops_hand_gradient_matches_autograd_of_the_reference_form(mask):
    """Both masks: hand form == autograd of the reference form == the formula. For
    ``omnisafe`` the formula is OmniSafe 0.5.0's own expression, whose KL is (B, 1) and
    ratio × advantage (B,), so that it broadcasts to (B, B) before the mean."""
    from acpo_learner.core.networks import gaussian_kl

    torch.manual_seed(5)
    b, a, eta, temperature = 40, 3, 0.05, 1.5
    mean_old = torch.randn(b, a, dtype=torch.float64)
    log_std_old = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    mean0 = mean_old + 0.3 * torch.randn(b, a, dtype=torch.float64)
    log_std0 = log_std_old + 0.05
    ratio0 = 1.0 + 0.2 * torch.randn(b, dtype=torch.float64)
    adv_c = torch.randn(b, 1, dtype=torch.float64)
    mb = Batch(
        obs=torch.zeros(b, 1, dtype=torch.float64),
        act=torch.zeros(b, a, dtype=torch.float64),
        logp_old=torch.zeros(b, dtype=torch.float64),
        adv_r=torch.randn(b, dtype=torch.float64),
        adv_c=adv_c,
        target_v=torch.zeros(b, 2, dtype=torch.float64),
        mean_old=mean_old,
        log_std_old=log_std_old,
    )
    nu = torch.tensor([0.4], dtype=torch.float64)

    adv_over_t = focops_advantage(mb, nu, adv_norm=True) / temperature
    value, kl, keep, *g_ours = focops_loss_and_gradient(
        ratio0, mean0, log_std0, mean_old, log_std_old, adv_over_t, eta, mask=mask
    )

    ref = [t.clone().requires_grad_() for t in (ratio0, mean0, log_std0)]
    theirs, stats = focops_actor_loss(mb, PolicyEval(None, *ref), nu, temperature, eta, True, mask)
    g_theirs = torch.autograd.grad(theirs, ref)
    # The reference form is the spec's formula (or OmniSafe's expression, differentiated).
    formula = [t.clone().requires_grad_() for t in (ratio0, mean0, log_std0)]
    kl_ref = gaussian_kl(formula[1], formula[2], mean_old, log_std_old)
    keep_ref = (kl_ref.detach() <= eta).double()
    adv = (mb.adv_r - (adv_c * nu).sum(-1)) / (1.0 + nu.sum())
    if mask == "per_state":
        expected = ((kl_ref - formula[0] * adv / temperature) * keep_ref).mean()
    else:
        terms = (kl_ref[:, None] - formula[0] * adv / temperature) * keep_ref[:, None]
        assert terms.shape == (b, b)
        expected = terms.mean()
    torch.testing.assert_close(torch.autograd.grad(expected, formula), g_theirs)
    expected, kl_ref = expected.detach(), kl_ref.detach()

    assert 0 < float(keep.mean()) < 1  # both masked and kept samples
    torch.testing.assert_close(value, theirs.detach())
    torch.testing.assert_close(theirs.detach(), expected)
    torch.testing.assert_close(kl, kl_ref)
    torch.testing.assert_close(keep, keep_ref)
    assert float(stats["focops/masked_fraction"]) == pytest.approx(1 - float(keep.mean()))
    assert float(stats["focops/kl_new_old"]) == pytest.approx(float(kl.mean()))
    for g_a, g_b in zip(g_ours, g_theirs, strict=True):
        torch.testing.assert_close(g_a, g_b)
