"""The acting side of a policy: Gaussian actor + frozen observation-normalizer statistics.

This is all an executor (a ROS node, the offline runner, the evaluator) needs:
``act(raw_obs) -> (action, logp)``. Sampling draws from its own seeded ``torch.Generator`` so
that two executors with the same seed, weights and observations take the same actions.
:meth:`Policy.export` / :meth:`Policy.from_export` move it as plain tensors (safetensors-ready).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from acpo_learner.core.networks import LOG_2PI, GaussianActor

#: Rows of standard-normal noise :meth:`Policy.act` draws at a time (rounded to a multiple of N).
NOISE_BLOCK_ROWS = 256


def sampling_seed(seed: int, epoch: int, stream: int = 0) -> int:
    """The seed of the action-sampling generator for ``epoch`` of a run seeded ``seed``.

    The learner and a ROS policy executor both reseed with it when a policy version (= epoch)
    starts, so they draw the same noise without ever exchanging generator state. ``stream``
    separates the executors of several sims feeding one learner (stream 0 is the offline one).
    """
    key = (epoch,) if stream == 0 else (epoch, stream)
    return int(np.random.SeedSequence(seed, spawn_key=key).generate_state(1)[0])


class Policy:
    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        obs_clip: float,
        seed: int = 0,
        actor: GaussianActor | None = None,
    ) -> None:
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.obs_clip = obs_clip
        self.actor = actor if actor is not None else GaussianActor(obs_dim, act_dim, hidden)
        self.obs_mean = torch.zeros(obs_dim)
        self.obs_inv_std = torch.ones(obs_dim)
        self.generator = torch.Generator().manual_seed(seed)
        self._noise = np.empty((0, act_dim), np.float32)  # drawn, not yet used: see act()
        self._noise_half_sq = np.empty(0, np.float32)
        self._noise_pos = 0
        self._numpy_key: tuple | None = None
        self._numpy_cache: tuple = ()
        self._params_of: GaussianActor | None = None
        self._params: tuple[torch.Tensor, ...] = ()

    def reseed(self, seed: int) -> None:
        """Restart the action-sampling stream (see :func:`sampling_seed`)."""
        self.generator.manual_seed(seed)
        self._noise_pos = len(self._noise)  # the next act() draws a new block

    def set_normalizer(self, mean: np.ndarray, inv_std: np.ndarray) -> None:
        self.obs_mean = torch.as_tensor(mean, dtype=torch.float32).clone()
        self.obs_inv_std = torch.as_tensor(inv_std, dtype=torch.float32).clone()
        self._numpy_key = None  # act() copies the new statistics

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalize raw observations ``(..., obs_dim)`` with the frozen statistics."""
        z = (obs - self.obs_mean) * self.obs_inv_std
        return torch.clamp(z, -self.obs_clip, self.obs_clip)

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Raw observations ``(N, obs_dim)`` -> unscaled actions ``(N, act_dim)``, logp ``(N,)``.

        Deterministic mode returns the Gaussian mean (evaluation and deployment). Computed in
        float32 numpy on a copy of the weights (refreshed when a parameter's version changes,
        e.g. by ``load_state_dict``, and after :meth:`invalidate`, which the learner calls at
        the end of every update): for one vector step of a 64-64 actor,
        a few numpy calls cost a fraction of the ~20 torch operator dispatches.

        The noise comes from :attr:`generator` in blocks of about :data:`NOISE_BLOCK_ROWS`
        rows (a multiple of ``N``), drawn when the previous block is used up or after
        :meth:`reseed`: one draw per block instead of one per step. The stream depends only on
        the seed and the sequence of batch sizes, so two policies reseeded alike and acting on
        the same ``N`` (the offline runner and a ROS executor) draw the same noise.
        """
        weights, biases, std, logp_const, obs_mean, obs_inv_std = self._numpy_weights()
        x = (np.asarray(obs, np.float32) - obs_mean) * obs_inv_std
        np.minimum(x, self.obs_clip, out=x)  # (ufuncs: np.clip's wrapper costs more here)
        np.maximum(x, -self.obs_clip, out=x)
        last = len(weights) - 1
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            x = x @ w
            x += b
            if i < last:
                np.tanh(x, out=x)
        mean = x
        if deterministic:
            return mean, np.full(mean.shape[0], -logp_const, np.float32)
        # a = mean + std * z with z ~ N(0, I): log N(a; mean, std) = -(|z|^2 / 2 + logp_const)
        n, p = mean.shape[0], self._noise_pos
        if p + n > len(self._noise):
            self._draw_noise(n)
            p = 0
        self._noise_pos = p + n
        action = self._noise[p : p + n] * std
        action += mean
        return action, self._noise_half_sq[p : p + n] - logp_const

    def _draw_noise(self, n: int) -> None:
        rows = n * max(1, NOISE_BLOCK_ROWS // n)
        z = torch.randn((rows, self.act_dim), generator=self.generator).numpy()
        self._noise = z
        self._noise_half_sq = np.einsum("ij,ij->i", z, z) * np.float32(-0.5)

    def invalidate(self) -> None:
        """Weights changed in a way their version counters do not show (flat-buffer updates):
        the next act() copies them again."""
        self._numpy_key = None

    def _numpy_weights(self) -> tuple:
        params = self._acting_params()
        key = tuple(p._version for p in params)
        if key != self._numpy_key:
            with torch.no_grad():
                copy = [p.detach().numpy().copy() for p in params]
            k = len(self.actor.mean_net.weights)
            log_std = copy[-1]
            self._numpy_cache = (
                copy[:k],
                copy[k : 2 * k],
                np.exp(log_std),
                np.float32(log_std.sum() + 0.5 * LOG_2PI * log_std.size),
                self.obs_mean.numpy().copy(),
                self.obs_inv_std.numpy().copy(),
            )
            self._numpy_key = key
        return self._numpy_cache

    def _acting_params(self) -> tuple[torch.Tensor, ...]:
        """The actor's weights, biases and log-std, looked up once per actor object (indexing
        a ``ParameterList`` costs microseconds, and this runs on every vector step)."""
        if self._params_of is not self.actor:
            net = self.actor.mean_net
            self._params = (*net.weights, *net.biases, self.actor.log_std)
            self._params_of = self.actor
            self._numpy_key = None
        return self._params

    def export(self) -> dict[str, torch.Tensor]:
        """Actor weights and normalizer statistics as a flat dict of tensors."""
        tensors = {f"actor.{k}": v.detach().clone() for k, v in self.actor.state_dict().items()}
        tensors["obs_mean"] = self.obs_mean.clone()
        tensors["obs_inv_std"] = self.obs_inv_std.clone()
        return tensors

    def load_export(self, tensors: dict[str, torch.Tensor]) -> None:
        """Load what :meth:`export` produced (shapes are checked by ``load_state_dict``)."""
        actor_state = {k[len("actor.") :]: v for k, v in tensors.items() if k.startswith("actor.")}
        self.actor.load_state_dict(actor_state)
        self.set_normalizer(tensors["obs_mean"], tensors["obs_inv_std"])

    # ------------------------------------------------------------ as a policy message
    def to_message_parts(self, seed: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Tensors (numpy) and string metadata for a policy message: everything an executor
        needs to rebuild this policy, and the run seed it reseeds its sampling with."""
        tensors = {k: v.numpy() for k, v in self.export().items()}
        metadata = {
            "obs_dim": str(self.obs_dim),
            "act_dim": str(self.act_dim),
            "hidden": ",".join(str(h) for h in self.hidden),
            "obs_clip": repr(float(self.obs_clip)),
            "seed": str(int(seed)),
        }
        return tensors, metadata

    @classmethod
    def from_message_parts(
        cls, tensors: dict[str, np.ndarray], metadata: dict[str, str]
    ) -> tuple[Policy, int]:
        """Inverse of :meth:`to_message_parts`: ``(policy, run seed)``. Raises ``ValueError``
        on missing/invalid metadata or tensors of the wrong shape."""
        try:
            obs_dim, act_dim = int(metadata["obs_dim"]), int(metadata["act_dim"])
            hidden = tuple(int(h) for h in metadata["hidden"].split(",") if h)
            obs_clip, seed = float(metadata["obs_clip"]), int(metadata["seed"])
        except (KeyError, ValueError) as err:
            raise ValueError(f"policy metadata is incomplete or invalid: {err}") from None
        if min(obs_dim, act_dim, *hidden) < 1 or len(hidden) > 16 or max(hidden) > 65536:
            raise ValueError("policy metadata has implausible sizes")
        policy = cls(obs_dim, act_dim, hidden, obs_clip)
        for key in ("obs_mean", "obs_inv_std"):
            if key not in tensors or tuple(tensors[key].shape) != (obs_dim,):
                raise ValueError(f"policy tensor {key!r} is missing or not of shape ({obs_dim},)")
        try:
            policy.load_export({k: torch.from_numpy(v.copy()) for k, v in tensors.items()})
        except (KeyError, RuntimeError) as err:
            raise ValueError(f"policy tensors do not match the metadata: {err}") from None
        return policy, seed
