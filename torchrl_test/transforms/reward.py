"""The paper's goal-conditioned reward ``r(s, g; z)`` as a TorchRL transform.

The formula lives in :func:`torchrl_test.skills.goal_reward`; this module only reads its inputs
from a TensorDict (a replay-buffer sample, stored data at ``extend`` time, or an env step) and
writes the reward back, under keys that are all configurable.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Unbounded
from torchrl.envs import Transform

from torchrl_test.skills import ALPHA, GOAL_DIM, R_PENALTY, DistanceFn, goal_distance, goal_reward

__all__ = ["GoalConditionedReward", "euclidean_distance", "get_entry", "resolve_distance", "strip_next"]


def euclidean_distance(achieved: torch.Tensor, goal: torch.Tensor, skill=None) -> torch.Tensor:
    """``||achieved - goal||_2`` over the last dimension: the default distance of a skill-free
    (single-task) transform, for goals of any size."""
    return (achieved - goal).norm(dim=-1)


def takes_skill(fn: Callable) -> bool:
    """Whether ``fn`` accepts a third positional argument (the skill)."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return True
    n = 0
    for p in sig.parameters.values():
        if p.kind == p.VAR_POSITIONAL:
            return True
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
            n += 1
    return n >= 3


class _WithoutSkill:
    """``fn(achieved, goal)`` called as a ``(achieved, goal, skill)`` distance (picklable)."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, achieved, goal, skill=None):
        return self.fn(achieved, goal)


def resolve_distance(distance_fn: Callable | None, skill_key: NestedKey | None) -> tuple[Callable, bool]:
    """``(distance, needs_skill)``: the ``(achieved, goal, skill)`` distance a transform calls and
    whether it must read the skill entry.

    - ``skill_key=None`` (single task, no skill entry): ``distance_fn`` (called with ``skill=None``
      if it takes one), by default :func:`euclidean_distance`;
    - a ``distance_fn`` of two arguments ``(achieved, goal)``: the skill is never read;
    - otherwise ``distance_fn`` (by default the cell's :func:`~torchrl_test.skills.goal_distance`,
      for 16-dimensional goals), with the skill read from ``skill_key``.
    """
    if distance_fn is not None and not takes_skill(distance_fn):
        return _WithoutSkill(distance_fn), False
    if skill_key is None:
        return (distance_fn or euclidean_distance), False
    return (distance_fn or goal_distance), True


def skill_missing_error(who: str, skill_key: NestedKey) -> KeyError:
    return KeyError(
        f"{who} needs the skill entry {skill_key!r}, which is missing from the input tensordict. For "
        f"single-task data without skills pass skill_key=None (the distance is then Euclidean, or "
        f"distance_fn=(achieved, goal) -> distance), or give distance_fn= a function of (achieved, goal); "
        f"if your data stores the skill under another key, pass skill_key=<that key>."
    )


def check_default_distance(distance_fn, achieved: torch.Tensor, who: str) -> None:
    """The cell's distance only reads 16-dimensional goals: any other size gets an error saying what to pass."""
    if distance_fn is goal_distance and achieved.shape[-1] != GOAL_DIM:
        raise ValueError(
            f"{who}: the default distance is the cell's per-skill goal_distance, which reads goals of "
            f"{GOAL_DIM} entries (torchrl_test.skills.GOAL_FIELDS), got {achieved.shape[-1]}. Pass "
            f"distance_fn=<(achieved, goal[, skill]) -> distance> for your goal layout, or skill_key=None "
            f"for a skill-free Euclidean distance."
        )


def get_entry(tensordict: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
    """``tensordict[key]``, or a :class:`KeyError` that names the key and the component."""
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"{who} needs the entry {key!r}, which is missing from the input tensordict; "
            "pass the key under which your data stores it to the constructor (or set_keys)."
        )
    return value


def strip_next(key: NestedKey) -> NestedKey:
    """``("next", *rest)`` -> ``rest``; any other key is returned unchanged."""
    key = unravel_key(key)
    if isinstance(key, tuple) and key[0] == "next":
        return key[1:] if len(key) > 2 else key[1]
    return key


def check_goal_shape(achieved: torch.Tensor, goal: torch.Tensor, achieved_key, goal_key, who):
    """A goal must have the same trailing (feature) shape as the achieved state it is compared with."""
    if goal.shape[-1:] != achieved.shape[-1:] or goal.shape[:-1] != achieved.shape[: goal.ndim - 1]:
        raise ValueError(
            f"{who}: the goal {goal_key!r} has shape {tuple(goal.shape)}, which does not match the "
            f"achieved state {achieved_key!r} of shape {tuple(achieved.shape)}; they must share the "
            "batch dimensions and the goal size in the last dimension."
        )


class GoalConditionedReward(Transform):
    """Writes ``r(s, g; z) = -r_penalty - d_z(s, g) + alpha * 1[d_z(s, g) <= tolerance]``.

    ``s`` is the achieved state *after* the step (``("next", "state", "achieved")``), ``g`` the
    goal and ``z`` the skill of the step. The distance is pluggable: any callable
    ``(achieved, goal, skill) -> [...]`` works, so the transform serves datasets with other goal
    layouts; by default it is :func:`torchrl_test.skills.goal_distance` (16-dimensional goals).

    **Single task, no skill entry**: pass ``skill_key=None``; the distance is then
    :func:`euclidean_distance` (or ``distance_fn``, called with ``skill=None``). A ``distance_fn``
    of two arguments ``(achieved, goal)`` never reads the skill either. Keys are configurable for
    any layout, e.g. ``GoalConditionedReward(skill_key=None, achieved_key=("next", "achieved_goal"),
    goal_key="desired_goal")``.

    Where it runs:

    - on a replay-buffer sample or any TensorDict (``forward``);
    - when data is written to a replay buffer (``inv``, called by ``extend``), like TorchRL's
      :class:`~torchrl.envs.Reward2GoTransform`;
    - on an env (``TransformedEnv``): after each step, from the keys of the step's output (the
      ``"next"`` prefix of ``achieved_key`` and ``reward_key`` is dropped there; the goal and
      skill are read from the step output, or from the input when the env does not emit them).

    Args:
        r_penalty (float): the time penalty. Defaults to :data:`~torchrl_test.skills.R_PENALTY` (1).
        alpha (float): the arrival bonus. Defaults to :data:`~torchrl_test.skills.ALPHA` (1).
        tolerance (float): the distance under which the goal counts as reached. Defaults to ``0.1``.
        distance_fn (callable, optional): ``d_z``: ``(achieved, goal, skill) -> [...]`` or
            ``(achieved, goal) -> [...]``. Defaults to :func:`torchrl_test.skills.goal_distance`,
            or :func:`euclidean_distance` when ``skill_key=None``.

    Keyword Args:
        achieved_key (NestedKey): defaults to ``("next", "state", "achieved")``.
        goal_key (NestedKey): defaults to ``"goal"``.
        skill_key (NestedKey, optional): defaults to ``"skill"``; ``None`` for skill-free data.
        reward_key (NestedKey): where the reward is written. Defaults to ``("next", "reward")``.
        reached_key (NestedKey, optional): a boolean entry that overrides the arrival test (for
            instance ``("next", "skill_done")``, the cell's ``beta_z``). Defaults to ``None``.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> td = synthetic_trajectories(num_episodes=1, seed=0)
        >>> t = GoalConditionedReward(reached_key=("next", "skill_done"))
        >>> out = t(td.clone())
        >>> bool(torch.allclose(out["next", "reward"], td["next", "reward"], atol=1e-5))
        True
        >>> t.set_keys(reward_key="my_reward")(td.clone())["my_reward"].shape == td["next", "reward"].shape
        True
        >>> from tensordict import TensorDict
        >>> single_task = TensorDict({"desired_goal": torch.zeros(2, 3), "next": {"achieved_goal": torch.ones(2, 3)}}, [2])
        >>> GoalConditionedReward(skill_key=None, achieved_key=("next", "achieved_goal"),
        ...                       goal_key="desired_goal")(single_task)["next", "reward"].shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        r_penalty: float = R_PENALTY,
        alpha: float = ALPHA,
        tolerance: float = 0.1,
        distance_fn: DistanceFn | Callable | None = None,
        *,
        achieved_key: NestedKey = ("next", "state", "achieved"),
        goal_key: NestedKey = "goal",
        skill_key: NestedKey | None = "skill",
        reward_key: NestedKey = ("next", "reward"),
        reached_key: NestedKey | None = None,
    ):
        super().__init__(in_keys=[], out_keys=[])
        self.r_penalty = float(r_penalty)
        self.alpha = float(alpha)
        self.tolerance = float(tolerance)
        self._distance_arg = distance_fn
        self.achieved_key = unravel_key(achieved_key)
        self.goal_key = unravel_key(goal_key)
        self.skill_key = None if skill_key is None else unravel_key(skill_key)
        self.reward_key = unravel_key(reward_key)
        self.reached_key = None if reached_key is None else unravel_key(reached_key)
        self._sync_keys()

    def set_keys(self, **keys: NestedKey) -> GoalConditionedReward:
        """Changes the keys read and written (``achieved_key=...``, ``reward_key=...``); returns ``self``."""
        allowed = {"achieved_key", "goal_key", "skill_key", "reward_key", "reached_key"}
        for name, key in keys.items():
            if name not in allowed:
                raise ValueError(f"unknown key name {name!r}; expected one of {sorted(allowed)}")
            setattr(self, name, None if key is None else unravel_key(key))
        self._sync_keys()
        return self

    def _sync_keys(self):
        self.distance_fn, self.needs_skill = resolve_distance(self._distance_arg, self.skill_key)
        # Env-relative (no "next" prefix), as TransformedEnv checks them against the step's specs.
        skill = [self.skill_key] if self.needs_skill else []
        self.in_keys = [strip_next(self.achieved_key), self.goal_key, *skill] + (
            [strip_next(self.reached_key)] if self.reached_key is not None else []
        )
        self.out_keys = [strip_next(self.reward_key)]

    def reward(
        self,
        achieved: torch.Tensor,
        goal: torch.Tensor,
        skill: torch.Tensor | None = None,
        reached: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The reward tensor of shape ``[..., 1]`` for achieved states and goals of shape ``[..., D]``."""
        check_goal_shape(achieved, goal, self.achieved_key, self.goal_key, type(self).__name__)
        check_default_distance(self.distance_fn, achieved, type(self).__name__)
        if reached is not None:
            reached = reached.reshape(achieved.shape[:-1])
        r = goal_reward(
            achieved,
            goal,
            skill,
            r_penalty=self.r_penalty,
            alpha=self.alpha,
            tolerance=self.tolerance,
            reached=reached,
            distance_fn=self.distance_fn,
        )
        return r.unsqueeze(-1)

    def _compute(self, source: TensorDictBase, fallback: TensorDictBase | None, keys) -> torch.Tensor:
        achieved_key, goal_key, skill_key, reached_key = keys
        who = type(self).__name__

        def read(key):
            if fallback is not None and key not in source.keys(True, True):
                return get_entry(fallback, key, who)
            return get_entry(source, key, who)

        achieved = read(achieved_key)
        goal = read(goal_key)
        skill = None
        if self.needs_skill:
            try:
                skill = read(skill_key)
            except KeyError:
                raise skill_missing_error(who, skill_key) from None
            if skill.shape != achieved.shape[:-1]:
                skill = skill.reshape(achieved.shape[:-1])
        reached = None if reached_key is None else read(reached_key)
        return self.reward(achieved, goal, skill, reached)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = (self.achieved_key, self.goal_key, self.skill_key, self.reached_key)
        tensordict.set(self.reward_key, self._compute(tensordict, None, keys))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is not None:
            # On an env, inv runs on the action before the step: nothing to do there.
            return tensordict
        return self.forward(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        keys = (
            strip_next(self.achieved_key),
            self.goal_key,
            self.skill_key,
            None if self.reached_key is None else strip_next(self.reached_key),
        )
        next_tensordict.set(strip_next(self.reward_key), self._compute(next_tensordict, tensordict, keys))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def transform_reward_spec(self, reward_spec):
        key = strip_next(self.reward_key)
        if key not in reward_spec.keys(True, True):
            reward_spec[key] = Unbounded(shape=(*reward_spec.shape, 1), device=reward_spec.device)
        return reward_spec

    def __repr__(self):
        return (
            f"{type(self).__name__}(r_penalty={self.r_penalty}, alpha={self.alpha}, "
            f"tolerance={self.tolerance}, achieved_key={self.achieved_key}, goal_key={self.goal_key}, "
            f"skill_key={self.skill_key}, reward_key={self.reward_key})"
        )
