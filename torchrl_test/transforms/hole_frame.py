"""Observations and actions in the hole's frame: the frame whose z axis is the hole's axis.

The cell's observations and actions are in the world frame. On the square table every hole
stands upright, so a policy learns to insert and screw along (and about) the world's vertical;
on the stool the holes lean 8 degrees and the same learned motions push the thread askew.
Read in the *hole frame* (the world turned by the shortest rotation that carries the world's z
axis onto the estimated hole axis: no turn about the vertical, so the yaw of the parts stays
as it was), a tilted hole looks upright and an insertion along its axis is an action along z,
as on the square table, where the hole frame is the world frame up to the camera's estimate.
The frame comes from ``vision``'s hole orientation estimate (never the privileged state).

The pick is the one skill whose geometry is not the hole's: the leg stands upright in a level
rack, and a pick learned on the square table would descend along the hole frame's z, 8 degrees
off the stool's upright bar (about 10 mm beside it at the grasp). The frame ``"skill"`` keeps
the steps of :data:`WORLD_FRAME_SKILLS` in the world's frame and reads the others in the hole's.

:class:`HoleFrame` is the TorchRL transform. On data (a replay buffer's samples, a rollout:
:meth:`~HoleFrame.forward`) it turns the observations and the actions of every step, each into
the frame of its own step and skill label. On an env it turns each observation into the frame
of the skill being executed when it was made (at a reset: ``initial_skill``), writes the
rotation it used to ``frame_key``, and turns the policy's action back into the world's frame
with that rotation (:meth:`~HoleFrame.inv`).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_test.envs.observations import PROPRIO_DIM, VISION, VISION_DIM
    >>> vision = torch.zeros(1, VISION_DIM)
    >>> vision[0, VISION.slice("hole_quat")] = torch.tensor([0.9962, 0.0, 0.0872, 0.0])  # 10 degrees about y
    >>> td = TensorDict({("observation", "vision"): vision, ("observation", "proprio"): torch.zeros(1, PROPRIO_DIM),
    ...                  "action": torch.tensor([[-0.0868, 0.0, -0.4924, 0.0, 0.0, 0.0, 1.0]])}, [1])  # down the axis
    >>> frame = HoleFrame("hole")
    >>> in_hole_frame = frame(td.clone())
    >>> [round(v, 3) for v in in_hole_frame["action"][0, :3].tolist()]
    [0.0, 0.0, -0.5]
    >>> torch.allclose(frame.inv(in_hole_frame)["action"], td["action"], atol=1e-4)
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_test.envs.observations import LAYOUTS, VISION
from torchrl_test.skills import Skill

__all__ = ["FRAMES", "WORLD_FRAME_SKILLS", "HoleFrame", "check_frame", "frame_tilt", "hole_tilt", "rotate_fields"]

#: The frames a learned method can read and act in: the world's, the hole's (this module), or
#: each skill's own (``"skill"``: the world's for :data:`WORLD_FRAME_SKILLS`, the hole's otherwise).
FRAMES = ("world", "hole", "skill")
#: The skills the frame ``"skill"`` reads in the world's frame: the pick, from a level rack.
WORLD_FRAME_SKILLS = (int(Skill.PICK),)
#: The action's world-frame parts: the tool's translation and its rotation vector.
_ACTION_VECTORS = (slice(0, 3), slice(3, 6))
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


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
    q = torch.where(norm > 1e-6, hole_quat / norm.clamp_min(1e-6), hole_quat.new_tensor(_IDENTITY))
    z = torch.zeros_like(q[..., 1:])
    z[..., 2] = 1.0
    axis = _rotate(q, z)
    # Half-way quaternion (1 + z.a, z x a): the rotation by the angle between z and a about z x a.
    half = torch.cat([1.0 + axis[..., 2:3], torch.cross(z, axis, dim=-1)], -1)
    length = half.norm(dim=-1, keepdim=True)
    # An axis pointing straight down has no single shortest turn: keep the world frame there.
    identity = half.new_tensor(_IDENTITY).expand_as(half)
    return torch.where(length > 1e-9, half / length.clamp_min(1e-9), identity)


def frame_tilt(vision: torch.Tensor, skill: torch.Tensor | None = None,
               world_skills: Sequence[int] = ()) -> torch.Tensor:
    """The rotation (unit quaternion ``[..., 4]``, float64) from each step's frame to the world:
    the :func:`hole_tilt` of ``vision``'s hole estimate, the identity where ``skill`` (one label
    per step, ``vision.shape[:-1]``) is one of ``world_skills``."""
    tilt = hole_tilt(VISION.get(vision, "hole_quat").double())
    if not world_skills:
        return tilt
    if skill is None:
        raise KeyError(f"a frame that keeps the skills {list(world_skills)} in the world's needs each step's skill label")
    if skill.numel() != tilt[..., 0].numel():
        raise ValueError(f"the skill labels have shape {tuple(skill.shape)}, the steps {tuple(tilt.shape[:-1])}")
    world = torch.isin(skill.reshape(tilt.shape[:-1]), torch.as_tensor(list(world_skills), device=skill.device))
    return torch.where(world[..., None], tilt.new_tensor(_IDENTITY), tilt)


def _turn(x: torch.Tensor, rotation: torch.Tensor, vectors, quats=()) -> torch.Tensor:
    x = x.clone()
    for s in vectors:
        x[..., s] = _rotate(rotation, x[..., s].to(rotation.dtype)).to(x.dtype)
    for s in quats:
        x[..., s] = _quat_mul(rotation, x[..., s].to(rotation.dtype)).to(x.dtype)
    return x


def rotate_fields(x: torch.Tensor, modality: str, rotation: torch.Tensor) -> torch.Tensor:
    """The vector observations ``x`` ``[..., dim]`` of ``modality`` with every world-frame field
    (kinds ``"vector"`` and ``"quat"`` of its :class:`~torchrl_test.envs.observations.ObservationLayout`)
    turned by ``rotation`` (unit quaternions ``[..., 4]``)."""
    layout = LAYOUTS[modality]
    if x.shape[-1] != layout.dim:
        raise ValueError(f"('observation', {modality!r}) has {x.shape[-1]} features per step; the cell's layout has "
                         f"{layout.dim}: the hole frame turns the cell's own fields (train with frame='world' for "
                         "another layout)")
    return _turn(x, rotation, [layout.slice(f.name) for f in layout.of_kind("vector")],
                 [layout.slice(f.name) for f in layout.of_kind("quat")])


class HoleFrame(Transform):
    """Reads observations and actions in the hole's frame (``"hole"``) or each skill's (``"skill"``).

    Args:
        frame: ``"hole"``, ``"skill"`` (:data:`WORLD_FRAME_SKILLS` stay in the world's) or
            ``"world"`` (the identity, for a uniform pipeline).

    Keyword Args:
        observation_key: the entry holding the ``"proprio"`` and ``"vision"`` vectors.
        action_key: the action turned forward on data and back by :meth:`inv`.
        skill_key: each step's skill label (on data) or the executed skill (on an env's input).
        frame_key: where the rotation from the frame to the world (unit quaternion, float64) is written.
        initial_skill: the skill in force at an env's reset.

    The vector modalities are turned field by field by their layout
    (:func:`rotate_fields`); other modalities (tactile, pixels) have no world-frame parts.
    On data, ``("next", observation_key)`` is turned into the frame of the next step's own
    estimate under the same skill, and the actions are clipped back into ``[-1, 1]``. On a replay
    buffer, ``extend`` applies :meth:`inv` to what it writes (TorchRL's convention: written data
    is in the transformed space, with its ``frame_key``), so append this transform after the
    world-frame data are written, as :func:`~torchrl_test.methods.window_buffer` does.
    """

    def __init__(self, frame: str = "skill", *, observation_key: NestedKey = "observation",
                 action_key: NestedKey = "action", skill_key: NestedKey = "skill",
                 frame_key: NestedKey = "frame_rotation", initial_skill: int = int(Skill.PICK)) -> None:
        self.frame = check_frame(frame)
        observation_key = unravel_key(observation_key)
        self.observation_key = observation_key if isinstance(observation_key, tuple) else (observation_key,)
        keys = [(*self.observation_key, m) for m in LAYOUTS]
        super().__init__(in_keys=keys, out_keys=keys, in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key, self.skill_key, self.frame_key = action_key, skill_key, frame_key
        self.world_skills = WORLD_FRAME_SKILLS if self.frame == "skill" else ()
        self.initial_skill = int(initial_skill)

    # -- the rotation of each step -----------------------------------------------------------
    def _rotation(self, observations: TensorDictBase, skill: torch.Tensor | None) -> torch.Tensor:
        vision = observations.get("vision", None)
        if vision is None:
            raise KeyError(f"HoleFrame needs {(*self.observation_key, 'vision')!r} (the hole's orientation estimate)")
        if self.frame == "world":
            return vision.new_tensor(_IDENTITY, dtype=torch.float64).expand(*vision.shape[:-1], 4)
        if self.world_skills and skill is None:
            raise KeyError(f"HoleFrame('skill') needs the skill label {self.skill_key!r} of every step")
        return frame_tilt(vision, skill, self.world_skills)

    def _turn_observations(self, td: TensorDictBase, prefix: tuple, rotation: torch.Tensor) -> None:
        if self.frame == "world":  # the identity: observations of any layout pass as they are
            return
        inverse = _conj(rotation)
        for modality in LAYOUTS:
            key = (*prefix, modality)
            x = td.get(key, None)
            if x is not None:
                td.set(key, rotate_fields(x, modality, inverse))

    def _observe(self, td: TensorDictBase, skill: torch.Tensor | None) -> TensorDictBase:
        rotation = self._rotation(td.get(self.observation_key), skill)
        self._turn_observations(td, self.observation_key, rotation)
        td.set(self.frame_key, rotation)
        return td

    # -- on data -------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Every step of ``tensordict`` (``[N]`` steps or ``[B, H]`` windows) in its own frame:
        observations, the next observations and the action."""
        if self.frame == "world":  # the identity
            tensordict.set(self.frame_key, self._rotation(tensordict.get(self.observation_key), None))
            return tensordict
        skill = tensordict.get(self.skill_key, None) if self.world_skills else None
        if tensordict.get(("next", *self.observation_key), None) is not None:
            next_rotation = self._rotation(tensordict.get(("next", *self.observation_key)), skill)
            self._turn_observations(tensordict, ("next", *self.observation_key), next_rotation)
        rotation = self._rotation(tensordict.get(self.observation_key), skill)
        action = tensordict.get(self.action_key, None)
        if action is not None:
            # A turned action may leave the [-1, 1] box by a hair: the cell clips it anyway.
            tensordict.set(self.action_key, _turn(action, _conj(rotation), _ACTION_VECTORS).clamp(-1.0, 1.0))
        self._turn_observations(tensordict, self.observation_key, rotation)
        tensordict.set(self.frame_key, rotation)
        return tensordict

    # -- on an env -------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        skill = None
        if self.world_skills:
            lead = tensordict_reset.batch_size
            skill = torch.full(lead, self.initial_skill, dtype=torch.long, device=tensordict_reset.device)
        return self._observe(tensordict_reset, skill)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        skill = None
        if self.world_skills:
            skill = tensordict.get(self.skill_key, None)
            if skill is None:
                raise KeyError(f"HoleFrame('skill'): the env's input has no {self.skill_key!r} (the executed skill)")
        return self._observe(next_tensordict, skill)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            return tensordict
        rotation = tensordict.get(self.frame_key, None)
        if rotation is None:
            raise KeyError(f"HoleFrame.inv: the input has no {self.frame_key!r}, the rotation its observation was "
                           "read in (an env transformed by HoleFrame writes it at every step)")
        tensordict.set(self.action_key, _turn(action, rotation.to(torch.float64), _ACTION_VECTORS))
        return tensordict

    def action_from_env(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict``'s world-frame action turned into the frame of its ``frame_key``: the
        action that :meth:`inv` turns back into it (e.g. another controller's, recorded in the
        policy's frame)."""
        rotation = tensordict.get(self.frame_key).to(torch.float64)
        tensordict.set(self.action_key, _turn(tensordict.get(self.action_key), _conj(rotation), _ACTION_VECTORS))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        lead = observation_spec.shape
        observation_spec[self.frame_key] = Unbounded(shape=(*lead, 4), dtype=torch.float64, device=observation_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(frame={self.frame!r}, world_skills={list(self.world_skills)})"
