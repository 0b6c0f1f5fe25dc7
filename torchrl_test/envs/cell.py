"""The physics of the assembly cell: model and data, the 100 Hz Cartesian controller, the thread,
the sensors and the contact-safety monitor.

:class:`AssemblyCell` knows nothing of skills, rewards or episodes (that is
:mod:`torchrl_test.envs.task`); it moves the tool, engages and drives the thread, and reports
what the sensors see.

Examples:
    >>> import numpy as np
    >>> from torchrl_test.envs.cell import AssemblyCell
    >>> cell = AssemblyCell("square_table")
    >>> cell.reset(np.random.default_rng(0))
    >>> outcome = cell.move(cell.tcp_pos + [0, 0, 0.02], cell.tcp_quat, grip=-1.0)
    >>> outcome.reason
    'reached'
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
from dm_control import mjcf

from torchrl_test.envs.embodiment import FloatingDriver, clip_tool_twist
from torchrl_test.envs.furniture import FurnitureSpec, get_furniture
from torchrl_test.envs.geometry import (
    angle_between,
    axis_angle_quat,
    cross,
    quat_conj,
    quat_mul,
    quat_rotate,
    rotvec_of,
    vector_norm,
)
from torchrl_test.envs.jaco import JacoDriver
from torchrl_test.envs.safety import SafetyMonitor, SafetyRule
from torchrl_test.envs.scene import CAMERA_POS, build_scene, hole_pose_world
from torchrl_test.envs.sensors import HeldPartTracker, PoseCamera, TactilePads

__all__ = ["AssemblyCell", "CellConfig", "MoveOutcome", "TOOL_DOWN"]

_BADQPOS, _BADQVEL, _BADQACC = (int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                                int(mujoco.mjtWarning.mjWARN_BADQACC))
_DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                        mujoco.mjtWarning.mjWARN_BADQACC)
# As plain ints: comparing an array with a bound enum converts every element to an object.
_EQUALITY_CONSTRAINT = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
# How far the slide may lead or lag its hinge on the helix (its normal error is about 20 um).
_HELIX_SLACK = 2e-4


#: Orientation of a tool pointing straight down (its +z along world -z), closing along world y.
TOOL_DOWN = np.array([0.0, 1.0, 0.0, 0.0])


@dataclass
class CellConfig:
    """Rates, limits and sensor settings of the cell (SI units).

    ``thread_friction`` is the friction coefficient of the engaged thread: the hinge's friction
    torque grows by ``thread_friction * thread_radius`` per newton of axial load, which must beat
    the lead (``pitch / 2 pi`` per newton) for the thread to be self-locking.

    ``engage_lateral_tolerance``: how far off the hole axis (m) a stub tip at the entry depth
    engages; None takes the farthest a stub seated in the square socket can sit from the axis
    (in a corner: ``hole_clearance * sqrt(2)``) plus 0.1 mm of contact give, so that every seated,
    aligned stub engages, as a thread's lead-in catches it.
    """

    control_dt: float = 0.01
    tactile_hz: float = 30.0
    vision_hz: float = 15.0
    vision_latency: float = 0.05
    vision_noise: float = 0.0
    vision_rotation_noise: float = 0.0
    max_speed: float = 0.3
    max_angular_speed: float = 3.0
    max_grip_force: float = 40.0
    open_force: float = 10.0
    workspace_low: tuple[float, float, float] = (-0.25, -0.25, 0.01)
    workspace_high: tuple[float, float, float] = (0.25, 0.25, 0.32)
    max_tilt: float = math.radians(35.0)
    wrist_limit: float = math.radians(100.0)
    reach_tolerance: float = 0.002
    reach_angle_tolerance: float = math.radians(3.0)
    engage_lateral_tolerance: float | None = None
    engage_angle_tolerance: float = math.radians(5.0)
    thread_friction: float = 0.3
    safety: dict = field(default_factory=dict)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first out-of-range field (noise levels must be >= 0,
        rates and limits > 0, the workspace low corner below the high one)."""
        for name in ("vision_noise", "vision_rotation_noise", "vision_latency"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"CellConfig.{name} must be a finite number >= 0, got {value!r}")
        for name in ("control_dt", "tactile_hz", "vision_hz", "max_speed", "max_angular_speed", "max_grip_force"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"CellConfig.{name} must be a finite number > 0, got {value!r}")
        if len(self.workspace_low) != 3 or len(self.workspace_high) != 3 or any(
                not lo < hi for lo, hi in zip(self.workspace_low, self.workspace_high, strict=True)):
            raise ValueError(f"CellConfig.workspace_low must lie below workspace_high in x, y and z, got "
                             f"{self.workspace_low!r} and {self.workspace_high!r}")


@dataclass
class MoveOutcome:
    """How a controlled move ended: ``reached``, ``timeout``, ``safety`` or ``diverged``."""

    reason: str
    ticks: int
    safety: SafetyRule = SafetyRule.NONE
    message: str = ""


class AssemblyCell:
    """Compiled cell for one furniture and embodiment, with controller and sensors.

    Args:
        furniture: registered name or a :class:`~torchrl_test.envs.furniture.FurnitureSpec`.
        embodiment: ``"floating"`` (a 6-DoF gripper driven through a mocap weld) or ``"jaco"``
            (dm_control's Kinova Jaco arm, damped least-squares differential IK).
        config: a :class:`CellConfig`.
    """

    def __init__(self, furniture: str | FurnitureSpec, embodiment: str = "floating", config: CellConfig | None = None,
                 render_quality: str = "fast"):
        self.spec = get_furniture(furniture)
        self.embodiment = embodiment
        self.config = config or CellConfig()
        self.config.validate()  # before the scene is built
        self.root, self.names = build_scene(self.spec, embodiment=embodiment, render_quality=render_quality)
        self.physics = mjcf.Physics.from_mjcf_model(self.root)
        self.model: mujoco.MjModel = self.physics.model.ptr
        self.data: mujoco.MjData = self.physics.data.ptr
        m, n = self.model, self.names
        body = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        self._substeps = max(1, round(self.config.control_dt / m.opt.timestep))
        self.tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n.tcp)
        self.leg_body, self.top_body, self.rack_body = body(n.leg), body(n.top), body(n.rack)
        self.thread_body = body(n.thread)
        self.palm_body = body(n.palm)
        self.top_mocap = int(m.body_mocapid[self.top_body])
        self.rack_mocap = int(m.body_mocapid[self.rack_body])
        self.weld_eq = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, n.thread_weld)
        self.ledge_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n.ledge)
        joint = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
        self.slide_qadr = int(m.jnt_qposadr[joint(n.thread_slide)])
        self.hinge_qadr = int(m.jnt_qposadr[joint(n.thread_hinge)])
        self._hinge_dof = int(m.jnt_dofadr[joint(n.thread_hinge)])
        self._slide_dof = int(m.jnt_dofadr[joint(n.thread_slide)])
        self._hinge_friction = float(m.dof_frictionloss[self._hinge_dof])
        self._helix_eq = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "thread_helix")
        # Self-locking needs friction torque mu * r * F to outgrow the helix's F * pitch / 2 pi.
        if self.config.thread_friction * self.spec.thread_radius <= self.spec.thread_pitch / (2 * math.pi):
            raise ValueError(f"thread_friction={self.config.thread_friction} does not lock a thread of pitch "
                             f"{self.spec.thread_pitch} m and radius {self.spec.thread_radius} m")
        if self.config.engage_lateral_tolerance is not None and self.config.engage_lateral_tolerance < 0:
            raise ValueError(f"CellConfig.engage_lateral_tolerance must be >= 0 m, got {self.config.engage_lateral_tolerance}")
        self.engage_lateral_tolerance = (self.spec.hole_clearance * math.sqrt(2) + 1e-4
                                         if self.config.engage_lateral_tolerance is None
                                         else float(self.config.engage_lateral_tolerance))
        self.leg_qadr = int(m.jnt_qposadr[joint("leg_free")])
        self.finger_qadr = [int(m.jnt_qposadr[joint(j)]) for j in n.finger_joints]
        self.finger_act = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in n.finger_actuators]
        self._finger_dofs = [int(m.jnt_dofadr[joint(j)]) for j in n.finger_joints]
        self._is_leg_geom = (m.geom_bodyid == self.leg_body).tolist()
        self.tactile = TactilePads(m, n.tactile_sensors, n.pads, n.tactile_geoms)
        self.camera = PoseCamera(
            m, CAMERA_POS, {"leg": (n.leg, n.leg_tags), "top": (n.top, n.top_tag)},
            rate_hz=self.config.vision_hz, latency_s=self.config.vision_latency,
            noise_std=self.config.vision_noise, rotation_noise_std=self.config.vision_rotation_noise,
            reference_site=n.tcp,
        )
        self.leg_tracker = HeldPartTracker(self.camera, 0)
        self.safety = SafetyMonitor(**self.config.safety)
        if embodiment == "floating":
            self.driver = FloatingDriver(self)
        else:
            self.driver = JacoDriver(self)
        self.tactile_image, self.pad_force = self.tactile.read(self.data)
        self._tactile_period = 1.0 / self.config.tactile_hz

    # -- state -------------------------------------------------------------------------
    @property
    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_site].copy()

    @property
    def tcp_quat(self) -> np.ndarray:
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, self.data.site_xmat[self.tcp_site])
        return q

    def body_pose(self, body: int) -> np.ndarray:
        return np.concatenate([self.data.xpos[body], self.data.xquat[body]])

    @property
    def hole_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (on the top's face) and orientation (+z out of the hole) of the target
        hole; the top is clamped, so this is fixed from one reset to the next."""
        return self._hole_pos, self._hole_quat

    @property
    def hole_axis(self) -> np.ndarray:
        return self._hole_axis

    @property
    def thread_depth(self) -> float:
        """How far the thread has been driven since engagement, m (0 when not engaged)."""
        return float(self.data.qpos[self.slide_qadr])

    @property
    def engaged(self) -> bool:
        return bool(self.data.eq_active[self.weld_eq])

    @property
    def gripper_width(self) -> float:
        return float(sum(self.data.qpos[a] for a in self.finger_qadr))

    @property
    def wrist_twist(self) -> float:
        """Twist of the wrist about its axis, relative to the neutral twist (radians)."""
        return self.driver.wrist_twist()

    def leg_contacts(self) -> tuple[bool, bool]:
        """Whether each pad touches the leg."""
        left, right = self.tactile.pad_geoms
        is_leg = self._is_leg_geom
        touch_left = touch_right = False
        # A few dozen contacts at most: a loop over them beats a dozen array operations.
        for g1, g2 in self.data.contact.geom.tolist():
            if is_leg[g2]:
                touch_left, touch_right = touch_left or g1 == left, touch_right or g1 == right
            if is_leg[g1]:
                touch_left, touch_right = touch_left or g2 == left, touch_right or g2 == right
        return touch_left, touch_right

    @property
    def grasped(self) -> bool:
        left, right = self.leg_contacts()
        return left and right and self.gripper_width > 0.5 * self.spec.leg_width

    def leg_axis(self) -> np.ndarray:
        return quat_rotate(self.data.xquat[self.leg_body], [0.0, 0.0, 1.0])

    # -- reset -------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, *, top_xy=(0.0, -0.07), top_yaw=0.0, rack_xy=(0.0, 0.1),
              leg_yaw=0.0, tool_pos=(0.0, 0.02, 0.2)) -> None:
        """Place the top, the rack and the leg, open the gripper above the cell, settle physics."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.mocap_pos[self.top_mocap] = [top_xy[0], top_xy[1], 0.0]
        d.mocap_quat[self.top_mocap] = axis_angle_quat([0, 0, top_yaw])
        d.mocap_pos[self.rack_mocap] = [rack_xy[0], rack_xy[1], 0.0]
        d.mocap_quat[self.rack_mocap] = [1, 0, 0, 0]
        d.eq_active[self.weld_eq] = 0
        m.dof_frictionloss[self._hinge_dof] = self._hinge_friction
        m.geom_contype[self.ledge_geom] = 1
        m.geom_conaffinity[self.ledge_geom] = 1
        leg = d.qpos[self.leg_qadr : self.leg_qadr + 7]
        leg[:3] = [rack_xy[0], rack_xy[1], 0.0021]
        leg[3:] = axis_angle_quat([0, 0, leg_yaw])
        self.driver.reset(np.asarray(tool_pos, float), TOOL_DOWN.copy())
        for adr, act in zip(self.finger_qadr, self.finger_act, strict=True):
            d.qpos[adr] = d.ctrl[act] = 0.035
        self._set_grip(-1.0)
        mujoco.mj_forward(m, d)
        # The top is clamped for the whole episode: its hole frame is computed once.
        self._hole_pos, self._hole_quat = hole_pose_world(self.spec, self.body_pose(self.top_body))
        self._hole_quat_inv = quat_conj(self._hole_quat)
        self._hole_axis = quat_rotate(self._hole_quat, [0.0, 0.0, 1.0])
        self.safety.reset()
        self.camera.rng = rng
        self.tactile_frames = 0
        for _ in range(20):
            self._physics_tick()
        self.camera.reset(d, rng)
        self.tactile_image, self.pad_force = self.tactile.read(d)
        self.leg_tracker.reset()
        self._next_tactile = d.time + self._tactile_period

    # -- control -----------------------------------------------------------------------
    def clip_target(self, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project a tool target into the workspace and the rotation limits (tilt and wrist twist)."""
        cfg = self.config
        pos = np.clip(pos, cfg.workspace_low, cfg.workspace_high)
        quat = quat / vector_norm(quat)
        # Tilt: angle of the tool axis from straight down.
        axis = quat_rotate(quat, [0, 0, 1.0])
        tilt = angle_between(axis, [0, 0, -1.0])
        if tilt > cfg.max_tilt:
            correction_axis = cross(axis, [0, 0, -1.0])
            norm = vector_norm(correction_axis)
            if norm > 1e-9:
                quat = quat_mul(axis_angle_quat(correction_axis / norm * (tilt - cfg.max_tilt)), quat)
        quat = clip_tool_twist(quat, cfg.wrist_limit)
        return pos, quat

    def _set_grip(self, grip: float) -> None:
        """Finger servo target and force limit of gripper command ``grip`` (<= 0 opens; > 0
        closes with ``grip * max_grip_force`` per finger, aiming past closure so the force limit,
        not the servo error, sets the squeeze)."""
        cfg = self.config
        force = cfg.open_force if grip <= 0 else grip * cfg.max_grip_force
        for act in self.finger_act:
            self.data.ctrl[act] = 0.035 if grip <= 0 else -0.05
            self.model.actuator_forcerange[act] = [-force, force]

    def _physics_tick(self) -> None:
        mujoco.mj_step(self.model, self.data, self._substeps)
        self._update_thread()
        if self.data.eq_active[self.weld_eq]:
            self._lock_thread()

    def _lock_thread(self) -> None:
        """Make the engaged thread self-locking: only a turn of the leg advances it.

        The helix (a slide coupled to a hinge by a soft equality) is back-drivable: pushing the
        held leg down turns it in the fingers, or, against friction, stretches the helix by
        millimetres, and either screws the leg in without a turn of the tool. A real coarse thread
        is self-locking because its friction torque ``mu * r * F`` grows with the axial load ``F``
        faster than the torque the lead turns the load into, ``F * pitch / (2 pi)``. So, once per
        control tick, the hinge's friction is set from the helix's load, and a slide that has run
        ahead of (or behind) its hinge by more than the helix's normal compliance is put back on
        the helix.
        """
        m, d = self.model, self.data
        nefc = d.nefc
        rows = (d.efc_type[:nefc] == _EQUALITY_CONSTRAINT) & (d.efc_id[:nefc] == self._helix_eq)
        load = float(np.abs(d.efc_force[:nefc][rows]).sum())
        m.dof_frictionloss[self._hinge_dof] = self._hinge_friction + self.config.thread_friction * self.spec.thread_radius * load
        on_helix = d.qpos[self.hinge_qadr] * self.spec.thread_pitch / (2 * math.pi)
        ahead = d.qpos[self.slide_qadr] - on_helix
        if abs(ahead) > _HELIX_SLACK:
            d.qpos[self.slide_qadr] = on_helix + math.copysign(_HELIX_SLACK, ahead)
            d.qvel[self._slide_dof] = 0.0

    def _update_thread(self) -> None:
        if self.data.eq_active[self.weld_eq]:
            return
        rel = quat_rotate(self._hole_quat_inv, self.data.xpos[self.leg_body] - self._hole_pos)
        if -rel[2] < self.spec.entry_depth:
            return
        cfg = self.config
        if (math.hypot(rel[0], rel[1]) <= self.engage_lateral_tolerance
                and angle_between(self.leg_axis(), self._hole_axis) <= cfg.engage_angle_tolerance):
            self._engage()

    def _engage(self) -> None:
        d, m = self.data, self.model
        thread_pos, thread_quat = d.xpos[self.thread_body], d.xquat[self.thread_body]
        leg_pos, leg_quat = d.xpos[self.leg_body], d.xquat[self.leg_body]
        # relpose: the leg's pose in the thread frame, locked as it is now (no jump).
        m.eq_data[self.weld_eq, 0:3] = 0.0
        m.eq_data[self.weld_eq, 3:6] = quat_rotate(quat_conj(thread_quat), leg_pos - thread_pos)
        m.eq_data[self.weld_eq, 6:10] = quat_mul(quat_conj(thread_quat), leg_quat)
        m.eq_data[self.weld_eq, 10] = 1.0
        # Keep the weld's anchor at the leg tip so it constrains the tip position.
        m.eq_data[self.weld_eq, 0:3] = 0.0
        d.eq_active[self.weld_eq] = 1
        m.geom_contype[self.ledge_geom] = 0
        m.geom_conaffinity[self.ledge_geom] = 0

    def move(self, pos, quat, grip: float, *, max_ticks: int | None = None) -> MoveOutcome:
        """Drive the tool to ``(pos, quat)`` with gripper command ``grip`` at 100 Hz until it is
        reached (and the fingers have settled), a timeout, or a safety halt."""
        cfg = self.config
        pos, quat = self.clip_target(np.asarray(pos, float), np.asarray(quat, float))
        self._set_grip(grip)
        start_pos, start_quat = self.driver.command_pose()
        delta = pos - start_pos
        rotvec = rotvec_of(quat_mul(quat, quat_conj(start_quat)))
        distance, angle = vector_norm(delta), vector_norm(rotvec)
        speed = min(cfg.max_speed, self.driver.max_speed)
        angular_speed = min(cfg.max_angular_speed, self.driver.max_angular_speed)
        duration = max(distance / speed, angle / angular_speed)
        n_motion = max(1, math.ceil(duration / cfg.control_dt))
        if max_ticks is None:
            max_ticks = n_motion + 60
        self.safety.start_move(grip, self)
        data, warnings = self.data, self.data.warning.number  # a view: read each tick, no copy
        command, tick_physics = self.driver.command, self._physics_tick
        settled = 0
        for tick in range(1, max_ticks + 1):
            frac = min(1.0, tick / n_motion)
            if frac < 1.0:
                command(start_pos + frac * delta, quat_mul(axis_angle_quat(frac * rotvec), start_quat))
            else:
                command(pos, quat)
            tick_physics()
            if (warnings[_BADQPOS] or warnings[_BADQVEL] or warnings[_BADQACC]
                    or not math.isfinite(data.qpos.sum())):
                unstable = [w.name for w in _DIVERGENCE_WARNINGS if data.warning[w].number]
                return MoveOutcome("diverged", tick, message=f"physics diverged ({', '.join(unstable) or 'NaN state'})")
            self.camera.update(data, data.time)
            if data.time + 1e-9 >= self._next_tactile:
                self._next_tactile += self._tactile_period
                self.tactile_image, self.pad_force = self.tactile.read(data, self.tactile_image)
                self.tactile_frames += 1
                self.leg_tracker.update(self.pad_force, self.tcp_pos, self.tcp_quat, data.time)
                rule = self.safety.check(self.tactile_image, self.pad_force, self)
                if rule is not SafetyRule.NONE:
                    self.driver.hold()
                    return MoveOutcome("safety", tick, rule, self.safety.message)
            if frac >= 1.0:
                settled = settled + 1 if self._fingers_still() else 0
                if settled >= 3:
                    err = vector_norm(data.site_xpos[self.tcp_site] - pos)
                    ang = vector_norm(rotvec_of(quat_mul(self.tcp_quat, quat_conj(quat))))
                    if err < cfg.reach_tolerance and ang < cfg.reach_angle_tolerance:
                        return MoveOutcome("reached", tick)
        return MoveOutcome("timeout", max_ticks)

    def _fingers_still(self) -> bool:
        qvel = self.data.qvel
        return all(abs(qvel[dof]) < 0.005 for dof in self._finger_dofs)

    def render(self, width: int = 320, height: int = 240, camera: str | None = None) -> np.ndarray:
        """An RGB frame from the fixed camera (or ``camera``)."""
        return self.physics.render(height=height, width=width, camera_id=camera or self.names.camera)
