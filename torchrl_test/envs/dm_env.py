"""dm_control interface: the task as a ``dm_env.Environment`` that exposes its dm_control ``physics``.

``FurnitureDmEnv`` follows dm_control's ``control.Environment`` conventions (``physics``,
``action_spec()``, ``observation_spec()``, ``TimeStep``s with float64 ordered observations), so
dm_control tooling that reads ``env.physics`` (rendering, ``dm_control.viewer``) works on it.
The skill index travels as the last action component, a whole number in ``[0, 5)`` (``2.0``; ``2.4`` is
refused, not rounded). Action components outside ``[-1, 1]`` are clipped to the bounds by the cell.

Examples:
    >>> from torchrl_test.envs.dm_env import FurnitureDmEnv
    >>> env = FurnitureDmEnv("stool", seed=0)
    >>> timestep = env.reset()
    >>> timestep.observation["tactile"].shape
    (2, 4, 9, 7)
    >>> timestep = env.step(env.action_spec().generate_value())
    >>> timestep.step_type.name
    'MID'
"""

from __future__ import annotations

import collections

import dm_env
import numpy as np
from dm_env import specs

from torchrl_test.envs.furniture import FurnitureSpec
from torchrl_test.envs.observations import ACTION_DIM, PROPRIO_DIM, VISION_DIM
from torchrl_test.envs.task import OneLegAssembly, TaskConfig
from torchrl_test.skills import NUM_SKILLS, skill_index

__all__ = ["FurnitureDmEnv"]


class FurnitureDmEnv(dm_env.Environment):
    """One-leg assembly as a dm_env environment (action: 7 normalized floats, then the skill index)."""

    def __init__(self, furniture: str | FurnitureSpec = "square_table", embodiment: str = "floating", *,
                 seed: int | None = None, task_config: TaskConfig | None = None):
        self.task = OneLegAssembly(furniture, embodiment, task_config)
        self._rng = np.random.default_rng(seed)
        self._needs_reset = True

    @property
    def physics(self):
        """The dm_control ``mjcf.Physics`` of the cell."""
        return self.task.cell.physics

    def action_spec(self):
        """Bounds of the 7 action values and the skill index."""
        low = np.concatenate([-np.ones(ACTION_DIM), [0.0]])
        high = np.concatenate([np.ones(ACTION_DIM), [NUM_SKILLS - 1]])
        return specs.BoundedArray((ACTION_DIM + 1,), np.float64, low, high, name="action_and_skill")

    def observation_spec(self):
        """Shapes of the policy's observations."""
        return collections.OrderedDict(
            proprio=specs.Array((PROPRIO_DIM,), np.float64, "proprio"),
            vision=specs.Array((VISION_DIM,), np.float64, "vision"),
            tactile=specs.Array(self.task.tactile_shape, np.float64, "tactile"),
            skill_done=specs.Array((1,), np.float64, "skill_done"),
        )

    def _observation(self, skill_done: bool):
        obs = self.task.observation()
        return collections.OrderedDict(
            proprio=obs["proprio"].astype(np.float64), vision=obs["vision"].astype(np.float64),
            tactile=obs["tactile"].astype(np.float64), skill_done=np.array([float(skill_done)]),
        )

    def reset(self) -> dm_env.TimeStep:
        """Start an episode: a ``FIRST`` time step."""
        self.task.reset(self._rng)
        self._needs_reset = False
        return dm_env.restart(self._observation(False))

    def step(self, action) -> dm_env.TimeStep:
        """One policy step: 7 normalized action values, then the skill index."""
        if self._needs_reset:
            return self.reset()
        if np.iscomplexobj(action) or np.asarray(action).dtype.kind in "bUSOV":
            raise TypeError(f"action must hold {ACTION_DIM + 1} real numbers (7 floats and the skill), "
                            f"got dtype {np.asarray(action).dtype}")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM + 1,):
            raise ValueError(f"action must have shape ({ACTION_DIM + 1},) (7 floats and the skill), got {action.shape}")
        skill = skill_index(action[ACTION_DIM], f"action[{ACTION_DIM}] (the skill)", integral_floats=True)
        result = self.task.step(action[:ACTION_DIM], skill)
        obs = self._observation(result["skill_done"])
        if result["terminated"]:
            self._needs_reset = True
            return dm_env.termination(result["reward"], obs)
        if result["truncated"]:
            self._needs_reset = True
            return dm_env.truncation(result["reward"], obs)
        return dm_env.transition(result["reward"], obs)
