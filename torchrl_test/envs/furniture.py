"""Furniture as data: a validated :class:`FurnitureSpec` and a registry of named specs.

Every dimension of a furniture piece that the one-leg assembly depends on lives here; the MJCF
is generated from it (:mod:`torchrl_test.envs.scene`), so a user-registered spec gets a working
task with no simulation code.

Examples:
    >>> from torchrl_test.envs.furniture import get_furniture, register_furniture, furniture_names
    >>> spec = get_furniture("square_table")
    >>> round(spec.thread_turns, 2)
    1.0
    >>> my = spec.replace(name="tall_table", leg_length=0.08)
    >>> register_furniture(my)
    >>> "tall_table" in furniture_names()
    True
    >>> spec.replace(thread_pitch=0.0)
    Traceback (most recent call last):
    ...
    ValueError: FurnitureSpec 'square_table': thread_pitch must be > 0, got 0.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = [
    "Hole",
    "FurnitureSpec",
    "register_furniture",
    "get_furniture",
    "furniture_names",
    "on_register",
    "GRIPPER_MAX_OPENING",
]

#: Widest object the two-finger gripper can close on (distance between the pads when open), m.
GRIPPER_MAX_OPENING = 0.07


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

    The top (table top or stool seat) is a plate of ``top_size`` lying on the work surface with
    its holes facing up; the leg is a square bar of ``leg_width`` x ``leg_width`` x
    ``leg_length`` with a threaded stub of ``thread_radius`` and ``thread_length`` at one end.
    ``leg_slant`` tilts the bar relative to the stub axis (the stool's splayed legs). The thread
    engages at ``entry_depth`` below the top's face and drives ``thread_travel`` further, at
    ``thread_pitch`` per turn, starting at ``thread_start_angle`` about the hole axis.
    """

    name: str
    top_size: tuple[float, float, float]
    top_mass: float
    holes: tuple[Hole, ...]
    leg_width: float
    leg_length: float
    leg_mass: float
    thread_radius: float
    thread_length: float
    thread_pitch: float
    thread_travel: float
    target_hole: int = 0
    leg_slant: float = 0.0
    thread_start_angle: float = 0.0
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
        """Raise ``ValueError`` naming the first invalid field."""
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"FurnitureSpec: name must be a non-empty string, got {self.name!r}")
        positive = (
            "top_mass", "leg_width", "leg_length", "leg_mass", "thread_radius", "thread_length",
            "thread_pitch", "thread_travel", "entry_depth", "hole_clearance", "friction",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                self._fail(name, f"must be > 0, got {value!r}")
        if len(self.top_size) != 3 or any(not (s > 0) for s in self.top_size):
            self._fail("top_size", f"must be three positive lengths (x, y, thickness), got {self.top_size!r}")
        if not self.holes:
            self._fail("holes", "must list at least one hole")
        if not 0 <= self.target_hole < len(self.holes):
            self._fail("target_hole", f"must index holes (0..{len(self.holes) - 1}), got {self.target_hole}")
        if self.leg_width >= GRIPPER_MAX_OPENING:
            self._fail(
                "leg_width",
                f"{self.leg_width:.4f} m is wider than the gripper opening ({GRIPPER_MAX_OPENING} m)",
            )
        if 2 * self.thread_radius >= self.leg_width:
            self._fail("thread_radius", f"stub diameter {2 * self.thread_radius:.4f} m must be narrower than leg_width")
        if self.entry_depth + self.thread_travel > self.thread_length:
            self._fail(
                "thread_travel",
                f"entry_depth + thread_travel ({self.entry_depth + self.thread_travel:.4f} m) exceeds "
                f"thread_length ({self.thread_length:.4f} m)",
            )
        if self.entry_depth + self.thread_travel + 0.002 > self.top_size[2]:
            self._fail("top_size", f"thickness {self.top_size[2]} m is too thin for entry_depth + thread_travel")
        if not 0 <= self.leg_slant < 30:
            self._fail("leg_slant", f"must lie in [0, 30) degrees, got {self.leg_slant}")
        half_x, half_y = self.top_size[0] / 2, self.top_size[1] / 2
        for i, hole in enumerate(self.holes):
            for coord in ("x", "y", "tilt", "tilt_direction"):
                value = getattr(hole, coord)
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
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
        for name in ("top_rgba", "leg_rgba"):
            if len(getattr(self, name)) != 4:
                self._fail(name, "must have 4 components")

    def opening_half_width(self, hole: Hole) -> float:
        """Half width of the opening cut through the top for ``hole`` (socket walls plus tilt sweep)."""
        wall = 0.004
        depth = self.entry_depth + self.thread_travel + 0.002
        return self.socket_half_width + wall + depth * math.tan(math.radians(hole.tilt))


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
        top_mass=0.3,
        holes=tuple(Hole(sx * _SQUARE_HOLE, sy * _SQUARE_HOLE) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))),
        leg_width=0.03,
        leg_length=0.061,
        leg_mass=0.05,
        thread_radius=0.012,
        thread_length=0.026,
        thread_pitch=0.008,
        thread_travel=0.008,
        thread_start_angle=0.0,
    )
)

_STOOL_RADIUS = 0.032
register_furniture(
    FurnitureSpec(
        name="stool",
        description="Three-legged stool: splayed legs, tilted hole axes, finer thread (generalization).",
        top_size=(0.11, 0.11, 0.03),
        top_mass=0.25,
        holes=tuple(
            Hole(
                _STOOL_RADIUS * math.cos(math.radians(a)),
                _STOOL_RADIUS * math.sin(math.radians(a)),
                tilt=8.0,
                tilt_direction=a,
            )
            for a in (0.0, 120.0, 240.0)
        ),
        leg_width=0.026,
        leg_length=0.07,
        leg_mass=0.045,
        leg_slant=6.0,
        thread_radius=0.01,
        thread_length=0.026,
        thread_pitch=0.006,
        thread_travel=0.0066,
        thread_start_angle=30.0,
        leg_rgba=(0.35, 0.38, 0.42, 1.0),
        top_rgba=(0.30, 0.33, 0.37, 1.0),
    )
)
