"""A trained policy, acted on with numpy alone: what a robot computer needs, and no more.

A policy file (``acpo-export RUN_DIR --out policy.safetensors``, or the ``policy.safetensors``
of a ``bench/learning.py --results`` record) is a safetensors file whose tensors and string
metadata are those of ``acpo_learner.core.policy.Policy.to_message_parts``:

* tensors (float32): ``actor.mean_net.weights.<i>`` ``(in, out)`` and
  ``actor.mean_net.biases.<i>`` ``(out,)`` for the layers of the tanh MLP with a linear output
  (the Gaussian's mean), ``actor.log_std`` ``(act_dim,)`` (unused: a robot acts with the mean),
  ``obs_mean`` and ``obs_inv_std`` ``(obs_dim,)`` (the frozen observation normalizer);
* metadata: ``format`` (``acpo-policy/1``), ``obs_dim``, ``act_dim``, ``hidden``
  (comma-separated widths), ``obs_clip``, ``action_low``/``action_high`` (comma-separated
  floats), ``task``, ``algorithm``, ``seed``, ``epoch`` (older files lack some of these; the
  bounds can then be given to :meth:`RuntimePolicy.load`).

:meth:`RuntimePolicy.act` is the arithmetic of ``Policy.act(obs, deterministic=True)``
(float32) followed by ``safe_sim_bridge.vector.scale_action`` (float64) with clipping::

    z = clip((obs - obs_mean) * obs_inv_std, -obs_clip, obs_clip)
    h = tanh(h @ W_i + b_i) for the hidden layers;  u = h @ W_L + b_L   (u in ~[-1, 1])
    action = clip(low + 0.5 * (u + 1) * (high - low), low, high)

It imports numpy and ``safetensors.numpy`` only (a test checks that neither torch nor MuJoCo
is loaded), and never unpickles anything.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The policy-file format this runtime reads (``acpo_learner.core.policy.POLICY_FORMAT``).
POLICY_FORMAT = "acpo-policy/1"
#: Files larger than this are refused before they are read (a 256-256 Humanoid actor is
#: ~0.7 MB; this leaves room for far wider ones and stops an accidental multi-GB read).
MAX_FILE_BYTES = 256 * 2**20
_WEIGHT = "actor.mean_net.weights.{}"
_BIAS = "actor.mean_net.biases.{}"


class PolicyFileError(ValueError):
    """A policy file (or payload) this runtime cannot act with, and why."""


def _floats(text: str, name: str) -> np.ndarray:
    try:
        return np.array([float(v) for v in text.split(",")], np.float64)
    except ValueError:
        raise PolicyFileError(
            f"metadata {name}={text[:60]!r} is not comma-separated floats"
        ) from None


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, copy=True, order="C")
    out.setflags(write=False)
    return out


def _check_bounds(low: np.ndarray, high: np.ndarray, act_dim: int) -> None:
    if low.shape != (act_dim,) or high.shape != (act_dim,):
        raise PolicyFileError(
            f"action bounds have {low.size} and {high.size} values, the policy acts in "
            f"{act_dim} dimensions"
        )
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise PolicyFileError("action bounds must be finite")
    if not (low <= high).all():
        raise PolicyFileError("action bounds must have low <= high")


def read_header(data: bytes) -> tuple[dict, dict[str, str]]:
    """``(tensor entries, string metadata)`` of a safetensors payload's JSON header."""
    if len(data) < 8:
        raise PolicyFileError("not a safetensors payload (shorter than its header length)")
    size = int.from_bytes(data[:8], "little")
    if size > len(data) - 8:
        raise PolicyFileError("not a safetensors payload (truncated header)")
    try:
        header = json.loads(data[8 : 8 + size])
    except (UnicodeDecodeError, ValueError) as err:
        raise PolicyFileError(f"not a safetensors payload (header: {err})") from None
    if not isinstance(header, dict):
        raise PolicyFileError("not a safetensors payload (header is not a JSON object)")
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
    ):
        raise PolicyFileError("safetensors metadata must map strings to strings")
    return header, metadata


@dataclass(frozen=True)
class RuntimePolicy:
    """The deterministic actor of a policy file, its normalizer and its action scaling."""

    weights: tuple[np.ndarray, ...]  #: per layer, float32 ``(in, out)``
    biases: tuple[np.ndarray, ...]  #: per layer, float32 ``(out,)``
    obs_mean: np.ndarray  #: float32 ``(obs_dim,)``
    obs_inv_std: np.ndarray  #: float32 ``(obs_dim,)``
    obs_clip: float  #: normalized observations are clipped to ``[-obs_clip, obs_clip]``
    action_low: np.ndarray  #: float64 ``(act_dim,)``: where the policy's -1 maps to
    action_high: np.ndarray  #: float64 ``(act_dim,)``: where the policy's +1 maps to
    metadata: Mapping[str, str] = field(default_factory=dict)  #: the file's string metadata
    sha256: str = ""  #: of the payload it was read from (empty when built otherwise)

    def __post_init__(self) -> None:
        if not self.weights or len(self.weights) != len(self.biases):
            raise PolicyFileError("a policy needs as many bias vectors as weight matrices")
        arrays = (*self.weights, *self.biases, self.obs_mean, self.obs_inv_std)
        if not all(isinstance(a, np.ndarray) and a.dtype == np.float32 for a in arrays):
            raise PolicyFileError("weights, biases and normalizer statistics must be float32")
        if self.obs_mean.ndim != 1:
            raise PolicyFileError(f"obs_mean has shape {self.obs_mean.shape}, not (obs_dim,)")
        # Private read-only copies: every act() shares them, and nobody may change them.
        for name in ("weights", "biases"):
            object.__setattr__(self, name, tuple(_frozen(a) for a in getattr(self, name)))
        for name in ("obs_mean", "obs_inv_std"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        for name in ("action_low", "action_high"):
            object.__setattr__(self, name, _frozen(np.asarray(getattr(self, name), np.float64)))
        object.__setattr__(self, "obs_clip", float(self.obs_clip))
        arrays = (*self.weights, *self.biases, self.obs_mean, self.obs_inv_std)
        sizes = [self.obs_dim]
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or w.shape[0] != sizes[-1] or b.shape != (w.shape[1],):
                raise PolicyFileError(
                    f"layer {i}: weight {w.shape} and bias {b.shape} do not follow a layer of "
                    f"width {sizes[-1]}"
                )
            sizes.append(w.shape[1])
        if self.obs_inv_std.shape != (self.obs_dim,):
            raise PolicyFileError(
                f"obs_inv_std has shape {self.obs_inv_std.shape}, obs_mean {self.obs_mean.shape}"
            )
        if not all(np.isfinite(a).all() for a in arrays):
            raise PolicyFileError("the policy's tensors hold NaN or infinite values")
        if not (math.isfinite(self.obs_clip) and self.obs_clip > 0):
            raise PolicyFileError(f"obs_clip={self.obs_clip!r} must be a positive finite number")
        _check_bounds(self.action_low, self.action_high, self.act_dim)

    # ------------------------------------------------------------------ sizes
    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.weights[-1].shape[1])

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(int(w.shape[1]) for w in self.weights[:-1])

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        action_low: Sequence[float] | None = None,
        action_high: Sequence[float] | None = None,
    ) -> RuntimePolicy:
        """Read a policy file. ``action_low``/``action_high``: the bounds for a file written
        before policy files carried them (a file that carries its own refuses others)."""
        path = Path(path)
        try:
            size = path.stat().st_size
            if size > MAX_FILE_BYTES:
                raise PolicyFileError(f"{path}: {size} bytes, more than a policy file holds")
            data = path.read_bytes()
        except OSError as err:
            raise PolicyFileError(f"{path}: {err.strerror or err}") from None
        try:
            return cls.from_bytes(data, action_low, action_high)
        except PolicyFileError as err:
            raise PolicyFileError(f"{path}: {err}") from None

    @classmethod
    def from_bytes(
        cls,
        data: bytes,
        action_low: Sequence[float] | None = None,
        action_high: Sequence[float] | None = None,
    ) -> RuntimePolicy:
        """Read a safetensors payload (a policy file's bytes, or a ``learner/policy``
        message's ``data``); see :meth:`load` for the bounds."""
        import hashlib

        from safetensors import SafetensorError
        from safetensors.numpy import load as load_tensors

        data = bytes(data)
        entries, metadata = read_header(data)
        kind = metadata.get("format", POLICY_FORMAT)
        if kind != POLICY_FORMAT:
            hint = " (a training checkpoint? export it with acpo-export)"
            hint = hint if "checkpoint" in kind else ""
            raise PolicyFileError(f"format {kind[:40]!r} is not {POLICY_FORMAT!r}{hint}")
        try:
            obs_dim, act_dim = int(metadata["obs_dim"]), int(metadata["act_dim"])
            hidden = tuple(int(h) for h in metadata["hidden"].split(",") if h)
            obs_clip = float(metadata["obs_clip"])
        except KeyError as err:
            raise PolicyFileError(f"metadata lacks {err.args[0]!r} (not a policy file?)") from None
        except ValueError as err:
            raise PolicyFileError(f"metadata is invalid: {err}") from None
        if min(obs_dim, act_dim, *hidden) < 1 or len(hidden) > 16 or max(hidden) > 65536:
            raise PolicyFileError("metadata has implausible sizes")
        sizes = (obs_dim, *hidden, act_dim)
        expected = {"obs_mean": (obs_dim,), "obs_inv_std": (obs_dim,), "actor.log_std": (act_dim,)}
        for i in range(len(sizes) - 1):
            expected[_WEIGHT.format(i)] = (sizes[i], sizes[i + 1])
            expected[_BIAS.format(i)] = (sizes[i + 1],)
        found = {k: v for k, v in entries.items() if isinstance(v, dict)}
        if set(found) != set(expected):
            missing, extra = sorted(set(expected) - set(found)), sorted(set(found) - set(expected))
            raise PolicyFileError(
                f"tensors do not match the metadata's {sizes} actor: missing {missing[:4]}, "
                f"unexpected {extra[:4]}"
            )
        for name, shape in expected.items():
            entry = found[name]
            if entry.get("dtype") != "F32" or tuple(entry.get("shape", ())) != shape:
                raise PolicyFileError(
                    f"tensor {name!r} is {entry.get('dtype')} {entry.get('shape')}, "
                    f"expected F32 {list(shape)}"
                )
        try:
            tensors = load_tensors(data)
        except (SafetensorError, ValueError) as err:
            raise PolicyFileError(f"unreadable tensors: {err}") from None
        have = "action_low" in metadata or "action_high" in metadata
        given = action_low is not None or action_high is not None
        if have and given:
            raise PolicyFileError("the file carries its own action bounds; give none")
        if have:
            if "action_low" not in metadata or "action_high" not in metadata:
                raise PolicyFileError("metadata has only one of action_low and action_high")
            low = _floats(metadata["action_low"], "action_low")
            high = _floats(metadata["action_high"], "action_high")
        elif given:
            if action_low is None or action_high is None:
                raise PolicyFileError("give both action_low and action_high")
            low = np.asarray(action_low, np.float64).ravel()
            high = np.asarray(action_high, np.float64).ravel()
        else:
            raise PolicyFileError(
                "the file carries no action bounds (written before they were recorded): "
                "export it again with acpo-export, or give action_low and action_high"
            )
        layers = range(len(sizes) - 1)
        return cls(
            weights=tuple(np.ascontiguousarray(tensors[_WEIGHT.format(i)]) for i in layers),
            biases=tuple(np.ascontiguousarray(tensors[_BIAS.format(i)]) for i in layers),
            obs_mean=np.ascontiguousarray(tensors["obs_mean"]),
            obs_inv_std=np.ascontiguousarray(tensors["obs_inv_std"]),
            obs_clip=obs_clip,
            action_low=low,
            action_high=high,
            metadata=dict(metadata),
            sha256=hashlib.sha256(data).hexdigest(),
        )

    # ------------------------------------------------------------------ acting
    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw observations ``(..., obs_dim)`` -> normalized, clipped, float32 (a new array)."""
        x = (np.asarray(obs, np.float32) - self.obs_mean) * self.obs_inv_std
        np.minimum(x, self.obs_clip, out=x)
        np.maximum(x, -self.obs_clip, out=x)
        return x

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The Gaussian mean in the policy's unscaled space, float32 ``(..., act_dim)``."""
        x = self.normalize(obs)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ w
            x += b
            if i < last:
                np.tanh(x, out=x)
        return x

    def scale(self, unscaled: np.ndarray) -> np.ndarray:
        """Unscaled actions -> the bounds (``scale_action`` of the sim: float64, clipped)."""
        low, high = self.action_low, self.action_high
        scaled = low + 0.5 * (np.asarray(unscaled, np.float64) + 1.0) * (high - low)
        return np.clip(scaled, low, high)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Raw observation(s) ``(obs_dim,)`` or ``(N, obs_dim)`` -> actions within the bounds
        (float64, same leading shape). Non-finite input gives non-finite output: callers that
        face untrusted input check it first (:class:`acpo_runtime.guard.DeployCore` does)."""
        return self.scale(self.mean(obs))

    def describe(self) -> dict[str, str]:
        """What the node reports about its policy (for logs and ``/diagnostics``)."""
        keys = ("task", "algorithm", "epoch", "format")
        out = {k: self.metadata[k] for k in keys if k in self.metadata}
        out["obs_dim"], out["act_dim"] = str(self.obs_dim), str(self.act_dim)
        out["hidden"] = ",".join(str(h) for h in self.hidden)
        if self.sha256:
            out["sha256"] = self.sha256
        return out
