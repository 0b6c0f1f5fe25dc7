"""How the tool target reaches the physics: the floating gripper's mocap weld.

A driver turns a commanded tool-centre-point pose into actuation each 100 Hz tick. The floating
driver moves a mocap body that a soft weld ties to the palm; the Jaco driver
(:mod:`torchrl_test.envs.jaco`) solves damped least-squares differential IK instead.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from torchrl_test.envs.geometry import axis_angle_quat, quat_mul, quat_rotate, yaw_of_tool

__all__ = ["FloatingDriver", "wrap_angle", "tool_twist", "clip_tool_twist", "NEUTRAL_YAW"]

#: Heading of the closing axis of a tool pointing straight down with zero twist.
NEUTRAL_YAW = -math.pi / 2


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def tool_twist(quat: np.ndarray) -> float:
    """Wrist twist of a downward tool with orientation ``quat``, relative to the neutral twist."""
    return wrap_angle(yaw_of_tool(quat) - NEUTRAL_YAW)


def clip_tool_twist(quat: np.ndarray, limit: float) -> np.ndarray:
    """``quat`` with its wrist twist clipped to ``[-limit, limit]`` (a turn about world z: it
    changes the closing axis' heading one for one)."""
    twist = tool_twist(quat)
    if abs(twist) <= limit:
        return quat
    excess = twist - math.copysign(limit, twist)
    return quat_mul(axis_angle_quat([0.0, 0.0, -excess]), quat)


class Driver:
    """Shared part of the drivers: the TCP offset, the wrist-twist measure, speed limits."""

    max_speed = math.inf
    max_angular_speed = math.inf

    def __init__(self, cell):
        self.cell = cell
        m = cell.model
        self.tcp_offset = m.site_pos[cell.tcp_site].copy()
        self._cmd_pos = np.zeros(3)
        self._cmd_quat = np.array([1.0, 0, 0, 0])
        # dm_control names the attachment frame's free joint "gripper/gripper_free/".
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gripper/gripper_free/")
        if joint < 0:
            raise ValueError("the gripper needs its free joint 'gripper/gripper_free/'")
        self._free_qadr = int(m.jnt_qposadr[joint])

    def _palm_pose(self, pos, quat):
        return pos - quat_rotate(quat, self.tcp_offset), quat

    def place_gripper(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Put the (free) gripper body so that its tool centre point is at ``(pos, quat)``."""
        palm_pos, palm_quat = self._palm_pose(pos, quat)
        qpos = self.cell.data.qpos
        qpos[self._free_qadr : self._free_qadr + 3] = palm_pos
        qpos[self._free_qadr + 3 : self._free_qadr + 7] = palm_quat

    def twist_of(self, quat: np.ndarray) -> float:
        return tool_twist(quat)

    def wrist_twist(self) -> float:
        return self.twist_of(self.cell.tcp_quat)

    def command_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._cmd_pos.copy(), self._cmd_quat.copy()

    def hold(self) -> None:
        """Stop where the tool is now."""
        self.command(self.cell.tcp_pos, self.cell.tcp_quat)


class FloatingDriver(Driver):
    """A 6-DoF gripper driven through a mocap body welded to its palm."""

    def __init__(self, cell):
        super().__init__(cell)
        m = cell.model
        mocap_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, cell.names.mocap)
        self.mocap = int(m.body_mocapid[mocap_body])

    def reset(self, pos: np.ndarray, quat: np.ndarray) -> None:
        self.place_gripper(pos, quat)
        self.command(pos, quat)

    def command(self, pos: np.ndarray, quat: np.ndarray) -> None:
        self._cmd_pos[:], self._cmd_quat[:] = pos, quat
        palm_pos, palm_quat = self._palm_pose(pos, quat)
        self.cell.data.mocap_pos[self.mocap] = palm_pos
        self.cell.data.mocap_quat[self.mocap] = palm_quat
