"""dm_control's Kinova Jaco arm carrying the tactile gripper, driven by differential IK.

No Kinova Gen3 model installs offline, so the arm embodiment uses the 6-DoF Jaco that ships with
``dm_control`` (``dm_control.entities.manipulators.kinova``). The gripper of
``assets/gripper.xml`` replaces Jaco's hand at the wrist site. Each 100 Hz tick the driver turns
the commanded tool pose into joint velocities for the arm's velocity servos by damped
least-squares: ``qdot = J^T (J J^T + lambda^2 I)^-1 v`` with ``v`` the feed-forward plus
proportional tool twist. Arm links do not collide with each other (a folded Jaco otherwise sits
in dozens of mesh contacts and runs an order of magnitude slower).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from dm_control import mjcf

from torchrl_test.envs.embodiment import Driver
from torchrl_test.envs.geometry import quat_conj, quat_mul, quat_rotate, rotvec_of

__all__ = ["attach_jaco", "JacoDriver", "ARM_BASE"]

ARM_BASE = np.array([-0.55, 0.0, 0.0])
JOINTS = tuple(f"jaco_arm/joint_{i}" for i in range(1, 7))
#: Joint speed limits of the velocity servos (rad/s): those of a current collaborative arm.
MAX_JOINT_SPEED = math.radians(90.0)
#: An elbow-up configuration near the cell's start pose, where the reset's IK starts.
READY_GUESS = (3.293, 3.931, 1.25, 3.277, 5.751, 1.858)


def attach_jaco(root: mjcf.RootElement, gripper: mjcf.RootElement) -> None:
    """Add the Jaco arm to ``root`` at :data:`ARM_BASE`, carrying ``gripper`` through a compliant
    wrist coupling.

    The gripper is a free body tied to the arm's flange by a soft weld: a remote-centre-compliance
    wrist, as peg-in-hole cells use, so contact forces deflect the tool a little instead of
    fighting a stiff arm. The IK drives the flange site ``jaco_arm/tool_target``, where the tool
    centre point sits when the coupling is unloaded.
    """
    from dm_control.entities.manipulators.kinova import JacoArm

    arm = JacoArm()
    for actuator in arm.actuators:
        actuator.ctrlrange = (-MAX_JOINT_SPEED, MAX_JOINT_SPEED)
    for geom in arm.mjcf_model.find_all("geom"):
        # Arm links collide with the world but not with each other.
        geom.contype, geom.conaffinity = 2, 1
    for body in arm.mjcf_model.find_all("body"):
        body.gravcomp = 1.0  # as the arm's own controller compensates gravity
    wrist = arm.wrist_site
    flange = wrist.parent
    wrist_quat = np.asarray(wrist.quat, float)
    flange.add("geom", name="flange", type="cylinder", size=[0.03, 0.008], quat=wrist_quat, mass=0.2,
               contype=0, conaffinity=0, rgba=[0.2, 0.2, 0.22, 1])
    flange.add("site", name="tool_frame", quat=wrist_quat, size=[0.004], group=4)
    tcp_offset = np.asarray(gripper.find("site", "tcp").pos, float)
    flange.add("site", name="tool_target", pos=quat_rotate(wrist_quat, tcp_offset), quat=wrist_quat, size=[0.004],
               group=4)
    frame = root.worldbody.attach(arm.mjcf_model)
    frame.pos = ARM_BASE
    tool = root.worldbody.attach(gripper)
    tool.add("freejoint", name="gripper_free")
    root.equality.add("weld", name="wrist_coupling", site1=flange.find("site", "tool_frame"),
                      site2=gripper.find("site", "palm_frame"), solref=[0.01, 1], solimp=[0.95, 0.99, 0.001, 0.5, 2])
    # The coupling's two sides overlap: the wrist links never collide with the gripper.
    for link in (flange, flange.parent):
        for part in gripper.find_all("body"):
            root.contact.add("exclude", body1=link, body2=part)


class JacoDriver(Driver):
    """Damped least-squares differential IK from tool-pose commands to arm joint velocities."""

    damping = 0.05
    gain = 30.0
    # An arm's tool moves slower than a floating gripper's, within its joint speeds.
    max_speed = 0.2
    max_angular_speed = 0.8

    def __init__(self, cell):
        super().__init__(cell)
        m = cell.model
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINTS]
        if min(ids) < 0:
            raise ValueError(f"Jaco joints {JOINTS} not found in the model")
        self.qadr = np.array([m.jnt_qposadr[j] for j in ids])
        self.dofadr = np.array([m.jnt_dofadr[j] for j in ids])
        self.actuators = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in JOINTS])
        self.target_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "jaco_arm/tool_target")
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._damping_eye = self.damping**2 * np.eye(6)
        self._prev_pos = None
        self._ready = None

    def _jacobian(self) -> np.ndarray:
        mujoco.mj_jacSite(self.cell.model, self.cell.data, self._jacp, self._jacr, self.target_site)
        return np.vstack([self._jacp[:, self.dofadr], self._jacr[:, self.dofadr]])

    def _target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the flange holds the tool centre point (the unloaded compliant wrist)."""
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, self.cell.data.site_xmat[self.target_site])
        return self.cell.data.site_xpos[self.target_site].copy(), quat

    def _twist_error(self, pos, quat) -> np.ndarray:
        current_pos, current_quat = self._target_pose()
        return np.concatenate([pos - current_pos, rotvec_of(quat_mul(quat, quat_conj(current_quat)))])

    def _dls(self, twist: np.ndarray) -> np.ndarray:
        jac = self._jacobian()
        return jac.T @ np.linalg.solve(jac @ jac.T + self._damping_eye, twist)

    def reset(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Place the arm so the tool is at ``(pos, quat)`` (IK on kinematics only)."""
        m, d = self.cell.model, self.cell.data
        if self._ready is None:
            d.qpos[self.qadr] = READY_GUESS
        else:
            d.qpos[self.qadr] = self._ready
        for _ in range(300):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err = self._twist_error(pos, quat)
            if np.linalg.norm(err) < 1e-6:
                break
            step = self._dls(err)
            d.qpos[self.qadr] += step * min(1.0, 0.2 / (np.linalg.norm(step) + 1e-12))
        self._ready = d.qpos[self.qadr].copy()
        self.place_gripper(*self._target_pose())
        d.qvel[self.dofadr] = 0.0
        d.ctrl[self.actuators] = 0.0
        self._cmd_pos[:], self._cmd_quat[:] = pos, quat
        self._prev_pos, self._prev_quat = pos.copy(), quat.copy()

    def command(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Joint velocities that track the commanded tool pose (feed-forward plus feedback)."""
        dt = self.cell.config.control_dt
        feedforward = np.concatenate([(pos - self._prev_pos) / dt,
                                      rotvec_of(quat_mul(quat, quat_conj(self._prev_quat))) / dt])
        self._prev_pos, self._prev_quat = np.array(pos, float), np.array(quat, float)
        self._cmd_pos[:], self._cmd_quat[:] = pos, quat
        qdot = self._dls(feedforward + self.gain * self._twist_error(pos, quat))
        self.cell.data.ctrl[self.actuators] = np.minimum(np.maximum(qdot, -MAX_JOINT_SPEED), MAX_JOINT_SPEED)

    def hold(self) -> None:
        super().hold()
        self.cell.data.ctrl[self.actuators] = 0.0
