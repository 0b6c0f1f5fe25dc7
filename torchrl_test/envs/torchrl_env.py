"""TorchRL interface of the one-leg assembly: :class:`FurnitureEnv`.

Keys (the contract every later stage reads):

- inputs: ``"action"`` (7 floats in [-1, 1]: position delta, rotation vector, gripper) and
  ``"skill"`` (the index of the skill being executed, see :class:`torchrl_test.skills.Skill`);
- observations: ``("observation", "proprio" | "vision" | "tactile" [| "pixels"])``, the
  vectors' fields named by :data:`~torchrl_test.envs.observations.PROPRIO` and
  :data:`~torchrl_test.envs.observations.VISION`;
- privileged truth, never needed by a policy: ``("state", "leg_pose" | "top_pose" |
  "thread_depth" | "achieved")``;
- ``"goal"`` (the current skill's goal in goal layout), ``"skill_done"``, ``"success"``,
  ``"safety"`` (a :class:`~torchrl_test.envs.safety.SafetyRule` index), ``"diverged"``,
  ``"timestep"``, plus ``"reward"``, ``"done"``, ``"terminated"``, ``"truncated"`` under
  ``"next"`` after a step.

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from torchrl_test.envs import FurnitureEnv
    >>> env = FurnitureEnv("square_table", seed=0)
    >>> check_env_specs(env, seed=0)
    >>> td = env.rollout(3)
    >>> td["next", "observation", "tactile"].shape
    torch.Size([3, 2, 4, 9, 7])
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_test.envs.furniture import FurnitureSpec, get_furniture
from torchrl_test.envs.observations import ACTION_DIM, PROPRIO, VISION
from torchrl_test.envs.safety import SafetyRule
from torchrl_test.envs.task import OneLegAssembly, TaskConfig
from torchrl_test.skills import GOAL_DIM, NUM_SKILLS, SKILL_NAMES, skill_index

__all__ = ["FurnitureEnv"]


class FurnitureEnv(EnvBase):
    """One-leg furniture assembly with tactile sensing, as a TorchRL environment.

    A step reads ``"action"`` (7 real numbers; components outside ``[-1, 1]`` are clipped to the
    bounds by the cell) and ``"skill"`` (one integer skill index in ``[0, 5)``; floats, booleans
    and vectors of several skills are refused, not truncated).

    Args:
        furniture: registered furniture name (``"square_table"``, ``"stool"``, or one of
            :func:`~torchrl_test.envs.furniture.register_furniture`) or a spec.
        embodiment: ``"floating"`` (default, fastest) or ``"jaco"``.
        vision_noise: standard deviation of the camera's position estimate, metres.
        pixels: add ``("observation", "pixels")`` RGB frames of ``pixels_size``.
        max_steps: policy steps per episode (default: ``task_config``'s ``max_steps``, whose
            default ``None`` is the piece's :func:`~torchrl_test.envs.task.step_cap`).
        task_config: full :class:`~torchrl_test.envs.task.TaskConfig` (``vision_noise`` and
            ``max_steps`` override it).
        seed: seed of the initial-state and sensor-noise generator.
        initial_states: optional fixed list of initial states (see
            :meth:`OneLegAssembly.sample_initial_state`), consumed in order at each reset, so
            that several methods meet the same episodes.
    """

    batch_locked = True

    def __init__(self, furniture: str | FurnitureSpec = "square_table", embodiment: str = "floating", *,
                 vision_noise: float | None = None, pixels: bool = False, pixels_size=(84, 84),
                 max_steps: int | None = None, task_config: TaskConfig | None = None, seed: int | None = None,
                 initial_states: list[dict] | None = None, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.furniture = get_furniture(furniture)
        # A copy: the overrides below must not leak into the caller's config.
        config = copy.deepcopy(task_config) if task_config is not None else TaskConfig()
        if vision_noise is not None:
            config.cell.vision_noise = vision_noise
        if max_steps is not None:
            if max_steps < 1:
                raise ValueError(f"max_steps must be >= 1, got {max_steps}")
            config.max_steps = max_steps
        self.task = OneLegAssembly(self.furniture, embodiment, config, pixels=pixels, pixels_size=pixels_size)
        self.embodiment = embodiment
        self.initial_states = list(initial_states) if initial_states is not None else None
        self._episode = 0
        self._make_specs()
        self._rng = np.random.default_rng(seed)

    def _make_specs(self) -> None:
        task = self.task
        obs = Composite(
            proprio=Unbounded(shape=(PROPRIO.dim,)),
            vision=Unbounded(shape=(VISION.dim,)),
            tactile=Unbounded(shape=task.tactile_shape),
        )
        if task.pixels:
            h, w = task.pixels_size
            obs["pixels"] = Bounded(0, 255, shape=(3, h, w), dtype=torch.uint8)
        state = Composite(
            leg_pose=Unbounded(shape=(7,)),
            top_pose=Unbounded(shape=(7,)),
            thread_depth=Unbounded(shape=(1,)),
            achieved=Unbounded(shape=(GOAL_DIM,)),
        )
        flag = lambda: Categorical(2, shape=(1,), dtype=torch.bool)  # noqa: E731
        self.observation_spec = Composite(
            observation=obs,
            state=state,
            goal=Unbounded(shape=(GOAL_DIM,)),
            skill_done=flag(),
            success=flag(),
            diverged=flag(),
            safety=Categorical(len(SafetyRule), shape=(1,), dtype=torch.int64),
            timestep=Unbounded(shape=(), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,))
        self.full_action_spec["skill"] = Categorical(NUM_SKILLS, shape=(), dtype=torch.int64)
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag())

    # -- EnvBase API ---------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _observe(self, goal: np.ndarray, achieved: np.ndarray | None = None, **flags) -> TensorDict:
        task = self.task
        obs = {k: torch.from_numpy(v) for k, v in task.observation().items()}
        state = {k: torch.from_numpy(v) for k, v in task.state(achieved).items()}
        out = {
            "observation": obs,
            "state": state,
            "goal": torch.from_numpy(goal.astype(np.float32)),
            "timestep": torch.from_numpy(np.array(task.steps, dtype=np.int64)),
        }
        for key, value in flags.items():
            out[key] = torch.from_numpy(np.array([value], dtype=np.int64 if key == "safety" else np.bool_))
        return TensorDict(out, batch_size=[], device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        initial = None
        if self.initial_states is not None:
            if self._episode >= len(self.initial_states):
                raise IndexError(f"all {len(self.initial_states)} fixed initial states have been used")
            initial = self.initial_states[self._episode]
        self._episode += 1
        self.task.reset(self._rng, initial)
        return self._observe(self.task.goal(0), skill_done=False, success=False, diverged=False, safety=0,
                             done=False, terminated=False, truncated=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action", None)
        if action is None:
            raise KeyError("FurnitureEnv.step: the input tensordict has no 'action' key")
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"'action' must have shape ({ACTION_DIM},), got {tuple(action.shape)}")
        if action.dtype.is_complex or action.dtype == torch.bool:
            raise TypeError(f"'action' must hold {ACTION_DIM} real numbers in [-1, 1], got a {action.dtype} tensor")
        values = action.detach().cpu().numpy()
        if not np.isfinite(values).all():
            raise ValueError(f"'action' contains NaN or inf: {values.tolist()}")
        skill = tensordict.get("skill", None)
        if skill is None:
            raise KeyError(f"FurnitureEnv.step: the input tensordict has no 'skill' key (one of {SKILL_NAMES})")
        skill = skill_index(skill, "skill")
        result = self.task.step(values, skill)
        out = self._observe(
            result["goal"], result["achieved"], skill_done=result["skill_done"], success=result["success"], diverged=result["diverged"],
            safety=result["safety"], terminated=result["terminated"], truncated=result["truncated"],
            done=result["terminated"] or result["truncated"],
        )
        out["reward"] = torch.from_numpy(np.array([result["reward"]], dtype=np.float32))
        return out

    # -- conveniences --------------------------------------------------------------------
    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """An RGB frame of the cell from the fixed camera."""
        return self.task.cell.render(width=width, height=height)
