"""The hyperparameters every on-policy algorithm shares (``docs/algorithms.md`` §1.6).

Each algorithm's config dataclass (``ACPOConfig``, …) extends :class:`OnPolicyConfig` with its
own fields.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from acpo_learner.algos.compiled import BACKENDS
from acpo_learner.config import option, validate


@dataclass(frozen=True)
class OnPolicyConfig:
    """Shared on-policy hyperparameters (OmniSafe 0.5.0 defaults, algorithms.md §1.6)."""

    total_steps: int = option(10_000_000, "total env steps (sets the actor LR decay)", low=1)
    steps_per_epoch: int = option(20_000, "env steps per epoch, summed over vector envs", low=1)
    gamma: float = option(0.99, "reward discount", low=0.0, high=1.0)
    cost_gamma: float = option(0.99, "cost discount", low=0.0, high=1.0)
    gae_lambda: float = option(0.95, "GAE lambda for the reward", low=0.0, high=1.0)
    cost_gae_lambda: float = option(0.95, "GAE lambda for the cost", low=0.0, high=1.0)
    actor_hidden: tuple[int, ...] = option((64, 64), "actor hidden layer sizes (tanh)", low=1)
    critic_hidden: tuple[int, ...] = option((64, 64), "critic hidden layer sizes (tanh)", low=1)
    actor_lr: float = option(3e-4, "actor Adam learning rate (initial)", low=0.0)
    critic_lr: float = option(3e-4, "critic Adam learning rate (constant)", low=0.0)
    lr_decay: bool = option(True, "decay the actor LR linearly to 0 over all epochs")
    batch_size: int = option(64, "minibatch size", low=1)
    update_iters: int = option(40, "maximum passes over the epoch's batch", low=1)
    target_kl: float = option(0.02, "KL(old||new) threshold of the early stop", low=0.0)
    kl_early_stop: bool = option(True, "stop the passes once KL_D exceeds target_kl")
    clip: float = option(0.2, "PPO ratio clip range epsilon", low=0.0)
    max_grad_norm: float = option(40.0, "gradient-norm clip (actor and each critic)", low=0.0)
    critic_l2: float = option(0.001, "critic L2 coefficient (sum of squared params)", low=0.0)
    entropy_coef: float = option(0.0, "entropy bonus coefficient", low=0.0)
    obs_normalize: bool = option(True, "running observation normalization")
    obs_clip: float = option(5.0, "clip normalized observations to +-obs_clip", low=0.0)
    standardize_reward_adv: bool = option(True, "standardize reward advantages over the batch")
    center_cost_adv: bool = option(True, "subtract the batch mean from cost advantages")
    cost_limit: tuple[float, ...] = option((25.0,), "episode cost limit b (one, or one per cost)")
    jc_window: int = option(50, "finished episodes in the J_c window", low=1)
    torch_threads: int = option(1, "torch intra-op threads (1 is fastest for 64-64 nets)", low=1)
    grad_backend: str = option(
        "auto",
        "how a minibatch step is computed: 'compiled' (torch.compile of the whole step), "
        "'hand' (eager, closed-form gradients), 'autograd' (eager, the reference losses "
        "through autograd); 'auto' = $ACPO_GRAD_BACKEND, else compiled",
        choices=BACKENDS,
    )

    def __post_init__(self) -> None:
        validate(self)

    def cost_limits(self, num_costs: int) -> np.ndarray:
        """The limits as a ``(K,)`` vector (a single value applies to every cost)."""
        if len(self.cost_limit) == 1:
            return np.full(num_costs, self.cost_limit[0])
        if len(self.cost_limit) != num_costs:
            raise ValueError(f"cost_limit has {len(self.cost_limit)} values for {num_costs} costs")
        return np.asarray(self.cost_limit, dtype=np.float64)
