"""Furniture as data: a validated :class:`FurnitureSpec`, hole patterns and a registry of named specs.

Every dimension of a furniture piece that the one-leg assembly depends on lives here; the MJCF
is generated from it (:mod:`torchrl_test.envs.scene`), so a user-registered spec gets a working
task with no simulation code. :mod:`torchrl_test.envs.family` samples whole families of specs.

Examples:
    >>> from torchrl_test.envs.furniture import get_furniture, register_furniture, furniture_names
    >>> spec = get_furniture("square_table")
    >>> round(spec.thread_turns, 2)
    1.0
    >>> my = spec.replace(name="tall_table", leg_length=0.08, leg_profile="round")
    >>> register_furniture(my)
    >>> "tall_table" in furniture_names()
    True
    >>> spec.replace(thread_pitch=0.0)
    Traceback (most recent call last):
    ...
    ValueError: FurnitureSpec 'square_table': thread_pitch must be a finite number > 0, got 0.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = [
    "Hole",
    "FurnitureSpec",
    "LEG_PROFILES",
    "MAX_THREAD_TURNS",
    "corner_holes",
    "ring_holes",
    "grid_holes",
    "register_furniture",
    "get_furniture",
    "furniture_names",
    "on_register",
    "GRIPPER_MAX_OPENING",
]

#: Widest object the two-finger gripper can close on (distance between the pads when open), m.
GRIPPER_MAX_OPENING = 0.07
#: Cross-sections a leg's bar can have: a square of side ``leg_width`` or a circle of that diameter.
LEG_PROFILES = ("square", "round")
#: Most turns a thread may take from engagement to full travel.
MAX_THREAD_TURNS = 6.0
#: Shortest leg bar, m: the pads (grasping 18 mm below the bar's end) and the camera's side tags
#: (a quarter of the way up) both need room on it.
MIN_LEG_LENGTH = 0.04


def _is_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


@dataclass(frozen=True)
class Hole:
    """A threaded hole in the top: centre on the top's upper face, and the tilt of its axis.

    ``tilt`` (degrees) rotates the hole axis away from the top's normal, towards the direction
    ``tilt_direction`` (degrees, in the top's plane, 0 = +x).
    """

    x: float
    y: float
    tilt: float = 0.0
    tilt_direction: float = 0.0


@dataclass(frozen=True)
class FurnitureSpec:
    """Geometry, mass and thread of a furniture piece for one-leg assembly (SI units, degrees).

    The top (table top or stool seat) is a plate of ``top_size`` clamped to the work surface with
    its holes facing up (clamped, so it has no mass in the simulation); ``holes`` may follow any
    pattern (:func:`corner_holes`, :func:`ring_holes`, :func:`grid_holes` or a hand-made tuple) as
    long as their openings stay on the top and apart. The leg is a bar of ``leg_length`` whose
    cross-section is ``leg_profile``: a square of side ``leg_width`` or a circle of diameter
    ``leg_width`` (its collision shape, hence the pads' contact and their tactile image, follow
    it), with a threaded stub of ``thread_radius`` and ``thread_length`` at one end.
    ``leg_slant`` tilts the bar relative to the stub axis (the stool's splayed legs). The thread
    engages at ``entry_depth`` below the top's face, wherever the aligned stub is turned (its
    lead-in catches at any angle), and drives ``thread_travel`` further at ``thread_pitch`` per
    turn: any number of turns up to :data:`MAX_THREAD_TURNS`. ``friction`` is the leg bar's and the
    top's sliding friction coefficient.
    """

    name: str
    top_size: tuple[float, float, float]
    holes: tuple[Hole, ...]
    leg_width: float
    leg_length: float
    leg_mass: float
    thread_radius: float
    thread_length: float
    thread_pitch: float
    thread_travel: float
    target_hole: int = 0
    leg_profile: str = "square"
    leg_slant: float = 0.0
    entry_depth: float = 0.008
    hole_clearance: float = 0.0015
    friction: float = 1.0
    top_rgba: tuple[float, float, float, float] = (0.72, 0.55, 0.36, 1.0)
    leg_rgba: tuple[float, float, float, float] = (0.62, 0.45, 0.28, 1.0)
    description: str = field(default="", compare=False)

    def __post_init__(self):
        self.validate()

    # -- derived quantities -------------------------------------------------------------
    @property
    def thread_turns(self) -> float:
        """Turns of the thread from engagement to full travel."""
        return self.thread_travel / self.thread_pitch

    @property
    def hole(self) -> Hole:
        """The hole the one-leg task assembles into."""
        return self.holes[self.target_hole]

    @property
    def socket_half_width(self) -> float:
        """Half width of the square socket cavity around the stub."""
        return self.thread_radius + self.hole_clearance

    def replace(self, **changes) -> FurnitureSpec:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    # -- validation ---------------------------------------------------------------------
    def _fail(self, name: str, message: str):
        raise ValueError(f"FurnitureSpec {self.name!r}: {name} {message}")

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field (NaN, infinities, wrong types and
        out-of-range values included)."""
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"FurnitureSpec: name must be a non-empty string, got {self.name!r}")
        positive = (
            "leg_width", "leg_length", "leg_mass", "thread_radius", "thread_length",
            "thread_pitch", "thread_travel", "entry_depth", "hole_clearance", "friction",
        )
        for name in positive:
            value = getattr(self, name)
            if not (_is_number(value) and value > 0):
                self._fail(name, f"must be a finite number > 0, got {value!r}")
        if (not isinstance(self.top_size, (tuple, list)) or len(self.top_size) != 3
                or any(not (_is_number(s) and s > 0) for s in self.top_size)):
            self._fail("top_size", f"must be three finite positive lengths (x, y, thickness), got {self.top_size!r}")
        if self.leg_profile not in LEG_PROFILES:
            self._fail("leg_profile", f"must be one of {list(LEG_PROFILES)}, got {self.leg_profile!r}")
        if not isinstance(self.holes, (tuple, list)) or not self.holes:
            self._fail("holes", f"must be a non-empty tuple of Hole, got {self.holes!r}")
        for i, hole in enumerate(self.holes):
            if not isinstance(hole, Hole):
                self._fail(f"holes[{i}]", f"must be a Hole, got {type(hole).__name__}")
        if (isinstance(self.target_hole, bool) or not isinstance(self.target_hole, int)
                or not 0 <= self.target_hole < len(self.holes)):
            self._fail("target_hole", f"must index holes (0..{len(self.holes) - 1}), got {self.target_hole!r}")
        if self.leg_width >= GRIPPER_MAX_OPENING:
            self._fail(
                "leg_width",
                f"{self.leg_width:.4f} m is wider than the gripper opening ({GRIPPER_MAX_OPENING} m)",
            )
        if self.leg_length < MIN_LEG_LENGTH:
            self._fail("leg_length", f"must be at least {MIN_LEG_LENGTH} m (room for the pads and tags), got {self.leg_length}")
        if 2 * self.thread_radius >= self.leg_width:
            self._fail("thread_radius", f"stub diameter {2 * self.thread_radius:.4f} m must be narrower than leg_width")
        if self.entry_depth + self.thread_travel > self.thread_length:
            self._fail(
                "thread_travel",
                f"entry_depth + thread_travel ({self.entry_depth + self.thread_travel:.4f} m) exceeds "
                f"thread_length ({self.thread_length:.4f} m)",
            )
        if self.thread_turns > MAX_THREAD_TURNS:
            self._fail("thread_travel", f"makes {self.thread_turns:.2f} turns of thread_pitch "
                                        f"{self.thread_pitch} m; at most {MAX_THREAD_TURNS} are supported")
        if self.entry_depth + self.thread_travel + 0.002 > self.top_size[2]:
            self._fail("top_size", f"thickness {self.top_size[2]} m is too thin for entry_depth + thread_travel")
        if not (_is_number(self.leg_slant) and 0 <= self.leg_slant < 30):
            self._fail("leg_slant", f"must lie in [0, 30) degrees, got {self.leg_slant!r}")
        half_x, half_y = self.top_size[0] / 2, self.top_size[1] / 2
        for i, hole in enumerate(self.holes):
            for coord in ("x", "y", "tilt", "tilt_direction"):
                value = getattr(hole, coord)
                if not _is_number(value):
                    self._fail(f"holes[{i}].{coord}", f"must be a finite number, got {value!r}")
            if not 0 <= hole.tilt < 25:
                self._fail(f"holes[{i}].tilt", f"must lie in [0, 25) degrees, got {hole.tilt}")
            margin = self.opening_half_width(hole)
            if abs(hole.x) + margin > half_x or abs(hole.y) + margin > half_y:
                self._fail(
                    f"holes[{i}]",
                    f"at ({hole.x}, {hole.y}) with opening half-width {margin:.4f} m lies outside the "
                    f"top ({self.top_size[0]} x {self.top_size[1]} m)",
                )
        for i, a in enumerate(self.holes):
            for j in range(i):
                b = self.holes[j]
                reach = self.opening_half_width(a) + self.opening_half_width(b)
                if abs(a.x - b.x) < reach and abs(a.y - b.y) < reach:
                    self._fail(f"holes[{i}]", f"at ({a.x}, {a.y}) overlaps holes[{j}] at ({b.x}, {b.y}): "
                                              f"their openings need {reach:.4f} m between centres in x or y")
        for name in ("top_rgba", "leg_rgba"):
            rgba = getattr(self, name)
            if (not isinstance(rgba, (tuple, list)) or len(rgba) != 4
                    or any(not (_is_number(c) and 0 <= c <= 1) for c in rgba)):
                self._fail(name, f"must be 4 numbers in [0, 1], got {rgba!r}")
        if not isinstance(self.description, str):
            self._fail("description", f"must be a string, got {type(self.description).__name__}")

    def opening_half_width(self, hole: Hole) -> float:
        """Half width of the opening cut through the top for ``hole`` (socket walls plus tilt sweep)."""
        wall = 0.004
        depth = self.entry_depth + self.thread_travel + 0.002
        return self.socket_half_width + wall + depth * math.tan(math.radians(hole.tilt))


def corner_holes(offset: float, *, tilt: float = 0.0) -> tuple[Hole, ...]:
    """Four holes at ``(+-offset, +-offset)``, counter-clockwise from ``(+, +)``, each axis
    tilted ``tilt`` degrees outwards (the square table's pattern, untilted)."""
    return tuple(Hole(sx * offset, sy * offset, tilt=tilt, tilt_direction=math.degrees(math.atan2(sy, sx)) % 360)
                 for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)))


def ring_holes(count: int, radius: float, *, tilt: float = 0.0, phase: float = 0.0) -> tuple[Hole, ...]:
    """``count`` holes evenly on a circle of ``radius``, the first at ``phase`` degrees, each
    axis tilted ``tilt`` degrees outwards (the stool's pattern: 3 on 32 mm, tilted 8 degrees)."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"ring_holes: count must be an integer >= 1, got {count!r}")
    angles = [phase + 360.0 * k / count for k in range(count)]
    return tuple(Hole(radius * math.cos(math.radians(a)), radius * math.sin(math.radians(a)), tilt=tilt,
                      tilt_direction=a % 360) for a in angles)


def grid_holes(rows: int, cols: int, pitch_x: float, pitch_y: float, *, tilt: float = 0.0,
               tilt_direction: float = 0.0) -> tuple[Hole, ...]:
    """A ``rows`` x ``cols`` grid of holes centred on the top, ``pitch_x`` / ``pitch_y`` apart
    (a bench's or a shelf's pattern), every axis tilted ``tilt`` degrees towards ``tilt_direction``."""
    for name, value in (("rows", rows), ("cols", cols)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"grid_holes: {name} must be an integer >= 1, got {value!r}")
    return tuple(Hole((c - (cols - 1) / 2) * pitch_x, (r - (rows - 1) / 2) * pitch_y, tilt=tilt,
                      tilt_direction=tilt_direction) for r in range(rows) for c in range(cols))


_REGISTRY: dict[str, FurnitureSpec] = {}
_LISTENERS: list[Callable[[FurnitureSpec], None]] = []


def register_furniture(spec: FurnitureSpec, *, overwrite: bool = False) -> None:
    """Make ``spec`` available by name to :func:`get_furniture` and every env constructor."""
    if not isinstance(spec, FurnitureSpec):
        raise TypeError(f"register_furniture expects a FurnitureSpec, got {type(spec).__name__}")
    if spec.name in _REGISTRY and not overwrite and _REGISTRY[spec.name] != spec:
        raise ValueError(f"furniture {spec.name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[spec.name] = spec
    for listener in _LISTENERS:
        listener(spec)


def on_register(listener: Callable[[FurnitureSpec], None]) -> None:
    """Call ``listener(spec)`` for every registered spec, now and at each later registration
    (how the Gymnasium ids follow the registry)."""
    _LISTENERS.append(listener)
    for spec in list(_REGISTRY.values()):
        listener(spec)


def get_furniture(name: str | FurnitureSpec) -> FurnitureSpec:
    """The registered spec called ``name`` (a spec passes through)."""
    if isinstance(name, FurnitureSpec):
        return name
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown furniture {name!r}; known furniture: {furniture_names()}") from None


def furniture_names() -> list[str]:
    """Names of every registered furniture spec."""
    return sorted(_REGISTRY)


_SQUARE_HOLE = 0.05625
register_furniture(
    FurnitureSpec(
        name="square_table",
        description="FurnitureBench square table, one-leg assembly (in distribution).",
        top_size=(0.1625, 0.1625, 0.031),
        holes=corner_holes(_SQUARE_HOLE),
        leg_width=0.03,
        leg_length=0.061,
        leg_mass=0.05,
        thread_radius=0.012,
        thread_length=0.026,
        thread_pitch=0.008,
        thread_travel=0.008,
    )
)

_STOOL_RADIUS = 0.032
register_furniture(
    FurnitureSpec(
        name="stool",
        description="Three-legged stool: splayed legs, tilted hole axes, finer thread (generalization).",
        top_size=(0.11, 0.11, 0.03),
        holes=ring_holes(3, _STOOL_RADIUS, tilt=8.0),
        leg_width=0.026,
        leg_length=0.07,
        leg_mass=0.045,
        leg_slant=6.0,
        thread_radius=0.01,
        thread_length=0.026,
        thread_pitch=0.006,
        thread_travel=0.0066,
        leg_rgba=(0.35, 0.38, 0.42, 1.0),
        top_rgba=(0.30, 0.33, 0.37, 1.0),
    )
)
