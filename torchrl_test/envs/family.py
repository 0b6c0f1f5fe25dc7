"""A seeded generator of furniture pieces: :func:`sample_furniture` over :class:`FurnitureRanges`.

Each seed gives one valid :class:`~torchrl_test.envs.furniture.FurnitureSpec`, the same one on
every machine (one ``numpy`` generator per seed, every draw in a fixed order). Seeds are split in
two documented ranges so that a setting decided on generated pieces never sees the pieces a
result is reported on:

- :data:`DEVELOPMENT_SEEDS` (0-9,999): for choosing caps, paces, training sets, anything tuned;
- :data:`REPORT_SEEDS` (10,000-19,999): for reported results only (the zero-shot tables).

What a seed draws, in this order (ranges are :class:`FurnitureRanges`' defaults):

1. the leg: profile (square or round, even odds), width 22-36 mm, length 5-9 cm, slant 0-6
   degrees, mass 30-70 g, friction 0.7-1.3;
2. the thread: stub radius 8 mm up to 14 mm or 45% of the leg's width, pitch 4-10 mm, 0.75-3
   turns (travel = turns x pitch), the stub 6-12 mm longer than the entry depth plus the travel;
3. the holes: a layout (four corners, a ring of 3-5, or a grid of 1-2 rows by 2-3 columns, even
   odds), their axes tilted 0-10 degrees (outwards on corners and rings, one common direction on
   a grid), spaced so no two openings overlap, and which of them the task assembles;
4. the top: the holes' extent plus a border of 5-30 mm on each side (at least 10 cm a side), a
   thickness from the thread's depth plus 2-10 mm; it stays clear of the leg's rack at every
   initial yaw of the task.

A draw that breaks a rule the ranges cannot rule out alone (a top too wide for the cell) is
redrawn from the same generator, so the result is still a function of the seed.

Examples:
    >>> from torchrl_test.envs.family import sample_furniture, REPORT_SEEDS
    >>> spec = sample_furniture(REPORT_SEEDS[0])
    >>> spec.name
    'family_10000'
    >>> spec == sample_furniture(10000)
    True
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from torchrl_test.envs.furniture import (
    MAX_THREAD_TURNS,
    FurnitureSpec,
    corner_holes,
    grid_holes,
    register_furniture,
    ring_holes,
)

__all__ = ["FurnitureRanges", "sample_furniture", "furniture_family", "register_family", "DEVELOPMENT_SEEDS",
           "REPORT_SEEDS", "HOLE_LAYOUTS"]

#: Seeds for anything decided on generated pieces.
DEVELOPMENT_SEEDS = range(0, 10_000)
#: Seeds of the pieces results are reported on.
REPORT_SEEDS = range(10_000, 20_000)
#: Hole layouts :func:`sample_furniture` draws from.
HOLE_LAYOUTS = ("corners", "ring", "grid")
# The farthest a top may reach towards the rack (y = 0.05 m at its nearest) from its nearest
# initial centre (y = -0.06 m) at the largest initial yaw (15 degrees), m.
_TOP_REACH_Y = 0.10
_MAX_TOP_HALF_X = 0.12
_WOOD = ((0.72, 0.55, 0.36), (0.62, 0.45, 0.28), (0.45, 0.32, 0.22), (0.80, 0.70, 0.55), (0.30, 0.33, 0.37))


@dataclass(frozen=True)
class FurnitureRanges:
    """Ranges :func:`sample_furniture` draws from: ``(low, high)`` pairs, uniform (SI units,
    degrees); ``round_leg_prob`` the share of round legs, ``layouts`` the hole layouts allowed."""

    leg_width: tuple[float, float] = (0.022, 0.036)
    leg_length: tuple[float, float] = (0.05, 0.09)
    leg_slant: tuple[float, float] = (0.0, 6.0)
    leg_mass: tuple[float, float] = (0.03, 0.07)
    friction: tuple[float, float] = (0.7, 1.3)
    round_leg_prob: float = 0.5
    thread_radius: tuple[float, float] = (0.008, 0.014)
    thread_pitch: tuple[float, float] = (0.004, 0.010)
    thread_turns: tuple[float, float] = (0.75, 3.0)
    stub_margin: tuple[float, float] = (0.006, 0.012)
    layouts: tuple[str, ...] = HOLE_LAYOUTS
    ring_count: tuple[int, int] = (3, 5)
    hole_tilt: tuple[float, float] = (0.0, 10.0)
    top_border: tuple[float, float] = (0.005, 0.03)
    top_margin: tuple[float, float] = (0.002, 0.010)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "round_leg_prob":
                if not (isinstance(value, (int, float)) and 0 <= value <= 1):
                    raise ValueError(f"FurnitureRanges.round_leg_prob must lie in [0, 1], got {value!r}")
            elif f.name == "layouts":
                if not value or any(layout not in HOLE_LAYOUTS for layout in value):
                    raise ValueError(f"FurnitureRanges.layouts must be a non-empty subset of {list(HOLE_LAYOUTS)}, "
                                     f"got {value!r}")
            else:
                try:
                    low, high = (float(v) for v in value)
                except (TypeError, ValueError):
                    raise ValueError(f"FurnitureRanges.{f.name} must be a (low, high) pair, got {value!r}") from None
                if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
                    raise ValueError(f"FurnitureRanges.{f.name} must be a finite range with 0 <= low <= high, "
                                     f"got {value!r}")
        if self.thread_turns[1] > MAX_THREAD_TURNS:
            raise ValueError(f"FurnitureRanges.thread_turns reaches {self.thread_turns[1]}; at most "
                             f"{MAX_THREAD_TURNS} turns are supported")
        if self.leg_width[1] >= 0.07 or self.hole_tilt[1] >= 25 or self.leg_slant[1] >= 30:
            raise ValueError(f"FurnitureRanges: leg_width, hole_tilt or leg_slant reaches past what FurnitureSpec "
                             f"accepts ({self.leg_width}, {self.hole_tilt}, {self.leg_slant})")
        if self.ring_count[0] < 1 or any(int(c) != c for c in self.ring_count):
            raise ValueError(f"FurnitureRanges.ring_count must be integers >= 1, got {self.ring_count!r}")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"sample_furniture: seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def sample_furniture(seed: int, ranges: FurnitureRanges | None = None, *, name: str | None = None,
                     max_draws: int = 100) -> FurnitureSpec:
    """The furniture piece of ``seed`` drawn from ``ranges`` (named ``family_<seed>`` unless ``name``)."""
    seed = _check_seed(seed)
    ranges = ranges or FurnitureRanges()
    rng = np.random.default_rng(seed)
    for _ in range(max_draws):
        spec = _draw(rng, ranges, name or f"family_{seed}")
        if spec is not None:
            return spec
    raise ValueError(f"sample_furniture: no valid piece in {max_draws} draws of seed {seed} from {ranges}; "
                     f"widen top_border or narrow the hole and leg ranges")


def _uniform(rng: np.random.Generator, pair) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def _draw(rng: np.random.Generator, r: FurnitureRanges, name: str) -> FurnitureSpec | None:
    round_leg = bool(rng.random() < r.round_leg_prob)
    leg_width = _uniform(rng, r.leg_width)
    leg_length = _uniform(rng, r.leg_length)
    leg_slant = _uniform(rng, r.leg_slant)
    leg_mass = _uniform(rng, r.leg_mass)
    friction = _uniform(rng, r.friction)
    radius = _uniform(rng, (r.thread_radius[0], max(r.thread_radius[0], min(r.thread_radius[1], 0.45 * leg_width))))
    pitch = _uniform(rng, r.thread_pitch)
    turns = _uniform(rng, r.thread_turns)
    travel = pitch * turns
    entry_depth = 0.008
    thread_length = entry_depth + travel + _uniform(rng, r.stub_margin)
    thickness = entry_depth + travel + 0.002 + _uniform(rng, r.top_margin)
    layout = r.layouts[int(rng.integers(len(r.layouts)))]
    tilt = _uniform(rng, r.hole_tilt)
    # Half width of one hole's opening (socket, walls, tilt sweep), as FurnitureSpec computes it.
    opening = radius + 0.0015 + 0.004 + (entry_depth + travel + 0.002) * math.tan(math.radians(tilt))
    gap = 2 * opening + 0.004
    if layout == "corners":
        holes = corner_holes(max(gap / 2, 0.03) + _uniform(rng, (0.0, 0.03)), tilt=tilt)
    elif layout == "ring":
        count = int(rng.integers(int(r.ring_count[0]), int(r.ring_count[1]) + 1))
        # Axis-aligned square openings of neighbours on the ring clear each other once the chord
        # exceeds sqrt(2) times the gap.
        least = gap * math.sqrt(2) / (2 * math.sin(math.pi / count)) if count > 1 else 0.0
        holes = ring_holes(count, max(least, 0.025) + _uniform(rng, (0.0, 0.02)), tilt=tilt,
                           phase=_uniform(rng, (0.0, 360.0 / count)))
    else:
        rows, cols = int(rng.integers(1, 3)), int(rng.integers(2, 4))
        holes = grid_holes(rows, cols, gap + _uniform(rng, (0.0, 0.03)), gap + _uniform(rng, (0.0, 0.03)),
                           tilt=tilt, tilt_direction=_uniform(rng, (0.0, 360.0)))
    target = int(rng.integers(len(holes)))
    half_x = max(0.05, max(abs(h.x) for h in holes) + opening + _uniform(rng, r.top_border))
    half_y = max(0.05, max(abs(h.y) for h in holes) + opening + _uniform(rng, r.top_border))
    yaw = math.radians(15)
    wood = _WOOD[int(rng.integers(len(_WOOD)))]
    shade = _uniform(rng, (0.85, 1.1))
    if half_x > _MAX_TOP_HALF_X or half_y * math.cos(yaw) + half_x * math.sin(yaw) > _TOP_REACH_Y:
        return None
    try:
        return FurnitureSpec(
            name=name,
            description=f"generated piece: {layout} of {len(holes)} holes, {'round' if round_leg else 'square'} leg, "
                        f"{turns:.2f} turns",
            top_size=(2 * half_x, 2 * half_y, thickness),
            holes=holes,
            target_hole=target,
            leg_profile="round" if round_leg else "square",
            leg_width=leg_width,
            leg_length=leg_length,
            leg_mass=leg_mass,
            leg_slant=leg_slant,
            thread_radius=radius,
            thread_length=thread_length,
            thread_pitch=pitch,
            thread_travel=travel,
            entry_depth=entry_depth,
            friction=friction,
            top_rgba=(*[min(1.0, c * shade) for c in wood], 1.0),
            leg_rgba=(*[min(1.0, c * shade * 0.85) for c in wood], 1.0),
        )
    except ValueError:
        return None


def furniture_family(seeds: Iterable[int] | int, ranges: FurnitureRanges | None = None, *,
                     start: int = REPORT_SEEDS.start) -> list[FurnitureSpec]:
    """The pieces of ``seeds`` (or, given a count, of that many seeds from ``start``)."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"furniture_family: a count of pieces must be >= 1, got {seeds}")
        seeds = range(start, start + int(seeds))
    return [sample_furniture(s, ranges) for s in seeds]


def register_family(specs: Sequence[FurnitureSpec]) -> list[str]:
    """Register generated pieces (identical re-registrations are no-ops) and return their names."""
    for spec in specs:
        register_furniture(spec)
    return [spec.name for spec in specs]
