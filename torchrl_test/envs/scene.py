"""MJCF of the assembly cell, generated from a :class:`~torchrl_test.envs.furniture.FurnitureSpec`.

The cell holds a work surface, a fixed camera, the furniture top (clamped to the surface, holes
up), a leg standing in a rack, and an embodiment carrying the tactile gripper of
``assets/gripper.xml``. Parts are built with :mod:`dm_control.mjcf`, so names of attached models
are prefixed (``gripper/tcp``); :class:`SceneNames` records every name the cell looks up.

The thread of the target hole is a ``thread`` body under the hole's socket with a slide and a
hinge joint along the hole axis, coupled by an equality ``joint`` constraint
(slide = pitch / 2 pi * hinge), and an inactive weld between it and the leg that the cell
switches on when the leg is aligned in the hole. A ledge filling the socket below the entry depth
stops an unengaged stub; the cell disables it on engagement.

Examples:
    >>> from torchrl_test.envs.scene import build_scene
    >>> root, names = build_scene("square_table")
    >>> names.tcp
    'gripper/tcp'
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from dm_control import mjcf

from torchrl_test.envs.furniture import FurnitureSpec, Hole, get_furniture
from torchrl_test.envs.geometry import axis_angle_quat, quat_mul, quat_rotate
from torchrl_test.envs.jaco import attach_jaco

__all__ = ["build_scene", "SceneNames", "hole_frame", "leg_geometry", "CAMERA_POS", "CAMERA_TARGET"]

ASSETS = Path(__file__).parent / "assets"
CAMERA_POS = np.array([0.42, 0.0, 0.42])
CAMERA_TARGET = np.array([0.0, 0.0, 0.03])
WALL = 0.004


@dataclass(frozen=True)
class SceneNames:
    """Names, in the compiled model, of everything the cell reads or drives."""

    gripper: str = "gripper/"
    leg: str = "leg"
    top: str = "top"
    rack: str = "rack"
    socket: str = "socket"
    thread: str = "thread"
    thread_slide: str = "thread_slide"
    thread_hinge: str = "thread_hinge"
    thread_weld: str = "thread_weld"
    ledge: str = "entry_ledge"
    mocap: str = "ee_target"
    camera: str = "front"
    leg_tag: str = "leg_tag"
    top_tag: str = "top_tag"

    @property
    def leg_tags(self) -> tuple[str, ...]:
        """The leg's tags: the one on its far end, then one on each side face below the grasp."""
        return (self.leg_tag, *(f"{self.leg_tag}_side{k}" for k in range(4)))

    @property
    def tcp(self) -> str:
        return self.gripper + "tcp"

    @property
    def palm(self) -> str:
        return self.gripper + "palm"

    @property
    def pads(self) -> tuple[str, str]:
        return self.gripper + "pad_left", self.gripper + "pad_right"

    @property
    def finger_joints(self) -> tuple[str, str]:
        return self.gripper + "finger_left", self.gripper + "finger_right"

    finger_actuators = finger_joints

    @property
    def tactile_sensors(self) -> tuple[str, str]:
        return self.gripper + "tactile_left", self.gripper + "tactile_right"

    tactile_geoms = tactile_sensors


def hole_frame(hole: Hole, top_thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and quaternion of a hole's frame in the top's frame (origin on the upper face,
    +z out of the hole along its axis)."""
    pos = np.array([hole.x, hole.y, top_thickness])
    direction = math.radians(hole.tilt_direction)
    # Tilting the axis towards `direction` is a rotation about the in-plane perpendicular.
    axis = np.array([-math.sin(direction), math.cos(direction), 0.0])
    return pos, axis_angle_quat(axis * math.radians(hole.tilt))


def leg_geometry(spec: FurnitureSpec) -> dict:
    """Frames of the leg in its body frame (origin at the stub tip, +z along the stub).

    Returns the bar's centre and quaternion, the grasp point (upper part of the bar), the tag
    on the bar's far end, the bar axis, and ``side_tags``: the (position, quaternion) of a tag on
    each of the bar's four side faces (on a round bar, its four quadrants' tangent planes), a quarter of the way up from the stub (below the pads, so
    the camera can still see a held leg), each site's z axis along the face's outward normal.
    """
    slant = axis_angle_quat([math.radians(spec.leg_slant), 0.0, 0.0])
    axis = np.array([0.0, -math.sin(math.radians(spec.leg_slant)), math.cos(math.radians(spec.leg_slant))])
    stub_top = np.array([0.0, 0.0, spec.thread_length])
    low = stub_top + axis * spec.leg_length / 4
    side_tags = []
    # Quarter turns carrying z onto the bar frame's +x, -x, +y, -y.
    for axis_of_turn, sign in (([0, 1, 0], 1), ([0, 1, 0], -1), ([1, 0, 0], -1), ([1, 0, 0], 1)):
        quat = quat_mul(slant, axis_angle_quat(np.asarray(axis_of_turn, float) * sign * math.pi / 2))
        side_tags.append((low + quat_rotate(quat, [0.0, 0.0, spec.leg_width / 2 + 0.0005]), quat))
    return {
        "bar_pos": stub_top + axis * spec.leg_length / 2,
        "bar_quat": slant,
        "bar_axis": axis,
        "grasp_pos": stub_top + axis * (spec.leg_length - 0.018),
        "tag_pos": stub_top + axis * spec.leg_length,
        "side_tags": side_tags,
    }


def _plate_boxes(half_x: float, half_y: float, openings: list[tuple[float, float, float]]):
    """Boxes tiling a ``2 half_x x 2 half_y`` rectangle minus square ``(cx, cy, half_w)`` openings."""
    xs = sorted({-half_x, half_x, *[c - w for c, _, w in openings], *[c + w for c, _, w in openings]})
    ys = sorted({-half_y, half_y, *[c - w for _, c, w in openings], *[c + w for _, c, w in openings]})
    boxes = []
    for j in range(len(ys) - 1):
        run_start = None
        for i in range(len(xs)):
            inside = i < len(xs) - 1 and not any(
                abs((xs[i] + xs[i + 1]) / 2 - cx) < w and abs((ys[j] + ys[j + 1]) / 2 - cy) < w
                for cx, cy, w in openings
            )
            if inside and run_start is None:
                run_start = i
            elif not inside and run_start is not None:
                x0, x1, y0, y1 = xs[run_start], xs[i], ys[j], ys[j + 1]
                boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2))
                run_start = None
    return boxes


def _add_plate(body, name: str, half_x: float, half_y: float, thickness: float, openings, rgba, friction):
    for i, (cx, cy, hx, hy) in enumerate(_plate_boxes(half_x, half_y, openings)):
        body.add(
            "geom", name=f"{name}_{i}", type="box", pos=[cx, cy, thickness / 2], size=[hx, hy, thickness / 2],
            rgba=rgba, friction=[friction, 0.005, 0.0001],
        )


def _add_socket_walls(body, name: str, inner: float, depth: float, rgba):
    """Four walls of a square cavity of half-width ``inner`` from z=0 down to z=-depth."""
    half = inner + WALL / 2
    for k, (x, y, sx, sy) in enumerate(
        ((half, 0, WALL / 2, inner + WALL), (-half, 0, WALL / 2, inner + WALL),
         (0, half, inner, WALL / 2), (0, -half, inner, WALL / 2))
    ):
        body.add("geom", name=f"{name}_wall{k}", type="box", pos=[x, y, -depth / 2], size=[sx, sy, depth / 2], rgba=rgba)


def _add_furniture_top(world, spec: FurnitureSpec, names: SceneNames):
    top = world.add("body", name=names.top, mocap="true")
    t = spec.top_size[2]
    openings = [(h.x, h.y, spec.opening_half_width(h)) for h in spec.holes]
    _add_plate(top, "top", spec.top_size[0] / 2, spec.top_size[1] / 2, t, openings, spec.top_rgba, spec.friction)
    top.add("site", name=names.top_tag, pos=[0, 0, t + 0.0005], size=[0.015, 0.015, 0.0005], type="box", rgba="0.1 0.1 0.1 1")
    depth = spec.entry_depth + spec.thread_travel + 0.002
    for i, hole in enumerate(spec.holes):
        pos, quat = hole_frame(hole, t)
        target = i == spec.target_hole
        socket = top.add("body", name=names.socket if target else f"socket_{i}", pos=pos, quat=quat)
        _add_socket_walls(socket, f"socket{i}", spec.socket_half_width, depth, [0.5, 0.5, 0.5, 1])
        if not target:
            continue
        # The ledge fills the socket from just below the entry depth to its floor, with a stiff
        # contact that takes priority over the leg's: with the default soft contact a pushed stub
        # sank millimetres into a 2 mm plate and, past half its thickness, was pushed out below.
        ledge_top, half = -spec.entry_depth - 0.0005, (depth - spec.entry_depth - 0.0005) / 2
        socket.add(
            "geom", name=names.ledge, type="box", pos=[0, 0, ledge_top - half],
            size=[spec.socket_half_width, spec.socket_half_width, half], rgba=[0.8, 0.2, 0.2, 1],
            priority=1, solref=[0.004, 1.0], solimp=[0.99, 0.999, 0.0005, 0.5, 2],
        )
        thread = socket.add("body", name=names.thread, gravcomp="1")
        thread.add("inertial", pos=[0, 0, 0], mass=0.01, diaginertia=[1e-6, 1e-6, 1e-6])
        thread.add(
            "joint", name=names.thread_slide, type="slide", axis=[0, 0, -1], range=[0, spec.thread_travel],
            armature=0.5, damping=2.0, limited="true",
        )
        thread.add(
            "joint", name=names.thread_hinge, type="hinge", axis=[0, 0, -1],
            range=[0, 2 * math.pi * spec.thread_turns], armature=5e-4, frictionloss=0.06, damping=0.002,
            limited="true",
        )
        thread.add("site", name="thread_site", size=[0.003], rgba=[0.2, 0.8, 0.2, 1], group=4)


def _add_leg(world, spec: FurnitureSpec, names: SceneNames):
    geo = leg_geometry(spec)
    leg = world.add("body", name=names.leg)
    leg.add("freejoint", name="leg_free")
    leg.add(
        "geom", name="leg_stub", type="cylinder", pos=[0, 0, spec.thread_length / 2],
        size=[spec.thread_radius, spec.thread_length / 2], rgba=[0.55, 0.55, 0.58, 1],
        mass=spec.leg_mass * 0.15, friction=[0.4, 0.005, 0.0001],
    )
    if spec.leg_profile == "round":
        shape = dict(type="cylinder", size=[spec.leg_width / 2, spec.leg_length / 2])
    else:
        shape = dict(type="box", size=[spec.leg_width / 2, spec.leg_width / 2, spec.leg_length / 2])
    leg.add(
        "geom", name="leg_bar", pos=geo["bar_pos"], quat=geo["bar_quat"], **shape, rgba=spec.leg_rgba,
        mass=spec.leg_mass * 0.85, friction=[spec.friction, 0.005, 0.0001],
    )
    leg.add("site", name="leg_tip", pos=[0, 0, 0], size=[0.003], group=4)
    leg.add("site", name="leg_grasp", pos=geo["grasp_pos"], quat=geo["bar_quat"], size=[0.003], group=4)
    leg.add("site", name=names.leg_tag, pos=geo["tag_pos"], quat=geo["bar_quat"], type="box",
            size=[0.01, 0.01, 0.0005], rgba=[0.1, 0.1, 0.1, 1])
    for name, (pos, quat) in zip(names.leg_tags[1:], geo["side_tags"], strict=True):
        leg.add("site", name=name, pos=pos, quat=quat, type="box", size=[0.01, 0.01, 0.0005], rgba=[0.1, 0.1, 0.1, 1])


def _add_rack(world, spec: FurnitureSpec, names: SceneNames):
    """A block with a cavity in which the leg stands on its stub tip."""
    rack = world.add("body", name=names.rack, mocap="true")
    height = spec.thread_length * 0.6
    inner = spec.thread_radius + 0.003
    half = 0.03
    _add_plate(rack, "rack", half, half, height, [(0.0, 0.0, inner + WALL)], [0.3, 0.3, 0.35, 1], 0.8)
    cavity = rack.add("body", name="rack_cavity", pos=[0, 0, height])
    _add_socket_walls(cavity, "rack", inner, height, [0.3, 0.3, 0.35, 1])
    rack.add("geom", name="rack_floor", type="box", pos=[0, 0, 0.001], size=[inner, inner, 0.001], rgba=[0.3, 0.3, 0.35, 1])


def _camera_xyaxes(pos, target) -> np.ndarray:
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up])


def build_scene(
    furniture: str | FurnitureSpec,
    *,
    embodiment: str = "floating",
    render_quality: str = "fast",
) -> tuple[mjcf.RootElement, SceneNames]:
    """The cell's MJCF model for ``furniture`` and ``embodiment`` (``"floating"`` or ``"jaco"``).

    ``render_quality="fast"`` turns shadows and multisampling off (75-100 fps offscreen on a
    CPU); ``"pretty"`` keeps MuJoCo's defaults, for figures.
    """
    spec = get_furniture(furniture)
    names = SceneNames()
    root = mjcf.RootElement(model=f"one_leg_{spec.name}_{embodiment}")
    root.compiler.angle = "radian"
    root.compiler.autolimits = "true"
    root.option.timestep = 0.002
    root.option.integrator = "implicitfast"
    root.option.cone = "elliptic"
    root.option.impratio = 10
    root.option.noslip_iterations = 2
    root.size.memory = "8M"
    if render_quality == "fast":
        root.visual.quality.shadowsize = 0
        root.visual.quality.offsamples = 0
    elif render_quality != "pretty":
        raise ValueError(f"render_quality must be 'fast' or 'pretty', got {render_quality!r}")
    root.visual.__getattr__("global").offwidth = 640
    root.visual.__getattr__("global").offheight = 480
    root.asset.add("texture", name="grid", type="2d", builtin="checker", rgb1=[0.82, 0.82, 0.8],
                   rgb2=[0.74, 0.74, 0.72], width=256, height=256)
    root.asset.add("material", name="grid", texture="grid", texrepeat=[8, 8], reflectance=0.05)
    world = root.worldbody
    world.add("light", pos=[0.3, -0.3, 1.0], dir=[-0.3, 0.3, -1], diffuse=[0.7, 0.7, 0.7], castshadow="true")
    world.add("light", pos=[-0.3, 0.3, 1.0], dir=[0.3, -0.3, -1], diffuse=[0.4, 0.4, 0.4], castshadow="false")
    world.add("geom", name="surface", type="plane", size=[0.6, 0.6, 0.01], material="grid", friction=[0.8, 0.005, 0.0001])
    world.add("camera", name=names.camera, pos=CAMERA_POS, xyaxes=_camera_xyaxes(CAMERA_POS, CAMERA_TARGET), fovy=50)

    _add_furniture_top(world, spec, names)
    _add_rack(world, spec, names)
    _add_leg(world, spec, names)
    root.equality.add(
        "joint", name="thread_helix", joint1=names.thread_slide, joint2=names.thread_hinge,
        polycoef=[0, spec.thread_pitch / (2 * math.pi), 0, 0, 0], solref=[0.002, 1], solimp=[0.99, 0.999, 0.0001, 0.5, 2],
    )
    root.equality.add("weld", name=names.thread_weld, body1=names.thread, body2=names.leg, active="false",
                      solref=[0.004, 1], solimp=[0.99, 0.999, 0.0001, 0.5, 2])

    gripper = mjcf.from_path(str(ASSETS / "gripper.xml"))
    if embodiment == "floating":
        world.add("body", name=names.mocap, mocap="true", pos=[0, 0, 0.25])
        frame = world.attach(gripper)
        frame.pos = [0, 0, 0.25]
        frame.add("freejoint", name="gripper_free")
        root.equality.add("weld", name="ee_weld", body1=names.mocap, body2=names.palm, solref=[0.01, 1],
                          solimp=[0.95, 0.99, 0.001, 0.5, 2])
    elif embodiment == "jaco":
        attach_jaco(root, gripper)
    else:
        raise ValueError(f"unknown embodiment {embodiment!r}; known embodiments: ['floating', 'jaco']")
    return root, names


def hole_pose_world(spec: FurnitureSpec, top_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World position and quaternion of the target hole for a top at ``top_pose`` (pos, quat)."""
    local_pos, local_quat = hole_frame(spec.hole, spec.top_size[2])
    top_pos, top_quat = np.asarray(top_pose[:3], float), np.asarray(top_pose[3:7], float)
    return top_pos + quat_rotate(top_quat, local_pos), quat_mul(top_quat, local_quat)


#: The four twists of a grasp about the tool axis.
_QUARTER_TURNS = tuple(axis_angle_quat([0, 0, k * math.pi / 2]) for k in range(4))


def grasp_candidates(spec: FurnitureSpec, leg_pose: np.ndarray, *, geometry: dict | None = None,
                     ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Grasp point of the leg at ``leg_pose`` and the four tool orientations that grasp it
    (tool axis down the bar, closing across a pair of faces; one every 90 degrees of twist);
    ``geometry`` is the spec's :func:`leg_geometry` when the caller keeps it."""
    geo = leg_geometry(spec) if geometry is None else geometry
    leg_pos, leg_quat = np.asarray(leg_pose[:3], float), np.asarray(leg_pose[3:7], float)
    grasp = leg_pos + quat_rotate(leg_quat, geo["grasp_pos"])
    base = quat_mul(quat_mul(leg_quat, geo["bar_quat"]), np.array([0.0, 1.0, 0.0, 0.0]))
    return grasp, [quat_mul(base, turn) for turn in _QUARTER_TURNS]

