"""Observation and action normalization shared by every learned method: squashing, standardization.

Every learned method trains on standardized observations (:func:`observation_stats`) and
actions (:func:`action_stats`); a few observation fields are squashed first (:data:`DEFAULT_SQUASH`)
or never read (:data:`DEFAULT_IGNORE`), by the names of :data:`OBSERVATION_FIELDS`. The
statistics travel in a policy checkpoint, and :class:`ObservationNormalizer` applies them at
deployment (:func:`~torchrl_test.evaluation.methods.preprocess_steps` at training).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_test.envs.task import (
    PROPRIO_TCP_POS,
    PROPRIO_TCP_QUAT,
    VISION_AXIS_TURN,
    VISION_HOLE_FROM_TOOL,
    VISION_HOLE_POS,
    VISION_HOLE_QUAT,
    VISION_LEG_FROM_TOOL,
    VISION_LEG_QUAT,
    VISION_TIP_IN_HOLE,
    VISION_TIP_OFFSET,
)

__all__ = ["DEFAULT_IGNORE", "DEFAULT_IGNORE_FIELDS", "DEFAULT_SQUASH", "DEFAULT_SQUASH_FIELDS", "OBSERVATION_FIELDS",
           "SQUASH_MODES", "ObservationNormalizer", "action_stats", "ignored_entries", "observation_stats",
           "squashed_entries", "standardize"]


#: Feature rank -> the feature dimension that holds channels: images (C, H, W) and taxel grids
#: (pads, C, rows, cols) are standardized per channel, vectors per element.
_CHANNEL_DIM = {3: 0, 4: 1}


#: Per-element squashing ``tanh(x / scale)`` applied before standardization, by modality:
#: ``{modality: [(slice of the feature vector, scale), ...]}``. The tracked tip's offset to the hole
#: spans decimetres during a pick and must be resolved to a millimetre at the end of a reach;
#: standardized by its spread, a millimetre is a hundredth of a unit. Squashed at 5 mm it is
#: linear near the hole and saturates far from it (beyond about 15 mm the tip's position in the
#: hole's frame, ``tip_in_hole``, read unsquashed, still says how far).
#: Probes: 20 square-table episodes, seed 0: 16 past reach at 1 cm against 6 unsquashed; TEST,
#: 3 seeds x 50 states, reach-miss data: 5 mm assembled 123 square tables of 150 against 94 at
#: 1 cm, and 11 stools against 20 (docs/heuristics.rst, "Missed descents").
#: :func:`squashed_entries` builds it from field names (the reproduction's ``train.squash``).
DEFAULT_SQUASH_FIELDS = {"tip_offset": 0.005}

#: How :func:`squashed_entries` squashes a field: element by element, or as one vector.
SQUASH_MODES = ("element", "radial")

#: Named observation fields, ``name: (modality, slice)``, that :func:`ignored_entries` (and the
#: reproduction's ``train.ignore``) can keep from the learned methods and :func:`squashed_entries`
#: (``train.squash``) can squash.
OBSERVATION_FIELDS = {
    "tcp_pos": ("proprio", PROPRIO_TCP_POS),
    "tcp_quat": ("proprio", PROPRIO_TCP_QUAT),
    "hole_pos": ("vision", VISION_HOLE_POS),
    "hole_quat": ("vision", VISION_HOLE_QUAT),
    "hole_from_tool": ("vision", VISION_HOLE_FROM_TOOL),
    "leg_from_tool": ("vision", VISION_LEG_FROM_TOOL),
    "leg_quat": ("vision", VISION_LEG_QUAT),
    "tip_in_hole": ("vision", VISION_TIP_IN_HOLE),
    "axis_turn": ("vision", VISION_AXIS_TURN),
    "tip_offset": ("vision", VISION_TIP_OFFSET),
}


def _field(name: str, option: str) -> tuple:
    if name not in OBSERVATION_FIELDS:
        raise ValueError(f"unknown observation field {name!r} to {option}; known: {sorted(OBSERVATION_FIELDS)}")
    return OBSERVATION_FIELDS[name]


def squashed_entries(scales: Mapping) -> dict:
    """The ``squash`` mapping of :func:`observation_stats` (``{modality: [(slice, scale[, mode]), ...]}``)
    for ``{field: scale}`` over the fields of :data:`OBSERVATION_FIELDS` (scales in the field's
    units; a scale of None leaves its field unsquashed). ``{field: {"scale": s, "mode": "radial"}}``
    squashes the field as one vector, ``x tanh(|x| / s) / |x|``: its length saturates, its
    direction stays (element by element, ``tanh(x / s)``, a far offset reads as a diagonal).

    Examples:
        >>> squashed_entries({"tip_offset": 0.005})
        {'vision': [(slice(25, 28, None), 0.005)]}
        >>> squashed_entries({"tip_offset": {"scale": 0.005, "mode": "radial"}})
        {'vision': [(slice(25, 28, None), 0.005, 'radial')]}
    """
    squash: dict = {}
    for name, scale in scales.items():
        modality, index = _field(name, "squash")
        mode = "element"
        if isinstance(scale, Mapping):
            unknown = set(scale) - {"scale", "mode"}
            if unknown or "scale" not in scale:
                raise ValueError(f"squash of {name!r} takes a scale or {{scale, mode}}, got {dict(scale)!r}")
            scale, mode = scale["scale"], scale.get("mode", "element")
            if mode not in SQUASH_MODES:
                raise ValueError(f"squash mode of {name!r} must be one of {SQUASH_MODES}, got {mode!r}")
        if scale is None:
            continue
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not scale > 0:
            raise ValueError(f"squash scale of {name!r} must be a number > 0, got {scale!r}")
        squash.setdefault(modality, []).append((index, float(scale)) if mode == "element" else (index, float(scale), mode))
    return squash


DEFAULT_SQUASH = squashed_entries(DEFAULT_SQUASH_FIELDS)


def ignored_entries(names) -> dict:
    """The ``ignore`` mapping of :func:`observation_stats` (``{modality: [slice, ...]}``) for the
    fields ``names`` of :data:`OBSERVATION_FIELDS`.

    Examples:
        >>> ignored_entries(["tcp_pos", "hole_pos"])
        {'proprio': [slice(0, 3, None)], 'vision': [slice(7, 10, None)]}
    """
    ignore: dict = {}
    for name in names:
        modality, index = _field(name, "ignore")
        ignore.setdefault(modality, []).append(index)
    return ignore


#: Observation entries the learned methods never read, by modality: ``{modality: [slice, ...]}``.
#: They enter the network as 0, like a feature the data holds constant (:func:`observation_stats`).
#: The tool's and the hole's positions in the cell: every reach in the data goes to where the
#: square table's holes stand, and a policy that reads where it is rather than how far it has to
#: go heads there on the stool too (its holes sit 5 cm farther from the leg's rack). The hole's
#: offset to the tool: it places the held tip only through the grasp, which differs per furniture
#: (the stool's slanted bars hold the tip 15 mm beside the tool's axis, the square table's 1 mm),
#: and a policy that aligns the tool stops beside the stool's hole (the tip's offset stays read).
DEFAULT_IGNORE_FIELDS = ("tcp_pos", "hole_pos", "hole_from_tool")
DEFAULT_IGNORE = ignored_entries(DEFAULT_IGNORE_FIELDS)


def _squash_scales(x: torch.Tensor, spec) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The per-element scale vector of ``spec`` for features ``x`` (0: not squashed) and the
    per-element radial group (0: squashed element by element; ``k > 0``: the ``k``-th radial
    entry of ``spec``), or None."""
    if not spec:
        return None
    if x.ndim != 2:
        raise ValueError(f"squash applies to vector observations, got per-step shape {tuple(x.shape[1:])}")
    scales, groups = torch.zeros(x.shape[-1]), torch.zeros(x.shape[-1])
    for entry in spec:
        index, scale, mode = (*entry, "element") if len(entry) == 2 else entry
        if not float(scale) > 0:
            raise ValueError(f"squash scale must be > 0, got {scale!r}")
        if mode not in SQUASH_MODES:
            raise ValueError(f"squash mode must be one of {SQUASH_MODES}, got {mode!r}")
        scales[index] = float(scale)
        groups[index] = float(groups.max() + 1) if mode == "radial" else 0.0
    return scales, groups


def _apply_squash(x: torch.Tensor, scales: torch.Tensor, groups: torch.Tensor | None = None) -> torch.Tensor:
    on = scales > 0 if groups is None else (scales > 0) & (groups == 0)  # radial groups: below
    out = torch.where(on, torch.tanh(x / torch.where(on, scales, 1.0)), x)
    if groups is None:
        return out
    for g in groups.unique():
        if g > 0:
            index = groups == g
            part, scale = x[..., index], scales[index][0]
            norm = part.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            out[..., index] = part * (torch.tanh(norm / scale) / norm)
    return out


def observation_stats(steps: TensorDictBase, modalities, observation_key: str = "observation", *,
                      squash: Mapping | None = None, ignore: Mapping | None = None, min_std: float = 1e-3) -> dict:
    """Mean and standard deviation of each modality over flat ``[N]`` steps.

    Vectors get per-element statistics. Images and taxel grids get per-channel ones, broadcast
    over the other feature dimensions: a taxel that is almost always untouched would otherwise get
    a tiny scale, and its rare contacts would enter the network at dozens of standard deviations.
    A feature that the data holds (nearly) constant, spread under ``min_std``, gets an infinite
    scale: it enters the network as 0 wherever it is deployed. It taught the network nothing, and
    divided by its tiny spread any change of it on another furniture (the square table's holes
    are all upright, the stool's tilted: their quaternions' x and y parts) would enter at dozens
    of standard deviations. ``squash`` (see :data:`DEFAULT_SQUASH`) adds a per-element
    ``"squash"`` scale to a modality's statistics (and a ``"squash_group"`` per element when an
    entry is squashed radially, :func:`squashed_entries`); its statistics are those of the squashed
    features.
    ``ignore`` (see :data:`DEFAULT_IGNORE`) gives the vector entries that get an infinite scale too.
    """
    squash, ignore = dict(squash or {}), dict(ignore or {})
    for name, spec in (("squash", squash), ("ignore", ignore)):
        unknown = set(spec) - set(modalities)
        if unknown:
            raise ValueError(f"{name} names modalities {sorted(unknown)} that are not among {list(modalities)}")
    stats = {}
    for m in modalities:
        x = steps.get((observation_key, m)).float()
        squashing = _squash_scales(x, squash.get(m))
        if squashing is not None:
            x = _apply_squash(x, *squashing)
        rank = x.ndim - 1
        if rank in _CHANNEL_DIM:
            keep = 1 + _CHANNEL_DIM[rank]
            dims = [d for d in range(x.ndim) if d != keep]
            loc, scale = x.mean(dims, keepdim=True)[0], x.std(dims, keepdim=True)[0]
        else:
            loc, scale = x.mean(0), x.std(0)
        scale = torch.where(scale < min_std, torch.inf, scale)
        for index in ignore.get(m, ()):
            if rank != 1:
                raise ValueError(f"ignore applies to vector observations; {m!r} has per-step shape {tuple(x.shape[1:])}")
            scale[index] = torch.inf
        stats[m] = {"loc": loc, "scale": scale}
        if squashing is not None:
            stats[m]["squash"] = squashing[0]
            if squashing[1].any():
                stats[m]["squash_group"] = squashing[1]
    return stats


def action_stats(steps: TensorDictBase, action_key: NestedKey = "action", *, min_std: float = 1e-3) -> dict:
    """Per-dimension mean and standard deviation of the actions of flat ``[N]`` steps (a dimension
    the data holds nearly constant keeps scale 1: a policy must still act on it).

    Standardized actions give every dimension the same weight in a beta-NLL loss, whose per-
    dimension weight is the predicted spread: in raw units the tool's tilts (spread 0.019-0.024,
    under 2 degrees) weigh a third to a seventh of its moves (0.07-0.15).
    """
    a = steps.get(action_key).float()
    a = a.reshape(-1, a.shape[-1])
    loc, scale = a.mean(0), a.std(0)
    return {"loc": loc, "scale": torch.where(scale < min_std, torch.ones_like(scale), scale)}


class ObservationNormalizer(TensorDictModuleBase):
    """Standardizes the ``("observation", m)`` entries with dataset statistics, then calls ``actor``.

    Every learned method trains on standardized observations (as Decision Transformer and
    robomimic do: raw positions in metres differ by millimetres); the statistics travel in the
    checkpoint and this wrapper applies them at deployment. Entries with a ``"squash"`` scale in
    their statistics (:func:`observation_stats`) are squashed first. With ``action_stats``
    (:func:`action_stats`) it also standardizes the input's ``action_key`` (a context window's
    past actions) and turns the action the actor writes back into the cell's units. The input
    is not modified.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(lambda x: x * 1, in_keys=[("observation", "proprio")], out_keys=["y"])
        >>> norm = ObservationNormalizer(actor, {"proprio": {"loc": torch.ones(2), "scale": 2 * torch.ones(2)}})
        >>> norm(TensorDict({("observation", "proprio"): torch.full((1, 2), 3.0)}, [1]))["y"].tolist()
        [[1.0, 1.0]]
    """

    def __init__(self, actor: TensorDictModuleBase, stats: Mapping, observation_key: str = "observation", *,
                 action_stats: Mapping | None = None, action_key: NestedKey = "action") -> None:
        super().__init__()
        self.actor = actor
        self.observation_key, self.action_key = observation_key, action_key
        self.standardize_actions = action_stats is not None
        if self.standardize_actions:
            self.register_buffer("_action_loc", torch.as_tensor(action_stats["loc"]).float())
            self.register_buffer("_action_scale", torch.as_tensor(action_stats["scale"]).float())
        self.modalities = list(stats)
        self._squashed = [m for m in self.modalities if stats[m].get("squash") is not None]
        for m in self.modalities:
            self.register_buffer(f"_loc_{m}", torch.as_tensor(stats[m]["loc"]).float())
            self.register_buffer(f"_scale_{m}", torch.as_tensor(stats[m]["scale"]).float())
        for m in self._squashed:
            self.register_buffer(f"_squash_{m}", torch.as_tensor(stats[m]["squash"]).float())
            if stats[m].get("squash_group") is not None:
                self.register_buffer(f"_squash_group_{m}", torch.as_tensor(stats[m]["squash_group"]).float())
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)

    def normalize(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``tensordict`` with standardized observation entries."""
        td = tensordict.copy()
        for m in self.modalities:
            key = (self.observation_key, m)
            x = td.get(key, None)
            if x is not None:
                x = x.float()
                if m in self._squashed:
                    x = _apply_squash(x, getattr(self, f"_squash_{m}"), getattr(self, f"_squash_group_{m}", None))
                td.set(key, (x - getattr(self, f"_loc_{m}")) / getattr(self, f"_scale_{m}"))
        action = td.get(self.action_key, None) if self.standardize_actions else None
        if action is not None:
            td.set(self.action_key, (action.float() - self._action_loc) / self._action_scale)
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.actor(self.normalize(tensordict))
        if self.standardize_actions:
            out.set(self.action_key, out.get(self.action_key) * self._action_scale + self._action_loc)
        return out



class _Identity(TensorDictModuleBase):
    in_keys: list = []
    out_keys: list = []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def standardize(steps: TensorDictBase, stats: Mapping, action_stats: Mapping | None = None) -> TensorDictBase:
    """A shallow copy of ``steps`` with the observations (and, with ``action_stats``, the actions)
    standardized by these statistics, as :class:`ObservationNormalizer` feeds its actor."""
    return ObservationNormalizer(_Identity(), stats, action_stats=action_stats).normalize(steps)
