"""What a robot's drivers speak: observations from ``sensor_msgs/JointState``, actions as
``geometry_msgs/Twist`` or ``sensor_msgs/JointState`` (for the deployment node; numpy only).

* **JointState in** (``observation_type: joint_state``): the observation is, for each field of
  ``observation_fields`` in turn (``position``, ``velocity``, ``effort``), that field's values of
  the joints ``joint_names``, in that order. Joints are looked up by name, so the driver's order
  and any joints it reports beyond them do not matter. A message that lacks one of the joints,
  or whose field array is not as long as its ``name`` list, is malformed (the node then gives
  the safe action, as for any malformed observation).
* **Twist out** (``action_type: twist``): the action's values fill ``twist_fields`` in order
  (``linear.x``, ``angular.z``, ...), the other components are 0: a mobile base's velocity
  command.
* **JointState out** (``action_type: joint_state``): ``name`` is ``joint_names`` and
  ``action_field`` (``position``, ``velocity`` or ``effort``) holds the action; the other
  arrays are empty, as a JointState command for one control mode is written.

The policy's action is already scaled to its bounds and clipped (or the safe action) when it
reaches an adapter; an adapter only moves values, it never changes one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

OBSERVATION_TYPES = ("float32_array", "joint_state")
ACTION_TYPES = ("float32_array", "twist", "joint_state")
JOINT_FIELDS = ("position", "velocity", "effort")
TWIST_FIELDS = tuple(f"{part}.{axis}" for part in ("linear", "angular") for axis in "xyz")


class Refusal(NamedTuple):
    """Why an observation message was refused: a counter name and a one-line detail."""

    reason: str
    detail: str


def check_joint_observation(
    joint_names: Sequence[str], fields: Sequence[str], obs_dim: int
) -> None:
    """``ValueError`` (a one-line reason) unless the settings give ``obs_dim`` values."""
    if not joint_names:
        raise ValueError("joint_names: name the joints the observation is read from")
    if len(set(joint_names)) != len(joint_names):
        raise ValueError(f"joint_names: {list(joint_names)} names a joint twice")
    bad = [f for f in fields if f not in JOINT_FIELDS]
    if bad or not fields:
        raise ValueError(f"observation_fields: {list(fields)}; choose from {JOINT_FIELDS}")
    if len(joint_names) * len(fields) != obs_dim:
        raise ValueError(
            f"observation_fields x joint_names give {len(fields)} x {len(joint_names)} values; "
            f"the policy observes {obs_dim}"
        )


def joint_observation(
    msg: Any, joint_names: Sequence[str], fields: Sequence[str]
) -> np.ndarray | Refusal:
    """The observation ``(len(fields) * len(joint_names),)`` of a ``JointState``, or why not."""
    index = {name: i for i, name in enumerate(msg.name)}
    missing = [name for name in joint_names if name not in index]
    if missing:
        return Refusal("missing_joint", f"no joint {missing[0]!r} in the message")
    rows = [index[name] for name in joint_names]
    parts = []
    for field in fields:
        values = np.asarray(getattr(msg, field), np.float64)
        if values.shape != (len(msg.name),):
            return Refusal(
                "wrong_length", f"{field} has {values.size} values for {len(msg.name)} joints"
            )
        parts.append(values[rows])
    return np.concatenate(parts)


def check_twist_action(fields: Sequence[str], act_dim: int) -> None:
    bad = [f for f in fields if f not in TWIST_FIELDS]
    if bad or len(set(fields)) != len(fields):
        raise ValueError(f"twist_fields: {list(fields)}; choose distinct ones of {TWIST_FIELDS}")
    if len(fields) != act_dim:
        raise ValueError(
            f"twist_fields name {len(fields)} components; the policy acts on {act_dim}"
        )


def fill_twist(msg: Any, action: np.ndarray, fields: Sequence[str]) -> Any:
    """Write ``action`` into the ``Twist`` ``msg`` (components not named are set to 0)."""
    for name in TWIST_FIELDS:
        part, axis = name.split(".")
        setattr(getattr(msg, part), axis, 0.0)
    for name, value in zip(fields, action, strict=True):
        part, axis = name.split(".")
        setattr(getattr(msg, part), axis, float(value))
    return msg


def check_joint_action(joint_names: Sequence[str], field: str, act_dim: int) -> None:
    if field not in JOINT_FIELDS:
        raise ValueError(f"action_field={field!r}; choose from {JOINT_FIELDS}")
    if len(set(joint_names)) != len(joint_names):
        raise ValueError(f"joint_names: {list(joint_names)} names a joint twice")
    if len(joint_names) != act_dim:
        raise ValueError(
            f"joint_names name {len(joint_names)} joints; the policy acts on {act_dim}"
        )
