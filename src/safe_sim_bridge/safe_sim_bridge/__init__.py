"""MuJoCo safety tasks compatible with Safety-Gymnasium, and the ROS 2 simulation node.

``import safe_sim_bridge`` registers every task with gymnasium (see
:mod:`safe_sim_bridge.tasks`). This module and :mod:`safe_sim_bridge.tasks` import no ROS.
"""

from safe_sim_bridge import tasks as tasks  # registers the task ids with gymnasium

__all__ = ["tasks"]
