"""The one-leg assembly task: initial states, skills with goals and termination functions, the
paper's reward, success, and the policy step.

A policy step is a bounded end-effector target relative to the current pose, a gripper command
and the index of the skill the agent says it executes; the cell's 100 Hz controller runs it until
the target is reached, a timeout, or a safety halt. After the step the task evaluates the
skill's termination ``beta_z(s)`` (``skill_done``) and the reward
``r = -r_penalty - d_z(s, g) + alpha * 1[beta_z(s)]`` with the skill's goal ``g`` (a 6D pose
of the skill's relevant body, in :data:`torchrl_test.skills.GOAL_FIELDS` layout, expressed in
the frame of the furniture top).

Examples:
    >>> import numpy as np
    >>> from torchrl_test.envs.task import OneLegAssembly
    >>> task = OneLegAssembly("square_table")
    >>> task.reset(np.random.default_rng(0))
    >>> result = task.step(np.zeros(7), skill=0)
    >>> result["safety"], result["success"]
    (0, False)
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from torchrl_test.envs.cell import AssemblyCell, CellConfig
from torchrl_test.envs.furniture import GRIPPER_MAX_OPENING, FurnitureSpec, get_furniture
from torchrl_test.envs.geometry import (
    align_axis,
    angle_between,
    axis_angle_quat,
    quat_conj,
    quat_mul,
    quat_rotate,
    rotvec_of,
    shortest_rotation,
)
from torchrl_test.envs.observations import ACTION_DIM, PROPRIO, VISION
from torchrl_test.envs.scene import grasp_candidates, hole_pose_world, leg_geometry
from torchrl_test.skills import ALPHA, NUM_SKILLS, R_PENALTY, SKILL_NAMES, Skill, goal_reward

__all__ = ["OneLegAssembly", "TaskConfig", "step_cap", "STEP_CAP_BASE", "STEP_CAP_TURNS", "STEP_CAP_PER_TURN"]

log = logging.getLogger(__name__)


#: The longest assembled episode of the demonstrator at its nominal pace on the built-in pieces
#: (the stool's; their threads take up to :data:`STEP_CAP_TURNS` turns): :func:`step_cap`.
STEP_CAP_BASE = 202
#: The most turns of thread :data:`STEP_CAP_BASE` covers: the stool's 1.1 (the square table's 1.0).
STEP_CAP_TURNS = 1.1
#: Policy steps the longest nominal-pace episode takes per turn of thread beyond
#: :data:`STEP_CAP_TURNS` (measured: :func:`step_cap`).
STEP_CAP_PER_TURN = 102


def step_cap(furniture: str | FurnitureSpec) -> int:
    """The episode cap of a piece, in policy steps: 300 for both built-in pieces, growing with
    the turns of its thread.

    It is the smallest multiple of 50 at least 1.25 times the longest episode the demonstrator
    assembles at its nominal pace: ``STEP_CAP_BASE + STEP_CAP_PER_TURN * max(0, turns -
    STEP_CAP_TURNS)`` steps, 202 plus 102 per turn beyond 1.1. The built-in pieces' cap
    (300) is chosen this way from their longest episode (202 steps, the stool's): the nominal
    pace is the slowest the demonstrator is meant to be, and the cap leaves it a quarter of
    margin. The work of an episode grows with the thread: the wrist's range turns the leg about
    half a turn per grasp, so every half turn is a screw (12 steps of the nominal 15 degrees and
    the close) and a regrasp (an adjust: back off, 12 turning steps, come down), about 89 steps a
    turn with the collection's pauses, partial moves and kicks (18 of screw and 27 of adjust per
    half turn); the approach (pick, reach, insert: about 72 steps) does not change with it. So a
    thread of more turns adds its turns' steps to the built-in pieces' longest episode, at the
    rate of the measured pieces' longest episodes.

    Measured: the demonstrator (:mod:`torchrl_test.data.heuristics`, regrasping at the leg's
    grasp point) with the reproduction's collection settings (``recipes/config/dataset/
    square_table.yaml``'s ``heuristic``) at ``pace_range=(1, 1)``, on 40 training states
    per piece (a collection's episodes 0-39 of seed 0), with a cap of 1,000 steps; pieces of 2,
    3, 4 and 5 turns are the square table with a pitch of 4 mm (travel 8-20 mm, the stub and the
    top made as long and thick as the travel needs). Every episode assembles; steps of the
    assembled episodes, median / longest (cap):

    ====================  ======  ==================  ======
    piece                 turns   steps               cap
    ====================  ======  ==================  ======
    square table          1.0     151 / 184           300
    stool                 1.1     158.5 / 199 (202)   300
    4 mm pitch            2       230 / 270           400
    4 mm pitch            3       314.5 / 362         500
    4 mm pitch            4       400 / 497           650
    4 mm pitch            5       499.5 / 556         750
    ====================  ======  ==================  ======

    :data:`STEP_CAP_BASE` keeps the 202 steps that set the built-in pieces' cap of 300 (the
    stool's longest on those states; today's demonstrator, regrasping at the leg's grasp point,
    takes 199 there, within the same cap). 102 steps a turn
    is the least that takes the line through (1.1 turns, 202 steps) over the longest episode of
    every measured piece (the 4-turn piece's 497 sets it; 76-91 steps a turn cover the others),
    so every measured piece's longest episode is at most its cap / 1.25. A thread of
    :data:`~torchrl_test.envs.furniture.MAX_THREAD_TURNS` (6) gets 900 steps; one of at most
    1.1 turns gets 300. The turns set the work, not the travel or the leg: on 10 of those states,
    pieces of an 8 mm pitch (2 and 3 turns, 16 and 24 mm of travel) take 238.5 / 261 and 319.5 /
    347 steps, and round legs (``leg_profile="round"``, 1 and 3 turns) 154 / 173 and 322 / 342,
    as the square legs of 4 mm pitch and as many turns do.

    Examples:
        >>> step_cap("square_table"), step_cap("stool")
        (300, 300)
        >>> from torchrl_test.envs.furniture import get_furniture
        >>> step_cap(get_furniture("square_table").replace(name="three_turn", thread_pitch=0.004,
        ...                                                thread_travel=0.012))
        500
    """
    spec = get_furniture(furniture)
    longest = STEP_CAP_BASE + STEP_CAP_PER_TURN * max(0.0, spec.thread_turns - STEP_CAP_TURNS)
    return 50 * math.ceil(round(1.25 * longest / 50, 9))


@dataclass
class TaskConfig:
    """Episode, action, reward and initial-state settings (SI units, radians).

    ``max_steps`` is the episode's cap in policy steps; ``None`` (default) gives each piece its
    own, :func:`step_cap` (300 for both built-in pieces), resolved when the task is built from
    the spec: :attr:`OneLegAssembly.config` always holds an integer.
    """

    max_steps: int | None = None
    max_translation: float = 0.06
    max_rotation: float = math.pi / 2
    r_penalty: float = R_PENALTY
    alpha: float = ALPHA
    top_x: tuple[float, float] = (-0.03, 0.03)
    top_y: tuple[float, float] = (-0.10, -0.06)
    top_yaw: tuple[float, float] = (-math.radians(15), math.radians(15))
    rack_x: tuple[float, float] = (-0.06, 0.06)
    rack_y: tuple[float, float] = (0.08, 0.12)
    leg_yaw: tuple[float, float] = (-math.radians(45), math.radians(45))
    success_position_tolerance: float = 0.005
    success_angle_tolerance: float = math.radians(10)
    depth_tolerance: float = 0.0005
    cell: CellConfig = field(default_factory=CellConfig)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first out-of-range field: ``max_steps`` None or an
        integer >= 1, the action scales > 0, the initial-state ranges ``(low, high)`` with ``low <= high``, the
        tolerances >= 0; then the cell's fields (:meth:`CellConfig.validate`)."""
        if self.max_steps is not None and (isinstance(self.max_steps, bool) or not isinstance(
                self.max_steps, (int, np.integer)) or self.max_steps < 1):
            raise ValueError(f"TaskConfig.max_steps must be an integer >= 1, got {self.max_steps!r}")
        for name in ("max_translation", "max_rotation"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"TaskConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("r_penalty", "alpha", "success_position_tolerance", "success_angle_tolerance", "depth_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"TaskConfig.{name} must be a finite number >= 0, got {value!r}")
        for name in ("top_x", "top_y", "top_yaw", "rack_x", "rack_y", "leg_yaw"):
            value = getattr(self, name)
            try:
                low, high = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"TaskConfig.{name} must be a (low, high) pair of numbers, got {value!r}") from None
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(f"TaskConfig.{name} must be a finite range with low <= high, got {value!r}")
        self.cell.validate()


def _to_frame(frame_pos, frame_quat, pos, quat):
    inv = quat_conj(frame_quat)
    return quat_rotate(inv, pos - frame_pos), quat_mul(inv, quat)


class OneLegAssembly:
    """The task over an :class:`~torchrl_test.envs.cell.AssemblyCell` (dm_control style: the
    physics lives in the cell, the task defines episodes, goals and rewards).

    Args:
        furniture: registered name or spec.
        embodiment: ``"floating"`` or ``"jaco"``.
        config: a :class:`TaskConfig`; its ``max_steps=None`` becomes the piece's :func:`step_cap`
            in :attr:`config` (a copy: the caller's config is left as it is).
        pixels: also render ``pixels`` observations of ``pixels_size`` (height, width).
    """

    def __init__(self, furniture: str | FurnitureSpec = "square_table", embodiment: str = "floating",
                 config: TaskConfig | None = None, *, pixels: bool = False, pixels_size=(84, 84)):
        config = config or TaskConfig()
        config.validate()  # before the scene is built
        if config.max_steps is None:  # the piece's own cap, in a copy (one config may serve many pieces)
            config = dataclasses.replace(config, max_steps=step_cap(furniture))
        self.config = config
        self.cell = AssemblyCell(furniture, embodiment, self.config.cell)
        self.spec = self.cell.spec
        self._leg_geometry = leg_geometry(self.spec)
        self.pixels = pixels
        self.pixels_size = tuple(pixels_size)
        self._grasp_offset = None
        self.steps = 0
        self.skill = Skill.PICK

    # -- episode -----------------------------------------------------------------------
    def sample_initial_state(self, rng: np.random.Generator) -> dict:
        c = self.config
        u = lambda r: float(rng.uniform(*r))  # noqa: E731
        return dict(top_xy=(u(c.top_x), u(c.top_y)), top_yaw=u(c.top_yaw), rack_xy=(u(c.rack_x), u(c.rack_y)),
                    leg_yaw=u(c.leg_yaw))

    def reset(self, rng: np.random.Generator, initial_state: dict | None = None) -> None:
        self.initial_state = initial_state or self.sample_initial_state(rng)
        self.cell.reset(rng, **self.initial_state)
        self.steps = 0
        self.skill = Skill.PICK
        self.assembled = False

    def decode_action(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Tool target pose and gripper command of a normalized action in ``[-1, 1]^7`` (components
        outside the bounds are clipped to them; complex or boolean actions are refused)."""
        if np.iscomplexobj(action) or np.asarray(action).dtype.kind in "bUSOV":
            raise TypeError(f"action must hold {ACTION_DIM} real numbers, got dtype {np.asarray(action).dtype}")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action contains NaN or inf: {action.tolist()}")
        action = np.clip(action, -1.0, 1.0)
        c, cell = self.config, self.cell
        pos = cell.tcp_pos + action[:3] * c.max_translation
        quat = quat_mul(axis_angle_quat(action[3:6] * c.max_rotation), cell.tcp_quat)
        return pos, quat, float(action[6])

    def encode_target(self, pos, quat, grip: float) -> np.ndarray:
        """The normalized action that asks for tool target ``(pos, quat)`` (clipped to bounds)."""
        c, cell = self.config, self.cell
        delta = (np.asarray(pos) - cell.tcp_pos) / c.max_translation
        rot = rotvec_of(quat_mul(quat, quat_conj(cell.tcp_quat))) / c.max_rotation
        return np.clip(np.concatenate([delta, rot, [grip]]), -1.0, 1.0)

    def step(self, action: np.ndarray, skill: int) -> dict:
        """Run one policy step; returns reward, goal, achieved, skill_done, success, terminated, truncated, safety."""
        if not (isinstance(skill, (int, np.integer)) and 0 <= int(skill) < NUM_SKILLS):
            raise ValueError(f"unknown skill index {skill!r}; skills are {dict(enumerate(SKILL_NAMES))}")
        pos, quat, grip = self.decode_action(action)
        self.skill = Skill(int(skill))
        outcome = self.cell.move(pos, quat, grip)
        self.steps += 1
        diverged = outcome.reason == "diverged"
        if diverged:
            log.warning("physics diverged at policy step %d: %s; truncating the episode", self.steps, outcome.message)
        self.assembled = self.is_success()
        skill_done = self.skill_done(self.skill)
        dropped = self.leg_dropped()
        achieved = self.achieved()
        goal = self.goal(self.skill, achieved)
        reward = self.reward(self.skill, skill_done, goal, achieved)
        return {
            "reward": reward,
            "goal": goal,
            "achieved": achieved,
            "skill_done": skill_done,
            "success": self.assembled,
            "terminated": self.assembled or dropped,
            "truncated": diverged or self.steps >= self.config.max_steps,
            "safety": int(outcome.safety),
            "diverged": diverged,
            "move": outcome.reason,
            "ticks": outcome.ticks,
        }

    # -- geometry of the goals ---------------------------------------------------------
    def top_frame(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self.cell.body_pose(self.cell.top_body)
        return pose[:3], pose[3:]

    def hole_axis(self) -> np.ndarray:
        return self.cell.hole_axis

    def tip_in_hole(self) -> np.ndarray:
        """Leg tip position in the hole frame (z < 0 below the top's face)."""
        hole_pos, hole_quat = self.cell.hole_pose
        return quat_rotate(quat_conj(hole_quat), self.cell.data.xpos[self.cell.leg_body] - hole_pos)

    def grasp_tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool pose that grasps the leg where it is now, at the twist nearest the wrist's neutral."""
        grasp, candidates = grasp_candidates(self.spec, self.cell.body_pose(self.cell.leg_body), geometry=self._leg_geometry)
        return grasp, min(candidates, key=lambda q: abs(self.cell.driver.twist_of(q)))

    def achieved(self) -> np.ndarray:
        """The achieved state in goal layout, in the top frame."""
        cell = self.cell
        top_pos, top_quat = self.top_frame()
        ee_pos, ee_quat = _to_frame(top_pos, top_quat, cell.tcp_pos, cell.tcp_quat)
        leg = cell.body_pose(cell.leg_body)
        leg_pos, leg_quat = _to_frame(top_pos, top_quat, leg[:3], leg[3:])
        return np.concatenate([ee_pos, ee_quat, leg_pos, leg_quat, [cell.thread_depth], [cell.gripper_width]])

    def goal(self, skill: int, achieved: np.ndarray | None = None) -> np.ndarray:
        """The task's goal for ``skill`` from the current true state, in goal layout (top frame);
        ``achieved`` is the current :meth:`achieved` state when the caller has it already."""
        cell, spec = self.cell, self.spec
        skill = Skill(int(skill))
        top_pos, top_quat = self.top_frame()
        g = self.achieved() if achieved is None else achieved.copy()
        hole_pos, axis = cell.hole_pose[0], cell.hole_axis
        leg = cell.body_pose(cell.leg_body)

        def put_leg(tip_world, quat_world=None):
            if quat_world is None:  # the leg as it is, its axis turned onto the hole's
                quat_world = align_axis(leg[3:], cell.leg_axis(), axis)
            p, q = _to_frame(top_pos, top_quat, tip_world, quat_world)
            g[7:10], g[10:14] = p, q
            # Keep the tool where a rigid grasp would carry it.
            tool_in_leg = _to_frame(leg[:3], leg[3:], cell.tcp_pos, cell.tcp_quat)
            ee_w = tip_world + quat_rotate(quat_world, tool_in_leg[0])
            g[0:3], g[3:7] = _to_frame(top_pos, top_quat, ee_w, quat_mul(quat_world, tool_in_leg[1]))

        if skill == Skill.PICK:
            pos, quat = self.grasp_tool_pose() if not cell.grasped else (cell.tcp_pos, cell.tcp_quat)
            g[0:3], g[3:7] = _to_frame(top_pos, top_quat, pos + [0, 0, 0.04], quat)
            g[15] = spec.leg_width
        elif skill == Skill.REACH:
            put_leg(hole_pos + axis * 0.012)
        elif skill == Skill.INSERT:
            put_leg(hole_pos - axis * (spec.entry_depth + 0.0005))
        elif skill == Skill.SCREW:
            room = max(0.0, cell.wrist_twist + cell.config.wrist_limit)
            depth = min(spec.thread_travel, cell.thread_depth + room * spec.thread_pitch / (2 * math.pi))
            g[14] = depth
            put_leg(hole_pos - axis * (spec.entry_depth + depth))
        elif skill == Skill.ADJUST:
            ready = quat_mul(axis_angle_quat([0, 0, cell.config.wrist_limit * 0.9 - cell.wrist_twist]), cell.tcp_quat)
            g[3:7] = _to_frame(top_pos, top_quat, cell.tcp_pos, ready)[1]
            g[15] = GRIPPER_MAX_OPENING
        return g

    # -- termination, reward, success --------------------------------------------------
    def skill_done(self, skill: int) -> bool:
        """The termination function ``beta_z(s)`` of ``skill`` on the current true state."""
        cell, spec = self.cell, self.spec
        skill = Skill(int(skill))
        if skill == Skill.PICK:
            rack_top = spec.thread_length * 0.6
            return cell.grasped and cell.data.xpos[cell.leg_body][2] > rack_top + 0.01
        if skill == Skill.REACH:
            # On the axis, aligned, at most 25 mm above the face: also a leg taken past the hover
            # point straight into the hole (the heuristic always stops at the hover point).
            tip = self.tip_in_hole()
            return (cell.grasped and math.hypot(tip[0], tip[1]) < 0.003 and tip[2] < 0.025
                    and angle_between(cell.leg_axis(), self.hole_axis()) < math.radians(5))
        if skill == Skill.INSERT:
            return cell.engaged
        if skill == Skill.SCREW:
            out_of_room = cell.grasped and cell.wrist_twist < -cell.config.wrist_limit + math.radians(15)
            return self.thread_complete() or (cell.engaged and out_of_room)
        # ADJUST: the open fingers back around the bar with room to twist (screw closes them).
        return (not cell.grasped and cell.gripper_width > spec.leg_width + 0.005
                and cell.wrist_twist > cell.config.wrist_limit - math.radians(25) and self.tool_around_bar())

    def tool_around_bar(self) -> bool:
        """Whether closing the fingers now would grasp the bar: the bar's axis between the open
        fingers, overlapping the pads' width by at least 5 mm, and the tool centre point at least
        12 mm below the bar's far end (the pads on the bar; an adjust backs off to 10 mm).
        A learned grasp off the bar's centre regrasps as far off it as it held."""
        cell = self.cell
        leg = cell.body_pose(cell.leg_body)
        bar_axis = quat_rotate(leg[3:], self._leg_geometry["bar_axis"])
        # The end tag sits at the middle of the bar's far end.
        from_end = cell.tcp_pos - (leg[:3] + quat_rotate(leg[3:], self._leg_geometry["tag_pos"]))
        along = -float(from_end @ bar_axis)
        # The bar axis's point level with the tool centre point, in the tool frame.
        offset = quat_rotate(quat_conj(cell.tcp_quat), -(from_end + along * bar_axis))
        pad_half_width = float(cell.model.geom_size[cell.tactile.pad_geoms[0], 0])
        half_width = self.spec.leg_width / 2
        return (along >= 0.012 and abs(offset[1]) + half_width < cell.gripper_width / 2
                and abs(offset[0]) < pad_half_width + half_width - 0.005)

    def thread_complete(self) -> bool:
        return self.cell.engaged and self.cell.thread_depth >= self.spec.thread_travel - self.config.depth_tolerance

    def is_success(self) -> bool:
        """Leg within tolerance of the assembled pose (tip on the hole axis at full depth, axis
        aligned) and the thread fully driven."""
        if not self.thread_complete():
            return False
        c, spec = self.config, self.spec
        tip = self.tip_in_hole()
        target_depth = -(spec.entry_depth + spec.thread_travel)
        error = math.sqrt(tip[0] ** 2 + tip[1] ** 2 + (tip[2] - target_depth) ** 2)
        return (error < c.success_position_tolerance
                and angle_between(self.cell.leg_axis(), self.hole_axis()) < c.success_angle_tolerance)

    def leg_dropped(self) -> bool:
        """The leg left the work area (fell off the surface): the episode cannot be recovered."""
        pos = self.cell.data.xpos[self.cell.leg_body]
        return bool(pos[2] < -0.02 or np.abs(pos[:2]).max() > 0.4)

    def reward(self, skill: int, skill_done: bool, goal: np.ndarray | None = None,
               achieved: np.ndarray | None = None) -> float:
        """The paper's reward of the current state for ``skill`` (its goal and achieved state
        computed unless given)."""
        s = self.achieved() if achieved is None else achieved
        g = self.goal(skill, s) if goal is None else goal
        c = self.config
        return float(goal_reward(s, g, int(skill), r_penalty=c.r_penalty, alpha=c.alpha,
                                 reached=np.asarray(bool(skill_done))))

    # -- observations ------------------------------------------------------------------
    def observation(self) -> dict[str, np.ndarray]:
        """Proprio (100 Hz, current), tactile (last 30 Hz frame), vision (last 15 Hz frame past
        its latency) and optional pixels."""
        cell = self.cell
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(cell.model, cell.data, mujoco.mjtObj.mjOBJ_SITE, cell.tcp_site, vel, 0)
        tcp_pos, tcp_quat = cell.tcp_pos, cell.tcp_quat
        # The wrist's twist is its joint angle, as a robot reports it: what is left of the joint's
        # range decides when a screw must stop and how far an adjust turns back, and a network
        # reads it from the tool quaternion only coarsely.
        proprio = PROPRIO.pack({"tcp_pos": tcp_pos, "tcp_quat": tcp_quat, "tcp_lin_vel": vel[3:], "tcp_ang_vel": vel[:3],
                                "gripper_width": cell.gripper_width, "pad_force": cell.pad_force,
                                "wrist_twist": cell.wrist_twist})
        cam = cell.camera
        # The camera tracks the parts' tags; the assembly target (the hole) follows from the top's
        # estimated pose and the furniture's CAD, as a tag-based pipeline derives it. The hole
        # relative to the tool (a calibrated camera's target in robot coordinates) spares a
        # network the subtraction of two standardized inputs: the reach's precision hangs on it.
        # The leg as tracked while held (hidden tags and 50 ms of latency leave the raw estimate
        # centimetres behind a moving leg): its tip in the hole's frame (what beta_reach judges,
        # alike on every furniture), then the tip's offset to the hole and the turn that puts the
        # leg's axis onto the hole's, both in the world frame: the frame of the actions that
        # correct them, so that a tilted hole asks for the turn it needs and not for a reading
        # of the axis the square table's upright holes never gave. The leg's raw estimate enters
        # relative to the tool: where in the cell the parts stand is another furniture's business.
        hole_pos, hole_quat = hole_pose_world(self.spec, cam.estimate[1])
        leg_pos, leg_quat = cell.leg_tracker.pose(tcp_pos, tcp_quat)
        axis_turn = shortest_rotation(quat_rotate(leg_quat, [0.0, 0.0, 1.0]), quat_rotate(hole_quat, [0.0, 0.0, 1.0]))
        leg_estimate = cam.estimate[0]
        vision = VISION.pack({"leg_from_tool": leg_estimate[:3] - tcp_pos, "leg_quat": leg_estimate[3:],
                              "hole_pos": hole_pos, "hole_quat": hole_quat, "visible": cam.visible,
                              "hole_from_tool": hole_pos - tcp_pos,
                              "tip_in_hole": quat_rotate(quat_conj(hole_quat), leg_pos - hole_pos),
                              "axis_turn": np.zeros(3) if axis_turn is None else axis_turn,
                              "tip_offset": hole_pos - leg_pos})
        obs = {"proprio": proprio, "vision": vision, "tactile": cell.tactile_image.copy()}
        if self.pixels:
            h, w = self.pixels_size
            obs["pixels"] = np.ascontiguousarray(cell.render(width=w, height=h).transpose(2, 0, 1))
        return obs

    def state(self, achieved: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Privileged truth: 6D poses of the parts (world), thread depth, the achieved state
        (``achieved``, when the caller has it already)."""
        cell = self.cell
        return {
            "leg_pose": cell.body_pose(cell.leg_body).astype(np.float32),
            "top_pose": cell.body_pose(cell.top_body).astype(np.float32),
            "thread_depth": np.array([cell.thread_depth], dtype=np.float32),
            "achieved": (self.achieved() if achieved is None else achieved).astype(np.float32),
        }

    @property
    def tactile_shape(self) -> tuple[int, ...]:
        return tuple(self.cell.tactile_image.shape)

