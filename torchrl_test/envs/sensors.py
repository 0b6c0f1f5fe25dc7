"""Tactile pads and the camera pose estimate of the cell.

:class:`TactilePads` turns MuJoCo's native tactile sensor (per-taxel penetration depth and
unsigned tangential slip speeds) and the pad contact forces (signed shear, from
``mj_contactForce`` in the pad frame) into a GelSight-like image per pad:
``[pad, channel, row, col]`` with channels depth (mm), marker displacement along the pad's x and
y (mm) and slip speed (mm/s).

:class:`PoseCamera` estimates the 6D pose of the leg and the top from a fixed camera, as an
AprilTag tracker would: a part is visible only when one of its tags faces the camera and the
line of sight to it is clear (a ray cast through the scene), frames come at a fixed rate with a
latency, and positions carry Gaussian noise of a configurable standard deviation. With a
``reference_site`` (the tool), each frame also records the robot's own pose of that site at the
capture (exact, from the kinematics, as a time-stamped robot state is), and
:class:`HeldPartTracker` carries a held part's estimate with the tool between frames and while
its tags are hidden.
"""

from __future__ import annotations

import collections
import math

import mujoco
import numpy as np

from torchrl_test.envs.geometry import (
    axis_angle_quat,
    quat_conj,
    quat_mul,
    quat_rotate,
    vector_norm,
)

__all__ = ["TactilePads", "PoseCamera", "HeldPartTracker", "TACTILE_CHANNELS"]

TACTILE_CHANNELS = ("depth", "shear_x", "shear_y", "slip")
#: Marker displacement per newton of shear on a taxel neighbourhood (gel compliance), mm/N.
SHEAR_COMPLIANCE_MM_PER_N = 0.4
_SPLAT_SIGMA = 0.004


class TactilePads:
    """Reads both pads' taxel grids from a compiled model and its data."""

    def __init__(self, model: mujoco.MjModel, sensor_names, pad_geom_names, surface_geom_names):
        self.model = model
        self._sensor_adr = []
        self.pad_geoms = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in pad_geom_names]
        self.pad_bodies = [int(model.geom_bodyid[g]) for g in self.pad_geoms]
        self._is_pad = np.zeros(model.ngeom, dtype=bool)
        self._is_pad[self.pad_geoms] = True
        for name in sensor_names:
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
            if sid < 0:
                raise ValueError(f"tactile sensor {name!r} not found in the model")
            self._sensor_adr.append((int(model.sensor_adr[sid]), int(model.sensor_dim[sid]) // 3))
        # Taxel vertices of the plate mesh, ordered into a (rows, cols) grid: rows along the
        # pad's y (finger length), cols along x.
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, surface_geom_names[0])
        mesh = int(model.geom_dataid[geom])
        start, count = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        # The compiler re-frames meshes; the geom's pose maps the vertices back into the pad frame.
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[geom])
        verts = model.mesh_vert[start : start + count] @ rot.reshape(3, 3).T + model.geom_pos[geom]
        xs, ys = np.unique(np.round(verts[:, 0], 6)), np.unique(np.round(verts[:, 1], 6))
        self.shape = (len(ys), len(xs))
        if len(xs) * len(ys) != count:
            raise ValueError(f"tactile mesh of {count} vertices is not a regular grid")
        order = np.lexsort((np.round(verts[:, 0], 6), -np.round(verts[:, 1], 6)))
        # Taxel positions in the pad frame, for splatting contact shear.
        self._taxel_xy = verts[order][:, :2].reshape(*self.shape, 2)
        self._force = np.zeros(6)
        # Indices into sensordata of each pad's depth and two slip blocks, in grid order.
        self._depth_index = np.stack([adr + order for adr, _ in self._sensor_adr])
        self._slip_index = np.stack([np.stack([adr + n + order, adr + 2 * n + order]) for adr, n in self._sensor_adr], 1)

    def read(self, data: mujoco.MjData, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``[2, 4, rows, cols]`` tactile image and the normal force on each pad (N)."""
        if out is None:
            out = np.zeros((2, 4, *self.shape), dtype=np.float32)
        else:
            out[:, 1:3] = 0.0
        sensordata = data.sensordata
        grid = (2, *self.shape)
        out[:, 0] = sensordata[self._depth_index].reshape(grid) * 1e3
        out[:, 3] = np.hypot(sensordata[self._slip_index[0]], sensordata[self._slip_index[1]]).reshape(grid) * 1e3
        normal = np.zeros(2)
        if data.ncon:
            self._splat_shear(data, out, normal)
        return out, normal

    def _splat_shear(self, data, out, normal):
        contacts = data.contact
        geom = contacts.geom  # [ncon, 2]
        on_pad = self._is_pad[geom]
        index = np.flatnonzero(on_pad[:, 0] | on_pad[:, 1])
        if not index.size:
            return
        forces = np.empty((index.size, 3))
        for k, i in enumerate(index.tolist()):
            mujoco.mj_contactForce(self.model, data, i, self._force)
            forces[k] = self._force[:3]
        # Contact-frame force on geom2 -> world; flipped where the pad is geom2, so it is the
        # force the pad feels from the part.
        world = np.einsum("kji,kj->ki", contacts.frame[index].reshape(-1, 3, 3), forces)
        geom, pad_is_geom2 = geom[index], on_pad[index, 1]
        world[pad_is_geom2] *= -1.0
        pad = np.where(pad_is_geom2, geom[:, 1], geom[:, 0]) == self.pad_geoms[1]
        bodies = np.where(pad, self.pad_bodies[1], self.pad_bodies[0])
        rot = data.xmat[bodies].reshape(-1, 3, 3)
        local = np.einsum("kji,kj->ki", rot, world)
        rel = np.einsum("kji,kj->ki", rot, contacts.pos[index] - data.xpos[bodies])
        d2 = ((self._taxel_xy[None] - rel[:, None, None, :2]) ** 2).sum(-1)
        weights = np.exp(-d2 / (2 * _SPLAT_SIGMA**2))
        weights *= weights[0].size / (4 * (weights.sum((1, 2), keepdims=True) + 1e-9))
        # Each pad's shear in one product: the other pad's contacts enter as exact zeros.
        on = np.stack([~pad, pad])  # [pad, contact]
        per_pad = on[:, :, None] * local[None, :, :2]  # [pad, contact, xy]
        shear = per_pad.transpose(0, 2, 1) @ weights.reshape(index.size, -1)  # [pad, xy, taxels]
        out[:, 1:3] += SHEAR_COMPLIANCE_MM_PER_N * shear.reshape(2, 2, *self.shape)
        for p, sel in enumerate(on):
            normal[p] = np.abs(local[sel, 2]).sum()


class PoseCamera:
    """Multi-rate, latent, noisy, occludable 6D pose estimates of named bodies from a fixed camera.

    Args:
        model: the compiled model.
        camera_pos: camera position in the world (ray origin).
        targets: ``{name: (body_name, tag_sites)}`` of the parts to track; ``tag_sites`` is a site
            name or a sequence of them (a part seen through any one of its tags). A tag's normal
            is its site's z axis.
        rate_hz: frame rate.
        latency_s: delay between a frame's capture and its availability.
        noise_std: standard deviation of the position noise, metres (per axis).
        rotation_noise_std: standard deviation of the rotation noise, radians.
        reference_site: name of a site (the tool's) whose pose each frame records, in
            :attr:`reference`; needed by :class:`HeldPartTracker`.
        max_view_angle: degrees between a tag's normal and its line of sight to the camera
            beyond which the tag is too oblique to detect.
    """

    def __init__(self, model, camera_pos, targets, *, rate_hz=15.0, latency_s=0.05, noise_std=0.0,
                 rotation_noise_std=0.0, reference_site: str | None = None, max_view_angle: float = 75.0):
        if not (isinstance(noise_std, (int, float)) and math.isfinite(noise_std) and 0 <= noise_std <= 0.05):
            raise ValueError(f"vision noise_std must be a number in [0, 0.05] m, got {noise_std!r}")
        if rate_hz <= 0 or latency_s < 0:
            raise ValueError(f"vision rate_hz must be > 0 and latency_s >= 0, got {rate_hz}, {latency_s}")
        self.model = model
        self.camera_pos = np.asarray(camera_pos, float)
        self.period = 1.0 / rate_hz
        self.latency = latency_s
        self.noise_std = float(noise_std)
        self.rotation_noise_std = float(rotation_noise_std)
        self.names = list(targets)
        self._bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b, _ in targets.values()]
        self.tag_sites = []
        for name, (_, tags) in targets.items():
            ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, t) for t in ([tags] if isinstance(tags, str) else tags)]
            if not ids or min(ids) < 0:
                raise ValueError(f"PoseCamera target {name!r}: tag sites {tags!r} are not all sites of the model")
            self.tag_sites.append(ids)
        self._min_facing = math.cos(math.radians(max_view_angle))
        self._geomid = np.zeros(1, dtype=np.int32)
        self._group = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)
        self.reference_site_id = None
        if reference_site is not None:
            self.reference_site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, reference_site)
            if self.reference_site_id < 0:
                raise ValueError(f"PoseCamera reference_site {reference_site!r} is not a site of the model")
        self.reset(None, np.random.default_rng(0))

    def reset(self, data, rng: np.random.Generator):
        self.rng = rng
        self._frames = collections.deque()
        self._next_capture = 0.0
        n = len(self.names)
        self.estimate = np.zeros((n, 7))
        self.estimate[:, 3] = 1.0
        #: Pose of the reference site at the capture of each target's estimate.
        self.reference = self.estimate.copy()
        self.visible = np.zeros(n, dtype=bool)
        self.frame_time = -math.inf
        self.frames_published = 0
        if data is not None:
            self.update(data, data.time)

    def is_visible(self, data, k: int) -> bool:
        """Whether target ``k`` shows the camera one of its tags."""
        return any(self.tag_visible(data, site) for site in self.tag_sites[k])

    def tag_visible(self, data, site: int) -> bool:
        """Whether the tag at site id ``site`` faces the camera with a clear line of sight."""
        vec = data.site_xpos[site] - self.camera_pos
        dist = vector_norm(vec)
        normal = data.site_xmat[site].reshape(3, 3)[:, 2]
        if -float(normal @ vec) < self._min_facing * dist:
            return False
        body = int(self.model.site_bodyid[site])
        hit = mujoco.mj_ray(self.model, data, self.camera_pos, vec / dist, self._group, 1, body, self._geomid)
        return hit < 0 or hit > dist - 1e-3

    def _capture(self, data):
        poses = np.zeros((len(self.names), 7))
        visible = np.zeros(len(self.names), dtype=bool)
        for k, body in enumerate(self._bodies):
            visible[k] = self.is_visible(data, k)
            pos = data.xpos[body] + self.rng.normal(0.0, self.noise_std, 3) if self.noise_std else data.xpos[body].copy()
            quat = data.xquat[body].copy()
            if self.rotation_noise_std:
                quat = quat_mul(axis_angle_quat(self.rng.normal(0.0, self.rotation_noise_std, 3)), quat)
            poses[k, :3], poses[k, 3:] = pos, quat
        reference = np.zeros(7)
        reference[3] = 1.0
        if self.reference_site_id is not None:
            reference[:3] = data.site_xpos[self.reference_site_id]
            mujoco.mju_mat2Quat(reference[3:], data.site_xmat[self.reference_site_id])
        return poses, visible, reference

    def update(self, data, now: float) -> bool:
        """Capture due frames and publish those whose latency has elapsed; True if a frame was published."""
        while now + 1e-9 >= self._next_capture:
            self._frames.append((self._next_capture, *self._capture(data)))
            self._next_capture += self.period
        published = False
        while self._frames and self._frames[0][0] + self.latency <= now + 1e-9:
            t, poses, visible, reference = self._frames.popleft()
            self.estimate[visible] = poses[visible]
            self.reference[visible] = reference
            self.visible = visible
            self.frame_time = t
            self.frames_published += 1
            published = True
        return published


def _compose(a_pos, a_quat, b_pos, b_quat):
    return a_pos + quat_rotate(a_quat, b_pos), quat_mul(a_quat, b_quat)


def _relative(a_pos, a_quat, b_pos, b_quat):
    """``b`` in the frame of ``a``."""
    inv = quat_conj(a_quat)
    return quat_rotate(inv, b_pos - a_pos), quat_mul(inv, b_quat)


def _blend(a, b, gain):
    """The pose a fraction ``gain`` of the way from ``a`` to ``b`` (lerp and normalised quaternion lerp)."""
    b_quat = b[1] if float(a[1] @ b[1]) >= 0.0 else -b[1]
    quat = (1.0 - gain) * a[1] + gain * b_quat
    return (1.0 - gain) * a[0] + gain * b[0], quat / np.linalg.norm(quat)


class HeldPartTracker:
    """Pose of one camera-tracked part, carried with the tool while the pads hold it.

    A part at rest is where its last frame saw it. From the moment both pads press on it it moves
    with the tool: its pose relative to the tool is fixed at the grasp (from the last estimate,
    the part having rested until then) and corrected by every frame captured while held (with the
    tool's pose at that capture, :attr:`PoseCamera.reference`): the in-tool pose moves a fraction
    ``held_gain`` of the way to what the frame saw, so a part that turns or slips in the grip is
    followed within a few frames while frame noise is averaged. At release it rests where the
    tool held it at the last tactile frame that still felt it. Frames captured before the grasp
    but published after it (the latency) are read as the part at rest. Only what a robot has is
    used: camera frames, the pads' normal forces, its own kinematics. While no tag is in sight
    the grasp is taken as rigid.

    Args:
        camera: the :class:`PoseCamera` (with a ``reference_site``) that sees the part.
        index: the part's index among the camera's targets.
        hold_force: normal force (N) above which a pad counts as pressing.
        held_gain: weight in (0, 1] of each frame captured while held (1: the latest frame wins).

    Examples:
        >>> import numpy as np
        >>> from torchrl_test.envs.cell import AssemblyCell
        >>> cell = AssemblyCell("square_table")
        >>> cell.reset(np.random.default_rng(0))
        >>> pos, quat = cell.leg_tracker.pose(cell.tcp_pos, cell.tcp_quat)
        >>> bool(np.allclose(pos, cell.body_pose(cell.leg_body)[:3], atol=1e-3))
        True
    """

    def __init__(self, camera: PoseCamera, index: int = 0, *, hold_force: float = 1.0, held_gain: float = 0.5):
        if camera.reference_site_id is None:
            raise ValueError("HeldPartTracker needs a PoseCamera built with a reference_site")
        if not 0.0 < held_gain <= 1.0:
            raise ValueError(f"HeldPartTracker held_gain must be in (0, 1], got {held_gain!r}")
        self.camera, self.index, self.hold_force = camera, int(index), float(hold_force)
        self.held_gain = float(held_gain)
        self.reset()

    def reset(self) -> None:
        """Forget the grasp; the part rests at the camera's current estimate."""
        self.holding = False
        self.grasp_time = -math.inf
        self._frames_seen = self.camera.frames_published
        self._rest = (self.camera.estimate[self.index, :3].copy(), self.camera.estimate[self.index, 3:].copy())
        self._in_tool = self._tool = None

    def pose(self, tool_pos, tool_quat) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion) of the part in the world, the tool being at ``tool_pos, tool_quat``."""
        if not self.holding:
            return self._rest
        return _compose(np.asarray(tool_pos, float), np.asarray(tool_quat, float), *self._in_tool)

    def update(self, pad_force, tool_pos, tool_quat, now: float) -> None:
        """Take a tactile frame (the pads' normal forces), with the tool's pose and the time."""
        cam, k = self.camera, self.index
        tool = (np.asarray(tool_pos, float).copy(), np.asarray(tool_quat, float).copy())
        if cam.frames_published != self._frames_seen:
            self._frames_seen = cam.frames_published
            if cam.visible[k]:
                est = (cam.estimate[k, :3].copy(), cam.estimate[k, 3:].copy())
                if not self.holding:
                    self._rest = est
                elif cam.frame_time >= self.grasp_time:
                    seen = _relative(cam.reference[k, :3], cam.reference[k, 3:], *est)
                    self._in_tool = _blend(self._in_tool, seen, self.held_gain)
                else:  # seen at rest just before the grasp
                    self._rest = est
                    self._in_tool = _relative(*self._grasp_tool, *est)
        holding = bool(np.all(np.asarray(pad_force) > self.hold_force))
        if holding and not self.holding:
            self.grasp_time, self._grasp_tool = now, tool
            self._in_tool = _relative(*tool, *self._rest)
        elif self.holding and not holding:
            self._rest = _compose(*self._tool, *self._in_tool)
        self.holding, self._tool = holding, tool
