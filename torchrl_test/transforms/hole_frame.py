"""Observations and actions in the hole's frame: the frame whose z axis is the hole's axis.

The cell's observations and actions are in the world frame. On the square table every hole
stands upright, so a policy learns to insert and screw along (and about) the world's vertical;
on the stool the holes lean 8 degrees and the same learned motions push the thread askew.
Read in the *hole frame* (the world turned by the shortest rotation that carries the world's z
axis onto the estimated hole axis: no turn about the vertical, so the yaw of the parts stays
as it was), a tilted hole looks upright and an insertion along its axis is an action along z,
as on the square table, where the hole frame is the world frame up to the camera's estimate.
The frame comes from ``vision``'s hole orientation estimate (never the privileged state).

:func:`to_hole_frame` rotates every world-frame vector and orientation of the observations
(:data:`HOLE_FRAME_VECTORS`, :data:`HOLE_FRAME_QUATS`) and of the action into the frame of the
same step; :func:`action_to_world` turns an action back; :class:`HoleFrameActor` wraps a policy
that was trained on such data so that it reads and writes world-frame tensordicts.

The pick is the one skill whose geometry is not the hole's: the leg stands upright in a level
rack, and a pick learned on the square table descends along the hole frame's z, 8 degrees off
the stool's upright bar (about 10 mm beside it at the grasp). The frame ``"skill"`` keeps the
steps of :data:`WORLD_FRAME_SKILLS` in the world's frame and reads the others in the hole's:
each step by its own skill label (``world_skills`` of :func:`to_hole_frame` and
:class:`HoleFrameActor`).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_test.envs.task import PROPRIO_DIM, VISION_DIM, VISION_HOLE_QUAT
    >>> vision = torch.zeros(1, VISION_DIM)
    >>> vision[0, VISION_HOLE_QUAT] = torch.tensor([0.9962, 0.0, 0.0872, 0.0])  # 10 degrees about y
    >>> td = TensorDict({("observation", "vision"): vision, ("observation", "proprio"): torch.zeros(1, PROPRIO_DIM),
    ...                  "action": torch.tensor([[-0.0868, 0.0, -0.4924, 0.0, 0.0, 0.0, 1.0]])}, [1])  # down the axis
    >>> in_hole_frame = to_hole_frame(td)["action"]
    >>> [round(v, 3) for v in in_hole_frame[0, :3].tolist()]
    [0.0, 0.0, -0.5]
    >>> torch.allclose(action_to_world(in_hole_frame, vision), td["action"], atol=1e-4)
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

from torchrl_test.envs.task import (
    PROPRIO_DIM,
    PROPRIO_TCP_ANG_VEL,
    PROPRIO_TCP_LIN_VEL,
    PROPRIO_TCP_POS,
    PROPRIO_TCP_QUAT,
    VISION_AXIS_TURN,
    VISION_DIM,
    VISION_HOLE_FROM_TOOL,
    VISION_HOLE_POS,
    VISION_HOLE_QUAT,
    VISION_LEG_FROM_TOOL,
    VISION_LEG_QUAT,
    VISION_TIP_OFFSET,
)
from torchrl_test.skills import Skill

__all__ = ["FRAMES", "HOLE_FRAME_QUATS", "HOLE_FRAME_VECTORS", "WORLD_FRAME_SKILLS", "HoleFrameActor",
           "action_to_world", "check_frame", "frame_tilt", "hole_tilt", "to_hole_frame", "world_skills_of"]

#: The frames a learned method can read and act in: the world's, the hole's (this module), or
#: each skill's own (``"skill"``: the world's for :data:`WORLD_FRAME_SKILLS`, the hole's otherwise).
FRAMES = ("world", "hole", "skill")
#: The skills the frame ``"skill"`` reads in the world's frame: the pick, from a level rack.
WORLD_FRAME_SKILLS = (int(Skill.PICK),)
#: World-frame 3-vectors of each observation modality (positions, offsets, velocities, turns).
HOLE_FRAME_VECTORS = {
    "proprio": (PROPRIO_TCP_POS, PROPRIO_TCP_LIN_VEL, PROPRIO_TCP_ANG_VEL),
    "vision": (VISION_LEG_FROM_TOOL, VISION_HOLE_POS, VISION_HOLE_FROM_TOOL, VISION_AXIS_TURN, VISION_TIP_OFFSET),
}
#: World-frame orientations (quaternions, w first) of each observation modality.
HOLE_FRAME_QUATS = {"proprio": (PROPRIO_TCP_QUAT,), "vision": (VISION_LEG_QUAT, VISION_HOLE_QUAT)}
_LAYOUT = {"proprio": PROPRIO_DIM, "vision": VISION_DIM}
#: The action's world-frame parts: the tool's translation and its rotation vector.
_ACTION_VECTORS = (slice(0, 3), slice(3, 6))


def check_frame(frame: str) -> str:
    """``frame`` if it is one of :data:`FRAMES`, else a ``ValueError``."""
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    return frame


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def _rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``v`` rotated by the unit quaternion ``q`` (broadcast over leading dims)."""
    u, w = q[..., 1:], q[..., :1]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def hole_tilt(hole_quat: torch.Tensor) -> torch.Tensor:
    """The shortest rotation (unit quaternion, w first) that carries the world's z axis onto the
    axis of the hole orientation ``hole_quat`` ``[..., 4]``; identity where the estimate is zero."""
    norm = hole_quat.norm(dim=-1, keepdim=True)
    q = torch.where(norm > 1e-6, hole_quat / norm.clamp_min(1e-6), hole_quat.new_tensor([1.0, 0.0, 0.0, 0.0]))
    z = torch.zeros_like(q[..., 1:])
    z[..., 2] = 1.0
    axis = _rotate(q, z)
    # Half-way quaternion (1 + z.a, z x a): the rotation by the angle between z and a about z x a.
    half = torch.cat([1.0 + axis[..., 2:3], torch.cross(z, axis, dim=-1)], -1)
    length = half.norm(dim=-1, keepdim=True)
    # An axis pointing straight down has no single shortest turn: keep the world frame there.
    identity = half.new_tensor([1.0, 0.0, 0.0, 0.0]).expand_as(half)
    return torch.where(length > 1e-9, half / length.clamp_min(1e-9), identity)


def _turn(x: torch.Tensor, tilt: torch.Tensor, vectors, quats=()) -> torch.Tensor:
    x = x.clone()
    for s in vectors:
        x[..., s] = _rotate(tilt, x[..., s].to(tilt.dtype)).to(x.dtype)
    for s in quats:
        x[..., s] = _quat_mul(tilt, x[..., s].to(tilt.dtype)).to(x.dtype)
    return x


def world_skills_of(frame: str) -> tuple[int, ...]:
    """The skills whose steps ``frame`` keeps in the world's frame (``"hole"``: none)."""
    return WORLD_FRAME_SKILLS if check_frame(frame) == "skill" else ()


def frame_tilt(vision: torch.Tensor, skill: torch.Tensor | None = None,
               world_skills: Sequence[int] = ()) -> torch.Tensor:
    """The rotation (unit quaternion ``[..., 4]``, float64) from each step's frame to the world:
    the :func:`hole_tilt` of ``vision``'s hole estimate, the identity where ``skill`` (one label
    per step, ``vision.shape[:-1]``) is one of ``world_skills``."""
    tilt = hole_tilt(vision[..., VISION_HOLE_QUAT].double())
    if not world_skills:
        return tilt
    if skill is None:
        raise KeyError(f"a frame that keeps the skills {list(world_skills)} in the world's needs each step's skill label")
    if skill.numel() != tilt[..., 0].numel():
        raise ValueError(f"the skill labels have shape {tuple(skill.shape)}, the steps {tuple(tilt.shape[:-1])}")
    world = torch.isin(skill.reshape(tilt.shape[:-1]), torch.as_tensor(list(world_skills), device=skill.device))
    return torch.where(world[..., None], tilt.new_tensor([1.0, 0.0, 0.0, 0.0]), tilt)


def action_to_world(action: torch.Tensor, vision: torch.Tensor, skill: torch.Tensor | None = None,
                    world_skills: Sequence[int] = ()) -> torch.Tensor:
    """A hole-frame ``action`` ``[..., 7]`` turned into the world frame of the step whose
    ``vision`` ``[..., VISION_DIM]`` (unrotated) and ``skill`` defined the frame
    (:func:`frame_tilt`)."""
    return _turn(action, frame_tilt(vision, skill, world_skills), _ACTION_VECTORS)


def _check_layout(key: tuple, x: torch.Tensor) -> torch.Tensor:
    expected = _LAYOUT[key[-1]]
    if x.shape[-1] != expected:
        raise ValueError(f"to_hole_frame: {key!r} has {x.shape[-1]} features per step, the cell's layout "
                         f"{expected}; the hole frame turns the cell's own entries (train with frame='world' "
                         "for another layout)")
    return x


def _rotate_observations(td: TensorDictBase, observation_key: tuple, inverse: torch.Tensor) -> None:
    for modality, vectors in HOLE_FRAME_VECTORS.items():
        key = (*observation_key, modality)
        x = td.get(key, None)
        if x is not None:
            td.set(key, _turn(_check_layout(key, x), inverse, vectors, HOLE_FRAME_QUATS[modality]))


def _vision_of(td: TensorDictBase, observation_key: tuple) -> torch.Tensor:
    vision = td.get((*observation_key, "vision"), None)
    if vision is None:
        raise KeyError(f"to_hole_frame needs {(*observation_key, 'vision')!r} (the hole's orientation estimate)")
    return _check_layout((*observation_key, "vision"), vision)


def to_hole_frame(tensordict: TensorDictBase, *, observation_key: NestedKey = "observation",
                  action_keys: Sequence[NestedKey] = ("action", "executed_action"),
                  world_skills: Sequence[int] = (), skill_key: NestedKey = "skill") -> TensorDictBase:
    """A copy of ``tensordict`` (shallow: its other entries are shared) with its observations and
    actions read in the hole frame of their own step.

    Works on flat steps ``[N]`` and windows ``[B, H]`` alike; needs ``(observation_key,
    "vision")``. The ``action_keys`` present are turned into the frame of the observation beside
    them; ``("next", observation_key)``, when present, into the frame of the next step's own
    estimate. Modalities without world-frame parts (tactile, images) are left as they are.
    Steps whose ``skill_key`` label is one of ``world_skills`` (:func:`world_skills_of`) stay in
    the world's frame, their next observation too (the frame of the step's transition).
    """
    observation_key = unravel_key(observation_key)
    observation_key = observation_key if isinstance(observation_key, tuple) else (observation_key,)
    td = tensordict.copy()
    skill = td.get(skill_key, None) if world_skills else None
    inverse = _conj(frame_tilt(_vision_of(td, observation_key), skill, world_skills))
    if td.get(("next", *observation_key), None) is not None:
        next_tilt = frame_tilt(_vision_of(td, ("next", *observation_key)), skill, world_skills)
        _rotate_observations(td, ("next", *observation_key), _conj(next_tilt))
    _rotate_observations(td, observation_key, inverse)
    for key in action_keys:
        action = td.get(key, None)
        if action is not None:  # a turned action may leave the [-1, 1] box by a hair: the cell clips it anyway
            td.set(key, _turn(action, inverse, _ACTION_VECTORS).clamp(-1.0, 1.0))
    return td


class HoleFrameActor(TensorDictModuleBase):
    """Deploys an actor trained on :func:`to_hole_frame` data on world-frame tensordicts.

    Reads the window (or step) in the hole frame of each of its steps, calls ``actor``, and writes
    its outputs into the input tensordict, the ``action_key`` turned back into the world frame of
    the same step (the other outputs, skill logits or embeddings, as they are; the input's
    observations stay in the world frame). With ``world_skills`` (the frame ``"skill"``), the
    steps whose ``skill_key`` entry is one of them stay in the world frame.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_test.envs.task import PROPRIO_DIM, VISION_DIM
        >>> down = TensorDictModule(lambda v: torch.tensor([0.0, 0.0, -1.0, 0, 0, 0, 1]).expand(1, 7),
        ...                         in_keys=[("observation", "vision")], out_keys=["action"])
        >>> vision = torch.zeros(1, VISION_DIM)
        >>> vision[0, 10:14] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # an upright hole
        >>> td = TensorDict({("observation", "vision"): vision, ("observation", "proprio"): torch.zeros(1, PROPRIO_DIM)}, [1])
        >>> HoleFrameActor(down)(td)["action"][0, :3].tolist()
        [0.0, 0.0, -1.0]
    """

    def __init__(self, actor: TensorDictModuleBase, *, observation_key: NestedKey = "observation",
                 action_key: NestedKey = "action", world_skills: Sequence[int] = (),
                 skill_key: NestedKey = "skill") -> None:
        super().__init__()
        self.actor = actor
        self.observation_key, self.action_key, self.skill_key = observation_key, action_key, skill_key
        self.world_skills = tuple(int(z) for z in world_skills)
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *([skill_key] if self.world_skills else [])]))
        self.out_keys = list(actor.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        vision = tensordict.get((self.observation_key, "vision"))
        skill = tensordict.get(self.skill_key, None) if self.world_skills else None
        out = self.actor(to_hole_frame(tensordict, observation_key=self.observation_key, action_keys=[self.action_key],
                                       world_skills=self.world_skills, skill_key=self.skill_key))
        for key in self.out_keys:
            value = out.get(key, None)
            if value is not None:
                tensordict.set(key, value)
        tensordict.set(self.action_key, action_to_world(out.get(self.action_key), vision, skill, self.world_skills))
        return tensordict
