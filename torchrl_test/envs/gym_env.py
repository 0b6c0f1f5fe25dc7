"""Gymnasium interface of the one-leg assembly, registered as ``torchrl_test/OneLeg-<Furniture>-v0``.

Registration happens when :mod:`torchrl_test.envs` is imported (or through gymnasium's
``"module:id"`` form), after which ``gymnasium.make`` builds the task.

Examples:
    >>> import gymnasium
    >>> import torchrl_test.envs
    >>> env = gymnasium.make("torchrl_test/OneLeg-SquareTable-v0")
    >>> obs, info = env.reset(seed=0)
    >>> sorted(obs)
    ['proprio', 'skill_done', 'tactile', 'vision']
    >>> action = {"action": env.action_space["action"].sample(), "skill": 0}
    >>> obs, reward, terminated, truncated, info = env.step(action)
    >>> info["safety"]
    0
"""

from __future__ import annotations

import copy

import gymnasium
import numpy as np
from gymnasium import spaces

from torchrl_test.envs.furniture import FurnitureSpec
from torchrl_test.envs.observations import ACTION_DIM, PROPRIO_DIM, VISION_DIM
from torchrl_test.envs.task import OneLegAssembly, TaskConfig
from torchrl_test.skills import NUM_SKILLS, skill_index

__all__ = ["FurnitureGymEnv", "register_gymnasium_envs", "GYM_IDS"]

GYM_IDS = {"square_table": "torchrl_test/OneLeg-SquareTable-v0", "stool": "torchrl_test/OneLeg-Stool-v0"}


class FurnitureGymEnv(gymnasium.Env):
    """The task as a ``gymnasium.Env`` with ``Dict`` observation and action spaces.

    Actions are ``{"action": float32[7] in [-1, 1], "skill": int}``; the privileged state and
    the skill goal are in ``info``. Action components outside ``[-1, 1]`` are clipped to the bounds
    by the cell; a skill that is not an integer index in ``[0, 5)`` (a float, a vector) is refused,
    and so is a step before the first :meth:`reset`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, furniture: str | FurnitureSpec = "square_table", embodiment: str = "floating", *,
                 vision_noise: float | None = None, max_steps: int | None = None, render_mode: str | None = None,
                 task_config: TaskConfig | None = None):
        # A copy: the overrides below must not leak into the caller's config.
        config = copy.deepcopy(task_config) if task_config is not None else TaskConfig()
        if vision_noise is not None:
            config.cell.vision_noise = vision_noise
        if max_steps is not None:
            if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
                raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
            config.max_steps = max_steps
        self.task = OneLegAssembly(furniture, embodiment, config)
        self.render_mode = render_mode
        self.observation_space = spaces.Dict({
            "proprio": spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32),
            "vision": spaces.Box(-np.inf, np.inf, (VISION_DIM,), np.float32),
            "tactile": spaces.Box(-np.inf, np.inf, self.task.tactile_shape, np.float32),
            "skill_done": spaces.MultiBinary(1),
        })
        self.action_space = spaces.Dict({
            "action": spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
            "skill": spaces.Discrete(NUM_SKILLS),
        })
        self._rng = np.random.default_rng()
        self._started = False

    def _obs(self, skill_done: bool) -> dict:
        obs = self.task.observation()
        obs["skill_done"] = np.array([skill_done], dtype=np.int8)
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode (``options={"initial_state": ...}`` fixes the initial state)."""
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.task.reset(self._rng, (options or {}).get("initial_state"))
        self._started = True
        return self._obs(False), {"state": self.task.state(), "goal": self.task.goal(0)}

    def step(self, action):
        """One policy step; ``info`` holds the safety rule, success, state and skill goal."""
        if not self._started:
            raise RuntimeError("FurnitureGymEnv.step called before reset(): call env.reset() first")
        if not isinstance(action, dict) or not {"action", "skill"} <= set(action):
            got = sorted(action) if isinstance(action, dict) else type(action).__name__
            raise KeyError(f"FurnitureGymEnv.step needs an action dict with keys 'action' and 'skill', got {got}")
        result = self.task.step(np.asarray(action["action"]), skill_index(action["skill"], "skill"))
        info = {k: result[k] for k in ("safety", "success", "diverged", "skill_done", "ticks")}
        info.update(state=self.task.state(), goal=result["goal"])
        return self._obs(result["skill_done"]), result["reward"], result["terminated"], result["truncated"], info

    def render(self):
        """An RGB frame from the fixed camera."""
        return self.task.cell.render()


def register_gymnasium_envs() -> None:
    """Register the built-in furniture with Gymnasium (idempotent)."""
    for furniture, env_id in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=FurnitureGymEnv, kwargs={"furniture": furniture},
                               max_episode_steps=None)
