"""Small rigid-body helpers on numpy arrays (quaternions are ``wxyz``, as in MuJoCo)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

__all__ = ["align_axis", "shortest_rotation", "quat_mul", "quat_conj", "quat_rotate", "axis_angle_quat", "rotvec_of", "quat_to_mat", "yaw_of_tool",
           "angle_between", "normalize", "vector_norm", "cross"]


def normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.asarray(q, float))
    return out


def vector_norm(v: np.ndarray) -> float:
    """``np.linalg.norm(v)`` of a 1-D vector, computed as it does (``sqrt(v @ v)``, the same bits) without its overhead."""
    return math.sqrt(float(v @ v))


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, computed as it does (each component ``x * y - z * w``, the
    same bits) without its overhead."""
    a0, a1, a2 = np.asarray(a, dtype=float).tolist()
    b0, b1, b2 = np.asarray(b, dtype=float).tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def axis_angle_quat(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector ``rotvec`` (axis times angle, radians)."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = vector_norm(rotvec)
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    x, y, z = (rotvec / angle).tolist()
    s = math.sin(angle / 2)
    return np.array([math.cos(angle / 2), s * x, s * y, s * z])


def rotvec_of(q: np.ndarray) -> np.ndarray:
    """Rotation vector of quaternion ``q`` (shortest rotation)."""
    q = np.asarray(q, float)
    if q[0] < 0:
        q = -q
    s = vector_norm(q[1:])
    if s < 1e-12:
        return np.zeros(3)
    return 2.0 * math.atan2(s, q[0]) * q[1:] / s


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, float))
    return out.reshape(3, 3)


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    c = float(np.dot(u, v) / (vector_norm(u) * vector_norm(v)))
    return math.acos(max(-1.0, min(1.0, c)))


def yaw_of_tool(q: np.ndarray) -> float:
    """Wrist twist of a downward-pointing tool: the heading of its closing (y) axis in the world plane."""
    y_axis = quat_to_mat(q)[:, 1]
    return math.atan2(y_axis[1], y_axis[0])


def shortest_rotation(axis: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    """Rotation vector of the shortest rotation that carries unit vector ``axis`` onto ``target``
    (None when they are parallel or opposite: no single shortest one)."""
    turn = cross(axis, target)
    norm = vector_norm(turn)
    if norm < 1e-9:
        return None
    return turn / norm * angle_between(axis, target)


def align_axis(quat: np.ndarray, axis: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``quat`` turned by the shortest rotation that carries unit vector ``axis`` onto ``target``."""
    rotvec = shortest_rotation(axis, target)
    if rotvec is None:
        return np.asarray(quat, float).copy()
    return quat_mul(axis_angle_quat(rotvec), quat)
