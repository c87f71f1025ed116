"""What the deployment node decides, without ROS: which observation to act on, and when not to.

:class:`DeployCore` holds the newest observation with the (steady-clock) time it arrived.
On every tick of the robot's control rate it returns the policy's action for that observation
if it is valid and at most ``deadline_s`` old, and otherwise the **safe action**:

* ``zeros``: the zero command (clipped to the action bounds, for bounds that exclude 0);
* ``hold``: the last action published (the zero command before the first one).

An observation is *malformed*, counted, and never acted on, when it has the wrong number of
values, a layout whose sizes do not multiply to ``obs_dim`` (or a ``data_offset``), or a
non-finite value. A malformed observation also replaces the one held before it: from then on
the node publishes the safe action until a valid observation arrives (the robot's newest
state is unknown, so an older one is not acted on in its place).

:meth:`DeployCore.status` gives the node's diagnostic: OK while acting on fresh observations,
WARN while waiting for the first observation or while the newest one is older than the
deadline, ERROR while the newest one is malformed; with counters.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from acpo_runtime.policy import RuntimePolicy

SAFE_ACTIONS = ("zeros", "hold")

#: Counters, in the order the diagnostics list them.
COUNTERS = (
    "obs_received",
    "obs_accepted",
    "obs_wrong_length",
    "obs_bad_layout",
    "obs_non_finite",
    "obs_missing_joint",
    "ticks",
    "actions_policy",
    "actions_safe",
    "safe_no_observation",
    "safe_stale",
    "safe_malformed",
)


class Decision(NamedTuple):
    """One tick's action (float64, within the bounds) and why it was chosen: ``source`` is
    ``policy`` or ``safe``; ``reason`` is empty for the policy, else one of ``no_observation``,
    ``stale``, ``malformed``."""

    action: np.ndarray
    source: str
    reason: str = ""


class Status(NamedTuple):
    level: str  #: OK, WARN or ERROR
    message: str
    values: dict[str, str]


class DeployCore:
    """The deployment node's state machine (times are seconds of a steady clock)."""

    def __init__(self, policy: RuntimePolicy, deadline_s: float, safe_action: str) -> None:
        if not deadline_s > 0:
            raise ValueError(f"deadline_s={deadline_s!r} must be positive")
        if safe_action not in SAFE_ACTIONS:
            raise ValueError(f"safe_action={safe_action!r} is not one of {SAFE_ACTIONS}")
        self.policy, self.deadline_s, self.safe_action = policy, float(deadline_s), safe_action
        self.zero = np.clip(np.zeros(policy.act_dim), policy.action_low, policy.action_high)
        self.zero.setflags(write=False)
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.obs: np.ndarray | None = None  # the newest valid observation (None: none held)
        self.obs_time = 0.0
        self.rejected = ""  # why the newest observation was refused ("" if it was not)
        self.last_rejection = ""  # why the latest refused one was (kept after a good one)
        self.last_action = self.zero
        self._cached: tuple[np.ndarray, np.ndarray] | None = None  # (obs, its action)

    # ------------------------------------------------------------------ observations
    def offer(
        self,
        data: Sequence[float] | np.ndarray,
        now: float,
        sizes: Sequence[int] = (),
        data_offset: int = 0,
    ) -> str:
        """Take an observation (``data``; ``sizes``: its layout's dimension sizes, if any).
        Returns "" if accepted, else why not (it is then counted and never acted on)."""
        self.counters["obs_received"] += 1
        obs = np.array(data, np.float32).ravel()  # a copy: the message may be reused
        dim = self.policy.obs_dim
        reason, detail = "", ""
        if obs.size != dim:
            reason, detail = "wrong_length", f"{obs.size} values, expected {dim}"
        elif data_offset or (sizes and int(np.prod(sizes)) != dim):
            reason = "bad_layout"
            detail = f"layout sizes {list(sizes)} offset {data_offset}, expected [{dim}] offset 0"
        elif not np.isfinite(obs).all():
            bad = int(np.count_nonzero(~np.isfinite(obs)))
            reason, detail = "non_finite", f"{bad} of {dim} values are NaN or infinite"
        if reason:
            return self._refused(reason, detail)
        self.counters["obs_accepted"] += 1
        self.obs, self.obs_time, self.rejected = obs, now, ""
        return ""

    def refuse(self, reason: str, detail: str) -> str:
        """An observation an adapter could not read (``reason``: ``missing_joint`` or
        ``wrong_length``): counted and handled as any malformed one. Returns the rejection."""
        self.counters["obs_received"] += 1
        return self._refused(reason, detail)

    def _refused(self, reason: str, detail: str) -> str:
        self.counters[f"obs_{reason}"] += 1
        self.obs, self.rejected = None, f"{reason}: {detail}"
        self.last_rejection = self.rejected
        return self.rejected

    # ------------------------------------------------------------------ ticks
    def tick(self, now: float) -> Decision:
        """The action to publish now."""
        self.counters["ticks"] += 1
        if self.obs is None:
            reason = "malformed" if self.rejected else "no_observation"
        elif now - self.obs_time > self.deadline_s:
            reason = "stale"
        else:
            reason = ""
        if reason:
            self.counters["actions_safe"] += 1
            self.counters[f"safe_{reason}"] += 1
            action = self.zero if self.safe_action == "zeros" else self.last_action
            decision = Decision(action, "safe", reason)
        else:
            self.counters["actions_policy"] += 1
            if self._cached is None or self._cached[0] is not self.obs:
                action = self.policy.act(self.obs)
                action.setflags(write=False)
                self._cached = (self.obs, action)
            decision = Decision(self._cached[1], "policy")
        self.last_action = decision.action
        return decision

    # ------------------------------------------------------------------ diagnostics
    def level(self, now: float) -> str:
        """The level of :meth:`status` alone (cheap: the node checks it on every tick)."""
        if self.rejected:
            return "ERROR"
        if self.obs is None or now - self.obs_time > self.deadline_s:
            return "WARN"
        return "OK"

    def status(self, now: float) -> Status:
        """The diagnostic of the current state: what a tick at ``now`` would do, and why."""
        held = self.obs is not None
        age = now - self.obs_time if held else float("nan")
        safe = f"publishing the safe action ({self.safe_action})"
        level = self.level(now)
        if self.rejected:
            message = f"malformed observation ({self.rejected}); {safe}"
        elif not held:
            message = f"no observation yet; {safe}"
        elif level == "WARN":
            message = (
                f"observation {age:.3f} s old, over the deadline of {self.deadline_s:g} s; {safe}"
            )
        else:
            message = f"acting on observations (newest {age * 1e3:.1f} ms old)"
        values = {k: str(v) for k, v in self.counters.items()}
        values["observation_age_s"] = f"{age:.4f}" if held else "none"
        values["deadline_s"] = f"{self.deadline_s:g}"
        values["safe_action"] = self.safe_action
        values["last_rejection"] = self.last_rejection or "none"
        return Status(level, message, values)
