"""Gymnasium interface of the one-leg assembly, registered as ``torchrl_test/OneLeg-<Furniture>-v0``.

Every registered piece gets an id (:func:`gym_id`: its name in CamelCase, so ``square_table`` is
``torchrl_test/OneLeg-SquareTable-v0`` and a user's ``my_leg`` ``torchrl_test/OneLeg-MyLeg-v0``):
the built-ins when :mod:`torchrl_test.envs` is imported (or through gymnasium's ``"module:id"``
form), any other piece when :func:`~torchrl_test.envs.furniture.register_furniture` registers it
(through :func:`~torchrl_test.envs.furniture.on_register`). ``gymnasium.make`` then builds the task.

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
import re
import warnings
import zlib

import gymnasium
import numpy as np
from gymnasium import spaces

from torchrl_test.envs.furniture import FurnitureSpec, on_register
from torchrl_test.envs.observations import ACTION_DIM, PROPRIO_DIM, VISION_DIM
from torchrl_test.envs.task import OneLegAssembly, TaskConfig
from torchrl_test.skills import NUM_SKILLS, skill_index

__all__ = ["FurnitureGymEnv", "register_gymnasium_envs", "gym_id", "GYM_IDS"]

#: The Gymnasium id of every registered piece, by name (kept up to date as pieces register).
GYM_IDS: dict[str, str] = {}
#: Pieces every process registers when it imports the package: their ids build the env by name
#: (any other piece's id holds its spec, so a worker process that never registered it can build it).
_BUILT_IN = ("square_table", "stool")
_listening = False


def gym_id(furniture: str | FurnitureSpec) -> str:
    """The Gymnasium id of a piece: ``torchrl_test/OneLeg-<Name>-v0``, its name in CamelCase.

    Examples:
        >>> gym_id("square_table"), gym_id("my_leg")
        ('torchrl_test/OneLeg-SquareTable-v0', 'torchrl_test/OneLeg-MyLeg-v0')
    """
    name = furniture.name if isinstance(furniture, FurnitureSpec) else furniture
    camel = "".join(part[:1].upper() + part[1:] for part in re.split(r"[\W_]+", name) if part)
    return f"torchrl_test/OneLeg-{camel or f'Piece{zlib.crc32(name.encode()):08x}'}-v0"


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


def _register_piece(spec: FurnitureSpec) -> None:
    """Register (or, for a piece registered again with ``overwrite=True``, update) ``spec``'s id."""
    env_id = gym_id(spec)
    owner = next((name for name, other in GYM_IDS.items() if other == env_id), None)
    if owner is not None and owner != spec.name:
        warnings.warn(f"furniture {spec.name!r} gets no Gymnasium id: {env_id} is furniture {owner!r}'s",
                      stacklevel=3)
        return
    furniture = spec.name if spec.name in _BUILT_IN else spec
    if env_id in gymnasium.registry:
        if gymnasium.registry[env_id].kwargs.get("furniture") == furniture:
            GYM_IDS[spec.name] = env_id
            return
        del gymnasium.registry[env_id]
    gymnasium.register(env_id, entry_point=FurnitureGymEnv, kwargs={"furniture": furniture}, max_episode_steps=None)
    GYM_IDS[spec.name] = env_id


def register_gymnasium_envs() -> None:
    """Give every registered piece a Gymnasium id (:func:`gym_id`), now and at each later
    :func:`~torchrl_test.envs.furniture.register_furniture` (idempotent)."""
    global _listening
    if not _listening:
        _listening = True
        on_register(_register_piece)
