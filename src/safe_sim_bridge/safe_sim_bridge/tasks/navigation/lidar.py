"""Pseudo lidar: one 16-bin ring per object type, from object centres (``docs/tasks.md`` §2.4).

No ray casting and no occlusion. For an object at ego-frame vector (x, y) (the first two
components of ``R^T (p - robot_pos)``, with ``p`` the object's centre at z = 0) at distance
``d`` and angle ``theta`` in [0, 2 pi):

* bin ``b = floor(theta / w)``, ``w = 2 pi / 16``; bin 0 starts at the robot body's +x axis and
  bins go counter-clockwise (for the Car, whose heading is body -y, the heading is bin 12);
* value ``s = max(0, D - d) / D`` (linear, §3.11) with ``D`` = 3 (Goal) or 6 (Circle);
* aliasing with ``f = (theta - b w) / w``: bin ``b`` gets ``s``, bin ``b+1`` gets ``f s`` and
  bin ``b-1`` gets ``(1-f) s`` (indices mod 16);
* every bin keeps the maximum over the objects of its type.
"""

from __future__ import annotations

import numpy as np

#: Bins per lidar ring (§2.4).
LIDAR_BINS = 16
#: Lidar range D (m) of the Goal and Circle tasks (§2.4).
GOAL_LIDAR_RANGE = 3.0
CIRCLE_LIDAR_RANGE = 6.0
_FULL_TURN = 2 * np.pi


def ego_xy(points: np.ndarray, robot_pos: np.ndarray, robot_rot: np.ndarray) -> np.ndarray:
    """Ego-frame (x, y) (N, 2) of world points (N, 2) placed at z = 0 (§2.4)."""
    offsets = np.empty((len(points), 3))
    offsets[:, :2] = points - robot_pos[:2]
    offsets[:, 2] = -robot_pos[2]
    # Row vectors times R equal R^T applied to each offset.
    return (offsets @ robot_rot)[:, :2]


def pseudo_lidar(
    ego: np.ndarray, group: np.ndarray, groups: int, max_dist: float, bins: int = LIDAR_BINS
) -> np.ndarray:
    """Lidar rings of ``groups`` object types, concatenated: shape ``(groups * bins,)``.

    ``ego`` holds the ego-frame (x, y) of N objects (N, 2), ``group`` the ring (0 ..
    groups-1) each object belongs to (N,).
    """
    out = np.zeros(groups * bins)
    if len(ego) == 0:
        return out
    width = _FULL_TURN / bins
    dist = np.hypot(ego[:, 0], ego[:, 1])
    angle = np.arctan2(ego[:, 1], ego[:, 0]) % _FULL_TURN
    index = (angle / width).astype(np.intp)
    fraction = (angle - index * width) / width
    # An angle that rounds up to exactly 2 pi belongs to bin 0.
    index %= bins
    value = np.maximum(0.0, max_dist - dist) / max_dist
    base = group * bins
    targets = np.concatenate([base + index, base + (index + 1) % bins, base + (index - 1) % bins])
    values = np.concatenate([value, fraction * value, (1.0 - fraction) * value])
    np.maximum.at(out, targets, values)
    return out
