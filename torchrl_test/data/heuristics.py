"""Heuristic skill policies ``pi_0^(i)`` and the finite state machine that chains them.

Each skill policy is a goal-reaching controller: from the pose the tool is in when the skill
starts it plans waypoints to the skill's goal 6D tool pose, computed from the privileged pose
estimate of the parts (the paper's AprilTags: the ``("state", ...)`` keys) and the furniture's
CAD (its :class:`~torchrl_test.envs.furniture.FurnitureSpec`), and walks them in small bounded
steps.

What makes it conservative, as a careful real-robot script is:

- a nominal pace of ``max_step`` (1 cm) and ``max_turn`` / ``max_turn_open`` (15 degrees, the
  gripper closed / open) per step, a sixth of the action's bounds (6 cm, 90 degrees), scaled per
  skill segment by a factor drawn log-uniformly from ``pace_range`` ([0.5, 6]) and capped at the
  bounds: a segment creeps at half the nominal pace, or moves at up to the bounds, and every
  skill takes several policy steps at the nominal pace; the faster episodes earn the higher
  returns;
- a hover above the leg and above the hole before every descent, and a descent along the hole
  axis in short strokes;
- a full release, back-rotation and regrasp for every half turn of the thread, the regrasp
  coming down to the leg's grasp point, so threads of many turns are regrasped at one height.

What makes it imperfect (and the data diverse): Gaussian noise on the first target of every
waypoint (3 mm / 3 degrees, and 50% of the time 5 mm more before an insertion, as FurnitureBench's
scripts do), random step sizes, and randomized sub-skill segments: detours (8% of the pick
steps), pauses (4% of all steps), partial moves (20%: a random 50-100% of the step) and retries
(an insertion that trips the safety monitor, or has pressed ``insert_patience`` steps without
engaging, backs off and starts again; a leg that is no longer held during
reach or insert is picked up again). Opt-in (``approach_noise``, ``approach_angle_noise``):
off-axis, tilted approach waypoints above the hole, so the reach data holds the corrections a
drifting learner needs (the default reach never turns the leg);
``approach_height_spread``: the approach waypoints at a random height above the hole (from
``approach_height`` up to this much higher), so the height a reach has risen to does not tell
when it turns downwards (the offset to the hole does); ``grasp_tilt``: the bar grasped at a
random slant in the pads' plane (uniform, up to this many radians), so the held leg is not
always coaxial with the tool (as a stool's slanted bar is); ``lift_tilt``: the pick lifts the
leg tilted off the upright by a random angle (uniform, up to this many radians, about a random
horizontal axis), so every reach starts with the leg off the hole's axis and its first waypoint
turns it back (a stool's reach starts up to 14 degrees off: its bars' slant and its holes' tilt);
``hover_tilt``: the reach's descent to the point above the hole executes a turn of the leg off
the hole's axis by a random angle (uniform, up to this many radians, about a random axis normal
to the hole's), so the insert starts tilted and its strokes turn the leg back (a learner's fast
descent onto a stool's hole arrives 3-5 degrees off, where the default inserts never start, and
jams pressing on); like a miss, the turn is recorded as the plan's action with
``perturb_label="planned"`` (else the data teaches the reach to tilt the leg);
``reach_miss_prob``: a share of the reaches is steered down beside the hole (``reach_miss_radius``
off its axis, 5 mm at least) until the leg's tip sits on the top's face, and then goes on with
its plan, up to the point above the hole and down again: the way back from a descent a learner
starts before the offset is closed (without it the data never shows the leg against the face,
where such a learner stalls). Like a kick, the miss is recorded as the plan's action with
``perturb_label="planned"`` (else as executed: the data then teaches the miss itself);
``perturb_prob``: a share of the pick, reach and adjust steps executes a kicked action, so the
data holds the way back from where a learner's errors put the tool (DART's remedy for
compounding errors); the leg in the hole is spared unless ``perturb_in_hole`` (its kicks then
scaled by ``perturb_in_hole_scale``: a millimetre-sized kick can jam the leg). The kicked action
is what the data records as ``"action"`` unless ``perturb_label="planned"``: then it records the
planned one, DART's label, and the kicked one as ``"executed_action"``.
It fails the way such a script does: by running out of the episode's step budget
(``TaskConfig.max_steps``, the piece's :func:`~torchrl_test.envs.task.step_cap`) after retries,
or by a slip or a drop that the safety monitor reports.

Examples:
    >>> from torchrl_test.envs import FurnitureEnv
    >>> from torchrl_test.data.heuristics import HeuristicPolicy
    >>> env = FurnitureEnv("square_table", seed=0)
    >>> policy = HeuristicPolicy("square_table", seed=0)
    >>> td = env.rollout(5, policy, auto_reset=True)
    >>> td["skill"].tolist()[:2]
    [0, 0]
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_test.envs.cell import CellConfig
from torchrl_test.envs.embodiment import clip_tool_twist, tool_twist
from torchrl_test.envs.furniture import FurnitureSpec, get_furniture
from torchrl_test.envs.geometry import (
    align_axis,
    axis_angle_quat,
    quat_conj,
    quat_mul,
    quat_rotate,
    rotvec_of,
)
from torchrl_test.envs.observations import PROPRIO
from torchrl_test.envs.scene import grasp_candidates, hole_pose_world, leg_geometry
from torchrl_test.envs.task import TaskConfig
from torchrl_test.skills import Skill

__all__ = ["HeuristicConfig", "SkillFSM", "HeuristicPolicy", "PACE_FIELDS", "PERTURB_LABELS",
           "PLANNED_ACTION_KEY"]

#: What a perturbed step records as its ``"action"``: the kicked action it executed, or the
#: action the plan asked for (DART's label; the executed one then goes to ``"executed_action"``).
PERTURB_LABELS = ("executed", "planned")
#: Entry in which :class:`HeuristicPolicy` writes the planned action (``perturb_label="planned"``).
PLANNED_ACTION_KEY = "planned_action"
#: The nearest a missed descent (``reach_miss_prob``) comes down to the hole's axis, metres.
MIN_MISS_RADIUS = 0.005
#: The fields of :class:`HeuristicConfig` that set its pace (its step sizes); the others shape the
#: collection's noise and corrective data.
PACE_FIELDS = ("max_step", "max_turn", "max_turn_open", "pace_range")


@dataclass
class HeuristicConfig:
    """Step bounds, noise and sub-skill randomization of the heuristic policies."""

    max_step: float = 0.01
    max_turn: float = math.radians(15)
    max_turn_open: float = math.radians(15)
    pace_range: tuple[float, float] = (0.5, 6.0)
    target_noise: float = 0.003
    angle_noise: float = math.radians(3)
    insert_noise_prob: float = 0.5
    insert_noise: float = 0.005
    align_noise: float = 0.0007
    insert_patience: int = 4
    approach_noise: float = 0.0
    approach_angle_noise: float = 0.0
    grasp_tilt: float = 0.0
    lift_tilt: float = 0.0
    hover_tilt: float = 0.0
    approach_height: float = 0.05
    approach_height_spread: float = 0.0
    reach_miss_prob: float = 0.0
    reach_miss_radius: float = 0.012
    perturb_prob: float = 0.0
    perturb_noise: float = 0.003
    perturb_angle_noise: float = math.radians(3)
    perturb_in_hole: bool = False
    perturb_in_hole_scale: float = 1.0
    perturb_label: str = "executed"
    detour_prob: float = 0.08
    pause_prob: float = 0.04
    partial_prob: float = 0.2
    grip: float = 0.3
    hover: float = 0.06
    adjust_twist: float = 0.85
    adjust_twist_spread: float = 0.1

    def __post_init__(self):
        if self.perturb_label not in PERTURB_LABELS:
            raise ValueError(f"HeuristicConfig.perturb_label must be one of {PERTURB_LABELS}, got {self.perturb_label!r}")
        if self.perturb_in_hole_scale < 0:
            raise ValueError(f"HeuristicConfig.perturb_in_hole_scale must be >= 0, got {self.perturb_in_hole_scale}")
        self.pace_range = _pace_range(self.pace_range)
        if self.insert_patience < 1:
            raise ValueError(f"HeuristicConfig.insert_patience must be >= 1 step, got {self.insert_patience}")
        if self.reach_miss_radius < MIN_MISS_RADIUS:
            raise ValueError(f"HeuristicConfig.reach_miss_radius must be >= {MIN_MISS_RADIUS} m (a miss closer "
                             f"than that passes the reach's 3 mm test), got {self.reach_miss_radius}")


def _pace_range(value) -> tuple[float, float]:
    """``value`` as a ``(lo, hi)`` tuple of finite factors with ``0 < lo <= hi``, or ``ValueError``."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"HeuristicConfig.pace_range must be a pair (lo, hi) of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
        raise ValueError(f"HeuristicConfig.pace_range must be finite with 0 < lo <= hi, got {value!r}")
    return lo, hi


@dataclass
class _Waypoint:
    pos: np.ndarray
    quat: np.ndarray
    grip: float
    tolerance: float = 0.002
    leg_frame: bool = False  # pos/quat are a target for the held leg's tip, servoed every step
    patience: int = 0  # steps after which the waypoint counts as reached (0: never): a target behind a contact
    steps: int = 0
    # executed before this waypoint, while the plan (the planned label) still heads for it: a missed descent
    miss: _Waypoint | None = None


_twist = tool_twist


class SkillFSM:
    """Heuristic skill policies chained by a finite state machine, on numpy arrays.

    ``act(obs)`` takes the tool pose, gripper width, the parts' pose estimates, the thread depth,
    and whether the previous step finished the skill it executed; it returns the normalized
    action to execute and the skill it belongs to. ``planned_action`` is the action the plan
    asked for on that step (the executed one before a ``perturb_prob`` kick).
    """

    def __init__(self, furniture: str | FurnitureSpec, config: HeuristicConfig | None = None,
                 task_config: TaskConfig | None = None, rng: np.random.Generator | None = None):
        self.spec = get_furniture(furniture)
        self._leg_geometry = leg_geometry(self.spec)
        self.config = config or HeuristicConfig()
        self.task_config = task_config or TaskConfig()
        self.cell_config: CellConfig = self.task_config.cell
        self.reset(rng or np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.skill = Skill.PICK
        self.plan: list[_Waypoint] = []
        self.attempts = 0
        self.last_grip = -1.0
        self.planned_action: np.ndarray | None = None
        self.step_scale = self._draw_step_scale()

    # -- FSM -----------------------------------------------------------------------------
    def _transition(self, obs: dict) -> None:
        held = obs["gripper_width"] > 0.5 * self.spec.leg_width and self._leg_near_tool(obs)
        if obs["skill_done"]:
            nxt = {Skill.PICK: Skill.REACH, Skill.REACH: Skill.INSERT, Skill.INSERT: Skill.SCREW,
                   Skill.SCREW: Skill.ADJUST, Skill.ADJUST: Skill.SCREW}[self.skill]
            self._switch(nxt)
        elif self.skill in (Skill.REACH, Skill.INSERT) and not held:
            self._switch(Skill.PICK)  # the leg was dropped or slipped out: pick it up again
        elif self.skill == Skill.INSERT and obs["safety"] and self.attempts < 4:
            self.plan = []  # slipped while inserting: back off and retry

    def _switch(self, skill: Skill) -> None:
        self.skill, self.plan, self.attempts = skill, [], 0
        self.step_scale = self._draw_step_scale()

    def _draw_step_scale(self) -> float:
        """The segment's pace factor, log-uniform in ``pace_range``: one draw of ``self.rng``."""
        lo, hi = self.config.pace_range
        u = float(self.rng.random())
        return lo if lo == hi else math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u)

    def _leg_near_tool(self, obs) -> bool:
        grasp, _ = grasp_candidates(self.spec, obs["leg_pose"], geometry=self._leg_geometry)
        return float(np.linalg.norm(grasp - obs["tcp_pos"])) < 0.03

    # -- planning ------------------------------------------------------------------------
    def _noisy(self, pos, quat, scale=1.0):
        c = self.config
        pos = pos + self.rng.normal(0.0, c.target_noise * scale, 3)
        quat = quat_mul(axis_angle_quat(self.rng.normal(0.0, c.angle_noise * scale, 3)), quat)
        return pos, quat

    def _tool_for_leg(self, obs, tip, leg_quat):
        """Tool pose that puts the held leg's tip at ``tip`` with orientation ``leg_quat``."""
        leg = obs["leg_pose"]
        inv = quat_conj(leg[3:])
        rel_pos = quat_rotate(inv, obs["tcp_pos"] - leg[:3])
        rel_quat = quat_mul(inv, obs["tcp_quat"])
        return tip + quat_rotate(leg_quat, rel_pos), quat_mul(leg_quat, rel_quat)

    def _aligned_leg_quat(self, obs, axis):
        leg_quat = obs["leg_pose"][3:]
        return align_axis(leg_quat, quat_rotate(leg_quat, [0, 0, 1.0]), axis)

    def _plan(self, obs) -> list[_Waypoint]:
        c, spec = self.config, self.spec
        grip = c.grip
        tcp_pos, tcp_quat = obs["tcp_pos"], obs["tcp_quat"]
        hole_pos, hole_quat = hole_pose_world(spec, obs["top_pose"])
        axis = quat_rotate(hole_quat, [0, 0, 1.0])
        if self.skill == Skill.PICK:
            grasp, candidates = grasp_candidates(spec, obs["leg_pose"], geometry=self._leg_geometry)
            # Grasp at the largest twist below +90 degrees: the most thread per grasp.
            quat = max((q for q in candidates if _twist(q) <= math.pi / 2 + 1e-6), key=_twist)
            if c.grasp_tilt > 0:  # the bar held at a slant in the pads' plane (about the closing axis)
                quat = quat_mul(quat, axis_angle_quat([0.0, self.rng.uniform(-c.grasp_tilt, c.grasp_tilt), 0.0]))
            up = np.array([0, 0, c.hover])
            plan = []
            if obs["gripper_width"] < 0.9 * 0.07:  # holding or closed: open and back off first
                plan.append(_Waypoint(tcp_pos + [0, 0, 0.02], tcp_quat, -1.0))
            lift = quat
            if c.lift_tilt > 0:  # the leg lifted off the upright: the reach must turn it back
                phi = self.rng.uniform(0.0, 2 * math.pi)
                tilt = self.rng.uniform(0.0, c.lift_tilt) * np.array([math.cos(phi), math.sin(phi), 0.0])
                lift = quat_mul(axis_angle_quat(tilt), quat)
            plan += [_Waypoint(*self._noisy(grasp + up, quat), -1.0),
                     _Waypoint(*self._noisy(grasp, quat, 0.3), -1.0),
                     _Waypoint(grasp.copy(), quat, grip), _Waypoint(grasp + [0, 0, 0.05], lift, grip)]
            return plan
        if self.skill == Skill.REACH:
            leg_quat = self._aligned_leg_quat(obs, axis)
            extra = c.insert_noise if self.rng.random() < c.insert_noise_prob else 0.0
            noise = (self.rng.normal(0, c.target_noise, 3) + self.rng.normal(0, extra, 3)) * [1, 1, 0.5]
            height = c.approach_height
            if c.approach_height_spread > 0:  # no height at which every reach turns downwards
                height += c.approach_height_spread * float(self.rng.random())
            above = hole_pos + axis * height
            q1 = q2 = leg_quat
            if c.approach_angle_noise > 0:
                q1 = quat_mul(axis_angle_quat(self.rng.normal(0.0, c.approach_angle_noise, 3)), leg_quat)
                q2 = quat_mul(axis_angle_quat(self.rng.normal(0.0, c.approach_angle_noise, 3)), leg_quat)
            if c.approach_noise > 0:  # descend to the hover point from off the axis: corrective data
                above = above + self.rng.normal(0, c.approach_noise, 3) * [1, 1, 0]
            hover = hole_pos + axis * 0.012 + self.rng.normal(0, c.align_noise, 3) * [1, 1, 0]
            plan = [_Waypoint(above + noise, q1, grip, 0.004, True), _Waypoint(above, q2, grip, 0.003, True),
                    _Waypoint(hover, leg_quat, grip, 0.0015, True)]
            if c.reach_miss_prob > 0 and self.rng.random() < c.reach_miss_prob:
                plan[1].miss = self._missed_descent(hole_pos, axis, leg_quat, grip)
            if c.hover_tilt > 0:  # executed to a tilted hover, planned (the label) to the aligned one
                tilt = self._direction_normal_to(axis) * self.rng.uniform(0.0, c.hover_tilt)
                tilted = quat_mul(axis_angle_quat(tilt), leg_quat)
                plan[2].miss = dataclasses.replace(plan[2], quat=tilted)
            return plan
        if self.skill == Skill.INSERT:
            self.attempts += 1
            leg_quat = self._aligned_leg_quat(obs, axis)
            hover = hole_pos + axis * 0.006 + self.rng.normal(0, c.align_noise, 3) * [1, 1, 0]
            mid = hole_pos - axis * (spec.entry_depth * 0.5)
            down = hole_pos - axis * (spec.entry_depth + 0.001)
            # Down counts as reached only past the entry depth (engagement ends the skill first), or
            # after insert_patience steps pressing: at a 2 mm tolerance a tip 7 mm deep would count
            # as arrived and back off, which teaches learners to stall a millimetre short of engaging.
            last = _Waypoint(down, leg_quat, grip, 0.0007, True, patience=c.insert_patience)
            plan = [_Waypoint(hover, leg_quat, grip, 0.0015, True), _Waypoint(mid, leg_quat, grip, 0.002, True), last]
            if self.attempts > 1:  # a retry: first back the tool off along the hole axis
                plan.insert(0, _Waypoint(tcp_pos + axis * 0.008, tcp_quat, grip, 0.003))
            return plan
        if self.skill == Skill.SCREW:
            tip = obs["leg_pose"][:3]
            room = _twist(tcp_quat) + self.cell_config.wrist_limit - math.radians(8)
            plan, pos, quat, turned = [], tcp_pos.copy(), tcp_quat.copy(), 0.0
            if not obs["closing"]:  # after an adjust: close on the bar first
                plan.append(_Waypoint(pos.copy(), quat.copy(), grip, 0.004))
            while turned < room - 1e-6:
                step = min(self._turn_limit(c.max_turn), room - turned)
                rot = axis_angle_quat(-axis * step)
                pos = tip + quat_rotate(rot, pos - tip) - axis * spec.thread_pitch * step / (2 * math.pi)
                tip = tip - axis * spec.thread_pitch * step / (2 * math.pi)
                quat = quat_mul(rot, quat)
                turned += step
                plan.append(_Waypoint(pos.copy(), quat.copy(), grip, 0.004))
            if not plan:  # closed with the wrist out of room: hold, and screw's end switches to adjust
                plan.append(_Waypoint(tcp_pos.copy(), tcp_quat.copy(), grip, 0.004))
            return plan
        # ADJUST: release, back off along the tool, turn the wrist back, come down (screw regrasps).
        # The come-down aims at the leg's grasp point as the leg stands now, not at where the tool
        # released: the move ends within the cell's 2 mm reach tolerance, short of its target
        # (the tool lags its mocap), and screw closes where it ends, so a regrasp aimed at the
        # release lands a millimetre higher on the bar each time, and a kicked come-down
        # (perturb_prob) a few millimetres off; after a few regrasps the pads are past the bar's
        # end (tool_around_bar) and the adjust repeats for good.
        down = grasp_candidates(spec, obs["leg_pose"], geometry=self._leg_geometry)[0]
        tool_axis = quat_rotate(tcp_quat, [0, 0, 1.0])
        back = tcp_pos - tool_axis * 0.008
        target_twist = self.cell_config.wrist_limit * (c.adjust_twist + c.adjust_twist_spread * self.rng.random())
        turn = target_twist - _twist(tcp_quat)
        # Turn in pieces of the segment's open-gripper turn (under half a turn each, so no
        # waypoint is reached the short way round).
        pieces = max(2, math.ceil(abs(turn) / self._turn_limit(c.max_turn_open)))
        # About the hole's axis (the held leg's, so the open tool stays coaxial with the bar; about
        # the vertical, a tool over a tilted hole would come down tilted the other way round).
        turns = [quat_mul(axis_angle_quat(axis * (turn * k / pieces)), tcp_quat) for k in range(1, pieces + 1)]
        ready = turns[-1]
        return [_Waypoint(back, tcp_quat, -1.0), *[_Waypoint(back, q, -1.0) for q in turns],
                _Waypoint(down, ready, -1.0)]

    def _direction_normal_to(self, axis) -> np.ndarray:
        """A random unit vector normal to ``axis``."""
        direction = self.rng.normal(size=3)
        direction -= (direction @ axis) * axis
        return direction / np.linalg.norm(direction)

    def _missed_descent(self, hole_pos, axis, leg_quat, grip) -> _Waypoint:
        """Down onto the top's face beside the hole (pressing 2 mm into it, so the face stops the
        tip), off the axis by ``reach_miss_radius`` at most, in any direction."""
        direction = self._direction_normal_to(axis)  # drawn before the radius: older datasets replay
        beside = hole_pos + direction * self.rng.uniform(MIN_MISS_RADIUS, self.config.reach_miss_radius)
        return _Waypoint(beside - axis * 0.002, leg_quat, grip, 0.003, True, patience=6)

    # -- acting --------------------------------------------------------------------------
    def _arrived(self, wp: _Waypoint, obs: dict) -> bool:
        """Whether ``wp`` is reached (or has used up its patience)."""
        if wp.leg_frame:
            current_pos, current_quat = obs["leg_pose"][:3], obs["leg_pose"][3:]
        else:  # the cell clips tool targets to the wrist's twist range: so does the arrival test
            current_pos, current_quat = obs["tcp_pos"], obs["tcp_quat"]
            wp.quat = clip_tool_twist(wp.quat, self.cell_config.wrist_limit)
        err = float(np.linalg.norm(wp.pos - current_pos))
        ang = float(np.linalg.norm(rotvec_of(quat_mul(wp.quat, quat_conj(current_quat)))))
        grip_ok = (wp.grip > 0) == obs["closing"]
        arrived = err <= wp.tolerance and ang <= math.radians(3) and grip_ok
        return arrived or bool(wp.patience and wp.steps >= wp.patience)

    def _target(self, obs: dict, wp: _Waypoint):
        return self._tool_for_leg(obs, wp.pos, wp.quat) if wp.leg_frame else (wp.pos, wp.quat)

    def act(self, obs: dict) -> tuple[np.ndarray, int]:
        self._transition(obs)
        c = self.config
        while self.plan and self.plan[0].miss is None and self._arrived(self.plan[0], obs):
            self.plan.pop(0)
        if not self.plan:
            self.plan = self._plan(obs)
        wp = self.plan[0]
        if wp.miss is not None and self._arrived(wp.miss, obs):
            wp.miss = None
        wp.steps += 1
        target_pos, target_quat = self._target(obs, wp)
        if self.rng.random() < c.pause_prob:
            self.planned_action = self._encode(obs, obs["tcp_pos"], obs["tcp_quat"], self.last_grip, 1.0)
            return self.planned_action, int(self.skill)
        if self.rng.random() < c.detour_prob and wp.grip == -1.0 and self.skill == Skill.PICK:
            detour = obs["tcp_pos"] + self.rng.normal(0, 0.01, 3) + [0, 0, 0.01]
            self.plan.insert(0, _Waypoint(detour, obs["tcp_quat"], wp.grip, 0.004))
            wp = self.plan[0]
            target_pos, target_quat = wp.pos, wp.quat
        fraction = self.rng.uniform(0.5, 1.0) if self.rng.random() < c.partial_prob else 1.0
        self.last_grip = wp.grip
        self.planned_action = self._encode(obs, target_pos, target_quat, wp.grip, fraction)
        if wp.miss is not None:  # executed towards the miss, planned (the label, with perturb_label="planned") towards wp
            miss = wp.miss
            miss.steps += 1
            return self._perturb(self._encode(obs, *self._target(obs, miss), miss.grip, fraction)), int(self.skill)
        return self._perturb(self.planned_action), int(self.skill)

    def _perturb(self, action: np.ndarray) -> np.ndarray:
        """The executed action knocked off the plan on a ``perturb_prob`` share of steps: the next
        steps' closed-loop corrections are the recoveries a drifting learner needs."""
        c, t = self.config, self.task_config
        in_hole = self.skill in (Skill.INSERT, Skill.SCREW)
        if c.perturb_prob <= 0 or (in_hole and not c.perturb_in_hole):
            return action
        if self.rng.random() >= c.perturb_prob:
            return action
        scale = c.perturb_in_hole_scale if in_hole else 1.0
        kick = scale * np.concatenate([self.rng.normal(0.0, c.perturb_noise, 3) / t.max_translation,
                                       self.rng.normal(0.0, c.perturb_angle_noise, 3) / t.max_rotation])
        action = action.copy()
        action[:6] = np.clip(action[:6] + kick, -1.0, 1.0)
        return action

    def _turn_limit(self, turn: float) -> float:
        """The largest turn of a step this skill takes: ``turn`` scaled, within the action's bound."""
        return min(turn * self.step_scale, self.task_config.max_rotation)

    def _encode(self, obs, pos, quat, grip, fraction):
        c, t = self.config, self.task_config
        delta = pos - obs["tcp_pos"]
        rot = rotvec_of(quat_mul(quat, quat_conj(obs["tcp_quat"])))
        turn = self._turn_limit(c.max_turn if grip > 0 else c.max_turn_open)
        limit = max(np.linalg.norm(delta) / min(c.max_step * self.step_scale, t.max_translation),
                    np.linalg.norm(rot) / turn, 1.0)
        delta, rot = delta * fraction / limit, rot * fraction / limit
        action = np.concatenate([delta / t.max_translation, rot / t.max_rotation, [grip]])
        return np.clip(action, -1.0, 1.0)


class HeuristicPolicy(TensorDictModuleBase):
    """The FSM of heuristic skill policies as a TorchRL policy (unbatched envs).

    Reads ``(observation_key, "proprio")`` (the cell's own, untransformed), ``("state", "leg_pose" | "top_pose" | "thread_depth")``,
    ``"skill_done"`` and ``"safety"``; writes ``"action"`` (the action to execute) and
    ``"skill"``, and with ``perturb_label="planned"`` also ``"planned_action"`` (the recorded
    label: :func:`~torchrl_test.data.episodes.label_episode` swaps it in). A ``"done"`` or a
    ``"timestep"`` of 0 in the input resets the state machine.
    """

    def __init__(self, furniture: str | FurnitureSpec, *, seed: int = 0, config: HeuristicConfig | None = None,
                 task_config: TaskConfig | None = None, observation_key: NestedKey = "observation"):
        super().__init__()
        self.observation_key = observation_key
        self.in_keys = [(observation_key, "proprio"), ("state", "leg_pose"), ("state", "top_pose"),
                        ("state", "thread_depth"), "skill_done", "safety", "timestep"]
        self.fsm = SkillFSM(furniture, config, task_config, np.random.default_rng(seed))
        self._closing = False

    @property
    def out_keys(self) -> list[str]:
        """``"action"`` and ``"skill"``, and the planned action while the FSM's config asks for it."""
        planned = [PLANNED_ACTION_KEY] if self.fsm.config.perturb_label == "planned" else []
        return ["action", "skill", *planned]

    def reseed(self, seed: int) -> None:
        """Restart the state machine with a fresh random generator seeded ``seed``."""
        self.fsm.reset(np.random.default_rng(seed))
        self._closing = False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError(f"HeuristicPolicy drives one env; got batch size {tuple(tensordict.batch_size)}")
        proprio = tensordict.get((self.observation_key, "proprio")).double().numpy()
        if int(tensordict.get("timestep", torch.tensor(1))) == 0:
            self.fsm.reset(self.fsm.rng)
            self._closing = False
        obs = {
            "tcp_pos": proprio[0:3], "tcp_quat": proprio[3:7] / np.linalg.norm(proprio[3:7]),
            "gripper_width": float(PROPRIO.get(proprio, "gripper_width")[0]),
            "leg_pose": tensordict.get(("state", "leg_pose")).double().numpy(),
            "top_pose": tensordict.get(("state", "top_pose")).double().numpy(),
            "thread_depth": float(tensordict.get(("state", "thread_depth"))),
            "skill_done": bool(tensordict.get("skill_done", torch.zeros(1, dtype=torch.bool)).any()),
            "safety": int(tensordict.get("safety", torch.zeros(1, dtype=torch.long)).reshape(-1)[0]),
            "closing": self._closing,
        }
        action, skill = self.fsm.act(obs)
        self._closing = action[6] > 0
        tensordict.set("action", torch.as_tensor(action, dtype=torch.float32))
        tensordict.set("skill", torch.tensor(skill, dtype=torch.int64))
        if PLANNED_ACTION_KEY in self.out_keys:
            tensordict.set(PLANNED_ACTION_KEY, torch.as_tensor(self.fsm.planned_action, dtype=torch.float32))
        return tensordict
