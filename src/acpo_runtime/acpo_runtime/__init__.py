"""Light policy runtime for robots: act with a trained policy file using numpy alone.

* :mod:`acpo_runtime.policy`: :class:`~acpo_runtime.policy.RuntimePolicy`, the deterministic
  actor, observation normalizer and action scaling of a policy file (numpy + safetensors);
* :mod:`acpo_runtime.guard`: which observation to act on, and the safe action otherwise (no
  ROS);
* :mod:`acpo_runtime.deploy_node`: the ROS 2 node on plain observation/action topics.

Nothing here imports torch, MuJoCo or the training packages (a test checks it).
"""

from acpo_runtime.policy import POLICY_FORMAT, PolicyFileError, RuntimePolicy

__all__ = ["POLICY_FORMAT", "PolicyFileError", "RuntimePolicy"]
