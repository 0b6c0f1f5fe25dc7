"""The skill vocabulary, goal layout and goal distances shared by every stage.

The cell evaluates rewards with these distances, the dataset labels goals in this layout, and the
relabeling transforms recompute rewards with the same functions, so there is exactly one
definition of ``d_z(s, g)`` in the project.

A goal (and the *achieved* state it is compared with) is a flat vector in the layout of
:data:`GOAL_FIELDS`: the end-effector pose, the leg pose, the thread depth and the gripper
opening, all in the frame of the furniture top (metres, unit quaternions ``wxyz``).

Examples:
    >>> import torch
    >>> from torchrl_test.skills import Skill, GOAL_DIM, goal_distance
    >>> s = torch.zeros(GOAL_DIM); g = torch.zeros(GOAL_DIM)
    >>> s[3] = g[3] = 1.0; s[10] = g[10] = 1.0        # identity quaternions
    >>> g[7] = 0.1                                     # leg 10 cm away along x
    >>> round(float(goal_distance(s, g, Skill.REACH)), 3)
    1.0
"""

from __future__ import annotations

import enum
from collections.abc import Callable

import numpy as np
import torch

__all__ = [
    "R_PENALTY",
    "ALPHA",
    "segment_return_to_go",
    "skill_index",
    "Skill",
    "SKILL_NAMES",
    "NUM_SKILLS",
    "GOAL_FIELDS",
    "GOAL_DIM",
    "goal_slice",
    "quat_angle",
    "goal_distance",
    "goal_reward",
    "DistanceFn",
    "POSITION_SCALE",
    "ANGLE_SCALE",
    "DEPTH_SCALE",
]


class Skill(enum.IntEnum):
    """The five skills of the paper, in the index order used by every key that stores a skill."""

    PICK = 0
    REACH = 1
    INSERT = 2
    SCREW = 3
    ADJUST = 4

    @classmethod
    def from_name(cls, name: str) -> Skill:
        try:
            return cls[name.upper()]
        except KeyError:
            raise ValueError(f"unknown skill {name!r}; known skills: {SKILL_NAMES}") from None

    @classmethod
    def from_index(cls, index: int) -> Skill:
        try:
            return cls(int(index))
        except ValueError:
            raise ValueError(f"unknown skill index {index}; skills are {dict(enumerate(SKILL_NAMES))}") from None


SKILL_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in Skill)
NUM_SKILLS = len(Skill)


def skill_index(value, key: str = "skill", *, integral_floats: bool = False) -> int:
    """The skill index ``value`` (a Python or NumPy integer, or a one-element integer tensor or
    array) as an ``int`` in ``[0, NUM_SKILLS)``; a ``TypeError`` or ``ValueError`` naming ``key``
    for anything else: floats (unless ``integral_floats`` and the value is a whole number, as the
    dm_env action's last component), booleans, complex numbers, vectors of several skills, or an
    index out of range. Nothing is rounded or truncated.

    Examples:
        >>> skill_index(torch.tensor(2))
        2
        >>> skill_index(1.5)
        Traceback (most recent call last):
        ...
        TypeError: 'skill' must be an integer skill index in [0, 5), got 1.5 (float)
    """
    accepted = f"an integer skill index in [0, {NUM_SKILLS})"
    raw = value
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise ValueError(f"{key!r} must be one {accepted[3:]}, got {value.numel()} values of shape {tuple(value.shape)}")
        dtype, value = value.dtype, value.reshape(()).item()
        if dtype == torch.bool or dtype.is_complex or (dtype.is_floating_point and not integral_floats):
            raise TypeError(f"{key!r} must be {accepted}, got a {dtype} tensor")
    elif hasattr(value, "shape") and hasattr(value, "dtype"):  # a NumPy array or scalar
        if value.size != 1:
            raise ValueError(f"{key!r} must be one {accepted[3:]}, got {value.size} values of shape {tuple(value.shape)}")
        kind = value.dtype.kind
        value = value.reshape(()).item()
        if kind in "bcUSOV" or (kind == "f" and not integral_floats):
            raise TypeError(f"{key!r} must be {accepted}, got {raw!r} (dtype {raw.dtype})")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            isinstance(value, float) and not (integral_floats and value.is_integer())):
        raise TypeError(f"{key!r} must be {accepted}, got {raw!r} ({type(raw).__name__})")
    if not 0 <= value < NUM_SKILLS:
        raise ValueError(f"unknown skill index {value!r} for {key!r}: it must be {accepted}; "
                         f"skills are {dict(enumerate(SKILL_NAMES))}")
    return int(value)

#: name -> (start, stop) of each field in the goal / achieved-state vector.
GOAL_FIELDS: dict[str, tuple[int, int]] = {
    "ee_pos": (0, 3),
    "ee_quat": (3, 7),
    "leg_pos": (7, 10),
    "leg_quat": (10, 14),
    "thread_depth": (14, 15),
    "gripper_width": (15, 16),
}
GOAL_DIM = 16

#: The reward's time penalty and arrival bonus (:func:`goal_reward`). One step costs 1, as much as
#: 10 cm or 1 rad of distance to the goal; the bonus pays for one step, so a segment never earns
#: more than its steps cost and a return ranks episodes by how soon each goal is reached (an
#: extra segment, a retry or a regrasp, lowers it).
R_PENALTY = 1.0
ALPHA = 1.0

#: distance units: 10 cm of position, 1 rad of orientation and 1 cm of thread depth each count 1.
POSITION_SCALE = 10.0
ANGLE_SCALE = 1.0
DEPTH_SCALE = 100.0

DistanceFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def goal_slice(x: torch.Tensor, field: str) -> torch.Tensor:
    """The ``field`` part of goal-layout vectors ``x`` of shape ``[..., GOAL_DIM]``."""
    start, stop = GOAL_FIELDS[field]
    return x[..., start:stop]


def quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Rotation angle (radians, in [0, pi]) between unit quaternions, sign-invariant (tensors or
    NumPy arrays)."""
    if not torch.is_tensor(q1):
        return 2.0 * np.arccos(np.minimum(np.abs((q1 * q2).sum(-1)), 1.0))
    dot = (q1 * q2).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.arccos(dot)


def _norm(x):
    return x.norm(dim=-1) if torch.is_tensor(x) else np.linalg.norm(x, axis=-1)


def _pos(s, g, field):
    return POSITION_SCALE * _norm(goal_slice(s, field) - goal_slice(g, field))


def _ang(s, g, field):
    return ANGLE_SCALE * quat_angle(goal_slice(s, field), goal_slice(g, field))


def _depth(s, g):
    return DEPTH_SCALE * abs(goal_slice(s, "thread_depth") - goal_slice(g, "thread_depth"))[..., 0]


# Which body each skill moves towards its goal: the "relevant body" of the skill.
_PER_SKILL = {
    Skill.PICK: lambda s, g: _pos(s, g, "ee_pos") + _ang(s, g, "ee_quat"),
    Skill.REACH: lambda s, g: _pos(s, g, "leg_pos") + _ang(s, g, "leg_quat"),
    Skill.INSERT: lambda s, g: _pos(s, g, "leg_pos") + _ang(s, g, "leg_quat"),
    Skill.SCREW: lambda s, g: _depth(s, g) + _pos(s, g, "leg_pos"),
    Skill.ADJUST: lambda s, g: _ang(s, g, "ee_quat") + _pos(s, g, "ee_pos"),
}


def goal_distance(achieved: torch.Tensor, goal: torch.Tensor, skill) -> torch.Tensor:
    """The paper's ``d_z(s, g)`` for goal-layout vectors.

    Args:
        achieved: ``[..., GOAL_DIM]`` achieved state ``s``.
        goal: ``[..., GOAL_DIM]`` goal ``g`` (broadcastable to ``achieved``).
        skill: an int, a :class:`Skill`, or an integer tensor of shape ``[...]`` giving the skill
            of each row.

    Returns:
        A tensor of shape ``[...]``. NumPy arrays ``achieved`` and ``goal`` with an integer
        ``skill`` give a NumPy array (the cell's per-step reward, without a tensor's dispatch
        cost per operation: the same formula, within float64 rounding of the tensor's).
    """
    if achieved.shape[-1] != GOAL_DIM or goal.shape[-1] != GOAL_DIM:
        raise ValueError(
            f"goal_distance expects vectors of size {GOAL_DIM} in the last dimension, got "
            f"achieved {tuple(achieved.shape)} and goal {tuple(goal.shape)}"
        )
    if isinstance(achieved, np.ndarray) and isinstance(goal, np.ndarray) and not torch.is_tensor(skill):
        achieved, goal = np.broadcast_arrays(achieved, goal)
        return _PER_SKILL[Skill(int(skill))](achieved, goal)
    achieved, goal = torch.broadcast_tensors(torch.as_tensor(achieved), torch.as_tensor(goal))
    if not torch.is_tensor(skill):
        return _PER_SKILL[Skill(int(skill))](achieved, goal)
    skill = skill.to(torch.long).expand(achieved.shape[:-1])
    if ((skill < 0) | (skill >= NUM_SKILLS)).any():
        raise ValueError(f"skill indices must lie in [0, {NUM_SKILLS}), got {skill.unique().tolist()}")
    out = torch.zeros(achieved.shape[:-1], dtype=achieved.dtype, device=achieved.device)
    for z, fn in _PER_SKILL.items():
        mask = skill == z
        if mask.any():
            out = torch.where(mask, fn(achieved, goal), out)
    return out


def goal_reward(
    achieved: torch.Tensor,
    goal: torch.Tensor,
    skill,
    *,
    r_penalty: float = R_PENALTY,
    alpha: float = ALPHA,
    tolerance: float = 0.1,
    reached: torch.Tensor | None = None,
    distance_fn: DistanceFn | None = None,
) -> torch.Tensor:
    """The paper's goal-conditioned reward ``r(s, g; z) = -r_penalty - d_z(s, g) + alpha 1[s reaches g]``.

    ``reached`` overrides the arrival test ``d_z(s, g) <= tolerance`` (the cell passes its
    termination function ``beta_z(s)`` there).

    Examples:
        >>> import torch
        >>> s = torch.zeros(16); s[3] = s[10] = 1.0
        >>> round(float(goal_reward(s, s, 0)), 3)  # at the goal: penalty plus bonus
        0.0
        >>> s[0] = 0.05                                   # 5 cm from it
        >>> round(float(goal_reward(s, torch.zeros(16).index_fill(0, torch.tensor([3, 10]), 1.0), 0)), 3)
        -1.5
    """
    d = (distance_fn or goal_distance)(achieved, goal, skill)
    if reached is None:
        reached = d <= tolerance
    if not torch.is_tensor(d):
        return -r_penalty - d + alpha * np.asarray(reached, dtype=d.dtype).reshape(d.shape)
    return -r_penalty - d + alpha * reached.to(d.dtype).reshape(d.shape)


def segment_return_to_go(reward: torch.Tensor, segment: torch.Tensor) -> torch.Tensor:
    """The reward-to-go of flat ``[N]`` steps within their skill segment: ``R_t`` sums the rewards
    from step ``t`` to the last step of its segment (the paper's segments: ``segment`` holds each
    step's segment id, the steps of a segment contiguous). ``reward`` is ``[N]`` or ``[N, 1]``;
    the result has its shape and dtype.

    Examples:
        >>> import torch
        >>> segment_return_to_go(torch.tensor([-1.0, -1.0, 0.0, -2.0, 1.0]), torch.tensor([0, 0, 0, 1, 1])).tolist()
        [-2.0, -1.0, 0.0, -1.0, 1.0]
    """
    flat = reward.reshape(-1).double()
    segment = segment.reshape(-1)
    if segment.shape != flat.shape:
        raise ValueError(f"segment_return_to_go: {tuple(segment.shape)} segment ids for {flat.numel()} rewards")
    n = flat.numel()
    suffix = torch.cat([flat.flip(0).cumsum(0).flip(0), flat.new_zeros(1)])
    last = torch.ones(n, dtype=torch.bool, device=flat.device)
    last[:-1] = segment[1:] != segment[:-1]
    ends = torch.nonzero(last).squeeze(-1)
    end_of_step = ends[torch.cumsum(torch.cat([last.new_zeros(1), last[:-1]]).long(), 0)]
    return (suffix[:n] - suffix[end_of_step + 1]).to(reward.dtype).reshape(reward.shape)
