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

#: The ``format`` metadata entry of a policy message or policy file (see
#: :meth:`Policy.to_message_parts`; ``acpo_runtime`` reads such files without torch).
POLICY_FORMAT = "acpo-policy/1"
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
    def to_message_parts(
        self,
        seed: int,
        *,
        task: str = "",
        algorithm: str = "",
        action_low: Sequence[float] = (),
        action_high: Sequence[float] = (),
    ) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Tensors (numpy) and string metadata for a policy message or a policy file:
        everything an executor needs to rebuild this policy, the run seed it reseeds its
        sampling with, and what a robot needs to act with it (``acpo_runtime``).

        Metadata keys (all strings): ``format`` (:data:`POLICY_FORMAT`), ``obs_dim``,
        ``act_dim``, ``hidden`` (comma-separated layer widths), ``obs_clip``, ``seed``; and,
        when given, ``task``, ``algorithm`` and ``action_low``/``action_high`` (the task's
        action bounds, ``act_dim`` comma-separated floats each, written with ``repr`` so they
        read back exactly): the policy acts in [-1, 1], which maps affinely onto them (as
        ``safe_sim_bridge.vector.scale_action`` does, then clipped)."""
        tensors = {k: v.numpy() for k, v in self.export().items()}
        metadata = {
            "format": POLICY_FORMAT,
            "obs_dim": str(self.obs_dim),
            "act_dim": str(self.act_dim),
            "hidden": ",".join(str(h) for h in self.hidden),
            "obs_clip": repr(float(self.obs_clip)),
            "seed": str(int(seed)),
        }
        if task:
            metadata["task"] = str(task)
        if algorithm:
            metadata["algorithm"] = str(algorithm)
        if len(action_low) or len(action_high):
            low, high = _bounds(action_low, action_high, self.act_dim)
            metadata["action_low"] = ",".join(repr(float(v)) for v in low)
            metadata["action_high"] = ",".join(repr(float(v)) for v in high)
        return tensors, metadata

    @classmethod
    def from_message_parts(
        cls, tensors: dict[str, np.ndarray], metadata: dict[str, str]
    ) -> tuple[Policy, int]:
        """Inverse of :meth:`to_message_parts`: ``(policy, run seed)``. Raises ``ValueError``
        on missing/invalid metadata or tensors of the wrong shape. Metadata written before
        ``format``, ``task``, ``algorithm`` and the action bounds existed is accepted; when
        present they must be valid (another ``format``, bounds not of ``act_dim`` finite
        floats with ``low <= high``: ``ValueError``)."""
        try:
            obs_dim, act_dim = int(metadata["obs_dim"]), int(metadata["act_dim"])
            hidden = tuple(int(h) for h in metadata["hidden"].split(",") if h)
            obs_clip, seed = float(metadata["obs_clip"]), int(metadata["seed"])
        except (KeyError, ValueError) as err:
            raise ValueError(f"policy metadata is incomplete or invalid: {err}") from None
        if min(obs_dim, act_dim, *hidden) < 1 or len(hidden) > 16 or max(hidden) > 65536:
            raise ValueError("policy metadata has implausible sizes")
        if metadata.get("format", POLICY_FORMAT) != POLICY_FORMAT:
            raise ValueError(
                f"policy metadata has format {metadata['format'][:40]!r}, not {POLICY_FORMAT!r}"
            )
        if "action_low" in metadata or "action_high" in metadata:
            try:
                low = [float(v) for v in metadata["action_low"].split(",")]
                high = [float(v) for v in metadata["action_high"].split(",")]
            except (KeyError, ValueError) as err:
                raise ValueError(f"policy action bounds are invalid: {err}") from None
            _bounds(low, high, act_dim)
        policy = cls(obs_dim, act_dim, hidden, obs_clip)
        for key in ("obs_mean", "obs_inv_std"):
            if key not in tensors or tuple(tensors[key].shape) != (obs_dim,):
                raise ValueError(f"policy tensor {key!r} is missing or not of shape ({obs_dim},)")
        try:
            policy.load_export({k: torch.from_numpy(v.copy()) for k, v in tensors.items()})
        except (KeyError, RuntimeError) as err:
            raise ValueError(f"policy tensors do not match the metadata: {err}") from None
        return policy, seed


def _bounds(
    low: Sequence[float], high: Sequence[float], act_dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """Action bounds as float64 arrays of ``act_dim``; ``ValueError`` unless finite with
    ``low <= high``."""
    lo, hi = np.asarray(low, np.float64).ravel(), np.asarray(high, np.float64).ravel()
    if lo.shape != (act_dim,) or hi.shape != (act_dim,):
        raise ValueError(f"action bounds of {lo.size} and {hi.size} values for act_dim {act_dim}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()):
        raise ValueError("action bounds must be finite with low <= high")
    return lo, hi
