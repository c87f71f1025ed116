"""Safety tasks (Safety-Gymnasium compatible), registered with gymnasium on import.

The task contract, shared by every registered ``Safety*`` id (``docs/tasks.md``):

* ``step(action) -> (obs, reward, terminated, truncated, info)``, the gymnasium 5-tuple;
* ``info["cost"]``: ``np.ndarray`` of shape ``(K,)``, dtype float64, the per-step cost vector;
  ``env.unwrapped.cost_names`` is the tuple of its K names;
* ``env.unwrapped.reward_term_keys``: the ``info`` keys of the reward terms; their values add up
  to ``reward`` at every step;
* the reset ``info`` holds ``info["cost"]`` as zeros of shape ``(K,)`` too, so that vectorised code
  can read K before the first step.

:func:`task_ids` lists what is registered.
"""

from __future__ import annotations

import gymnasium

from safe_sim_bridge.tasks import navigation, toy, velocity

_REGISTERED: list[str] = []


def _register(specs: list[tuple[str, str, int, dict]]) -> None:
    for task_id, entry_point, max_episode_steps, kwargs in specs:
        if task_id not in gymnasium.registry:
            gymnasium.register(
                id=task_id,
                entry_point=entry_point,
                max_episode_steps=max_episode_steps,
                kwargs=kwargs,
            )
        if task_id not in _REGISTERED:
            _REGISTERED.append(task_id)


def task_ids() -> list[str]:
    """All task ids registered by this package, in registration order."""
    return list(_REGISTERED)


_register(velocity.SPECS)
_register(navigation.SPECS)
_register(toy.SPECS)
