"""The named fields of the cell's vector observations: one layout that every stage reads.

``("observation", "proprio")`` and ``("observation", "vision")`` are flat float vectors (one
token each per step for the models); :data:`PROPRIO` and :data:`VISION` name their parts. The
task packs its observations with :meth:`ObservationLayout.pack`, the env's specs take their
sizes from it, the dataset stores the vectors as they are, and the frame change and the
normalization (:mod:`torchrl_test.transforms`) find the entries they turn, squash or ignore by
name (:meth:`ObservationLayout.slice`, :func:`field`), never by copied index constants.

Each field has a *kind*: ``"vector"`` (a 3-vector in the world's axes: positions, offsets,
velocities, rotation vectors), ``"quat"`` (an orientation in the world frame, unit quaternion,
w first) or ``"local"`` (frame-free: widths, forces, flags, or already in the hole's frame).
A change of frame turns the first two kinds and leaves the third.

Examples:
    >>> VISION.dim, VISION.slice("tip_offset")
    (28, slice(25, 28, None))
    >>> field("tcp_pos")
    ('proprio', slice(0, 3, None))
    >>> [f.name for f in PROPRIO.of_kind("quat")]
    ['tcp_quat']
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["ACTION_DIM", "FIELD_KINDS", "LAYOUTS", "PROPRIO", "PROPRIO_DIM", "VISION", "VISION_DIM",
           "ObservationField", "ObservationLayout", "field"]

#: What a field holds, for a change of frame: a world-frame 3-vector, a world-frame orientation,
#: or a frame-free quantity.
FIELD_KINDS = ("vector", "quat", "local")


@dataclass(frozen=True)
class ObservationField:
    """One named part of a vector observation: ``size`` floats of ``kind`` (:data:`FIELD_KINDS`)."""

    name: str
    size: int
    kind: str
    doc: str = ""

    def __post_init__(self) -> None:
        if self.kind not in FIELD_KINDS:
            raise ValueError(f"field {self.name!r}: kind must be one of {FIELD_KINDS}, got {self.kind!r}")
        if self.kind == "vector" and self.size != 3 or self.kind == "quat" and self.size != 4:
            raise ValueError(f"field {self.name!r}: a {self.kind} has {3 if self.kind == 'vector' else 4} entries, "
                             f"got size {self.size}")


class ObservationLayout:
    """The ordered fields of one vector modality.

    Args:
        modality: the entry's name under ``"observation"``.
        fields: its parts, in storage order.
    """

    def __init__(self, modality: str, fields: Sequence[ObservationField]) -> None:
        self.modality = modality
        self.fields = tuple(fields)
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"{modality}: field names repeat: {names}")
        self._slices: dict[str, slice] = {}
        start = 0
        for f in self.fields:
            self._slices[f.name] = slice(start, start + f.size)
            start += f.size
        self.dim = start
        self._names = frozenset(names)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def slice(self, name: str) -> slice:
        """The entries of field ``name``."""
        try:
            return self._slices[name]
        except KeyError:
            raise KeyError(f"{self.modality} has no field {name!r}; its fields: {list(self.names)}") from None

    def of_kind(self, kind: str) -> tuple[ObservationField, ...]:
        """The fields of ``kind`` (:data:`FIELD_KINDS`), in storage order."""
        return tuple(f for f in self.fields if f.kind == kind)

    def get(self, x, name: str):
        """Field ``name`` of observations ``x`` ``[..., dim]`` (a view)."""
        return x[..., self.slice(name)]

    def pack(self, parts: Mapping[str, np.ndarray], dtype=np.float32) -> np.ndarray:
        """The flat vector of named ``parts`` (every field, each of its size), in storage order."""
        if parts.keys() != self._names:
            missing, extra = self._names - parts.keys(), parts.keys() - self._names
            raise KeyError(f"{self.modality}: missing fields {sorted(missing)}, unknown fields {sorted(extra)}")
        out = np.empty(self.dim, dtype=dtype)
        for f in self.fields:
            value = parts[f.name]
            # Checked before the assignment, which would broadcast one number over a field.
            shape = value.shape if isinstance(value, np.ndarray) else np.shape(value)
            if shape != (f.size,) and not (f.size == 1 and shape == ()):
                raise ValueError(f"{self.modality}.{f.name} must have {f.size} entries, got shape {shape}")
            out[self._slices[f.name]] = value
        return out

    def __repr__(self) -> str:
        return f"ObservationLayout({self.modality!r}, {', '.join(f'{f.name}[{f.size}]' for f in self.fields)})"


#: The robot's own state at 100 Hz (world frame).
PROPRIO = ObservationLayout("proprio", [
    ObservationField("tcp_pos", 3, "vector", "tool centre point position (m)"),
    ObservationField("tcp_quat", 4, "quat", "tool orientation"),
    ObservationField("tcp_lin_vel", 3, "vector", "tool linear velocity (m/s)"),
    ObservationField("tcp_ang_vel", 3, "vector", "tool angular velocity (rad/s)"),
    ObservationField("gripper_width", 1, "local", "opening of the fingers (m)"),
    ObservationField("pad_force", 2, "local", "normal force on each tactile pad (N)"),
    ObservationField("wrist_twist", 1, "local", "wrist joint angle (rad): the room left to screw"),
])

#: The camera's 15 Hz tag-based estimates, past their latency (world frame unless said).
VISION = ObservationLayout("vision", [
    ObservationField("leg_from_tool", 3, "vector", "the leg's raw estimated position relative to the tool"),
    ObservationField("leg_quat", 4, "quat", "the leg's raw estimated orientation"),
    ObservationField("hole_pos", 3, "vector", "the hole's position, from the top's estimated pose and the CAD"),
    ObservationField("hole_quat", 4, "quat", "the hole's orientation (its z axis is the hole's axis)"),
    ObservationField("visible", 2, "local", "whether the leg's and the top's tags are seen"),
    ObservationField("hole_from_tool", 3, "vector", "the hole relative to the tool"),
    ObservationField("tip_in_hole", 3, "local", "the tracked leg tip in the hole's frame (what beta_reach judges)"),
    ObservationField("axis_turn", 3, "vector", "rotation vector turning the tracked leg's axis onto the hole's"),
    ObservationField("tip_offset", 3, "vector", "the hole minus the tracked leg tip (m)"),
])

#: Vector modality name -> layout.
LAYOUTS = {layout.modality: layout for layout in (PROPRIO, VISION)}
PROPRIO_DIM = PROPRIO.dim
VISION_DIM = VISION.dim
#: The action: tool translation (3, of the bound), rotation vector (3, of the bound), gripper (1).
ACTION_DIM = 7


def field(name: str) -> tuple[str, slice]:
    """``(modality, entries)`` of the observation field ``name`` in :data:`LAYOUTS`."""
    for layout in LAYOUTS.values():
        if name in layout.names:
            return layout.modality, layout.slice(name)
    known = [n for layout in LAYOUTS.values() for n in layout.names]
    raise KeyError(f"unknown observation field {name!r}; known fields: {known}")
