"""Observations and actions standardized by dataset statistics: :class:`DatasetNorm`.

Every learned method trains on standardized observations (:func:`observation_stats`, as
Decision Transformer and robomimic do: raw positions in metres differ by millimetres) and
actions (:func:`action_stats`); a few observation fields are squashed first
(:data:`DEFAULT_SQUASH_FIELDS`) or never read (:data:`DEFAULT_IGNORE_FIELDS`), by the names of
:mod:`torchrl_test.envs.observations`. :class:`DatasetNorm` applies the statistics: on a
replay buffer's samples to observations and actions, on an env to its observations, and back
on the policy's action (:meth:`~DatasetNorm.inv`).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> norm = DatasetNorm({"proprio": {"loc": torch.ones(2), "scale": 2 * torch.ones(2)}},
    ...                    {"loc": torch.zeros(1), "scale": 10 * torch.ones(1)})
    >>> td = norm(TensorDict({("observation", "proprio"): torch.full((1, 2), 3.0), "action": torch.ones(1, 1)}, [1]))
    >>> td["observation", "proprio"].tolist(), round(td["action"].item(), 6)
    ([[1.0, 1.0]], 0.1)
    >>> norm.inv(td)["action"].tolist()
    [[1.0]]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_test.envs.observations import field

__all__ = ["DEFAULT_IGNORE_FIELDS", "DEFAULT_SQUASH_FIELDS", "DatasetNorm", "action_stats", "ignored_entries",
           "observation_stats", "squashed_entries"]

#: Feature rank -> the feature dimension that holds channels: images (C, H, W) and taxel grids
#: (pads, C, rows, cols) are standardized per channel, vectors per element.
_CHANNEL_DIM = {3: 0, 4: 1}

#: ``{field: scale}`` squashed ``tanh(x / scale)`` before standardization. The tracked tip's
#: offset to the hole spans decimetres during a pick and must be resolved to a millimetre at the
#: end of a reach; standardized by its spread, a millimetre is a hundredth of a unit. Squashed at
#: 5 mm it is linear near the hole and saturates far from it (beyond about 15 mm the tip's
#: position in the hole's frame, ``tip_in_hole``, read unsquashed, still says how far).
DEFAULT_SQUASH_FIELDS = {"tip_offset": 0.005}

#: Observation fields the learned methods never read: they enter the network as 0, like a
#: feature the data holds constant. The tool's and the hole's positions in the cell: every reach
#: in the data goes to where the square table's holes stand, and a policy that reads where it is
#: rather than how far it has to go heads there on the stool too (its holes sit 5 cm farther from
#: the leg's rack). The hole's offset to the tool: it places the held tip only through the grasp,
#: which differs per furniture (the stool's slanted bars hold the tip 15 mm beside the tool's
#: axis, the square table's 1 mm), and a policy that aligns the tool stops beside the stool's
#: hole (the tip's offset stays read).
DEFAULT_IGNORE_FIELDS = ("tcp_pos", "hole_pos", "hole_from_tool")


def squashed_entries(scales: Mapping[str, float]) -> dict:
    """``{modality: [(entries, scale), ...]}`` for ``{field: scale}`` (metres, radians: the
    field's units) over the fields of :mod:`torchrl_test.envs.observations`.

    Examples:
        >>> squashed_entries({"tip_offset": 0.005})
        {'vision': [(slice(25, 28, None), 0.005)]}
    """
    squash: dict = {}
    for name, scale in scales.items():
        modality, index = field(name)
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not scale > 0:
            raise ValueError(f"squash scale of {name!r} must be a number > 0, got {scale!r}")
        squash.setdefault(modality, []).append((index, float(scale)))
    return squash


def ignored_entries(names: Sequence[str]) -> dict:
    """``{modality: [entries, ...]}`` of the observation fields ``names``.

    Examples:
        >>> ignored_entries(["tcp_pos", "hole_pos"])
        {'proprio': [slice(0, 3, None)], 'vision': [slice(7, 10, None)]}
    """
    ignore: dict = {}
    for name in names:
        modality, index = field(name)
        ignore.setdefault(modality, []).append(index)
    return ignore


def _squash_scales(x: torch.Tensor, entries) -> torch.Tensor | None:
    """The per-element squash scales of ``entries`` for features ``x`` (0: not squashed)."""
    if not entries:
        return None
    if x.ndim != 2:
        raise ValueError(f"squash applies to vector observations, got per-step shape {tuple(x.shape[1:])}")
    scales = torch.zeros(x.shape[-1])
    for index, scale in entries:
        scales[index] = float(scale)
    return scales


def _squash(x: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    on = scales > 0
    return torch.where(on, torch.tanh(x / torch.where(on, scales, 1.0)), x)


def observation_stats(steps: TensorDictBase, modalities: Sequence[str], observation_key: NestedKey = "observation", *,
                      squash: Mapping | None = None, ignore: Mapping | None = None, min_std: float = 1e-3) -> dict:
    """Mean and standard deviation of each modality over flat ``[N]`` steps.

    Vectors get per-element statistics. Images and taxel grids get per-channel ones, broadcast
    over the other feature dimensions: a taxel that is almost always untouched would otherwise get
    a tiny scale, and its rare contacts would enter the network at dozens of standard deviations.
    A feature that the data holds (nearly) constant, spread under ``min_std``, gets an infinite
    scale: it enters the network as 0 wherever it is deployed. It taught the network nothing, and
    divided by its tiny spread any change of it on another furniture (the square table's holes
    are all upright, the stool's tilted: their quaternions' x and y parts) would enter at dozens
    of standard deviations. ``squash`` (:func:`squashed_entries`) adds a per-element ``"squash"``
    scale to a modality's statistics, which are then those of the squashed features; ``ignore``
    (:func:`ignored_entries`) gives vector entries that get an infinite scale too. Entries of
    ``squash`` and ``ignore`` for modalities not in ``modalities`` are skipped.
    """
    observation_key = unravel_key(observation_key)
    prefix = observation_key if isinstance(observation_key, tuple) else (observation_key,)
    squash = {m: v for m, v in (squash or {}).items() if m in modalities}
    ignore = {m: v for m, v in (ignore or {}).items() if m in modalities}
    stats = {}
    for m in modalities:
        x = steps.get((*prefix, m), None)
        if x is None:
            raise KeyError(f"observation_stats: the steps have no {(*prefix, m)!r} (modalities asked: {list(modalities)})")
        x = x.float()
        scales = _squash_scales(x, squash.get(m))
        if scales is not None:
            x = _squash(x, scales)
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
        if scales is not None:
            stats[m]["squash"] = scales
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


class DatasetNorm(Transform):
    """Standardizes ``(observation_key, m)`` by dataset statistics; with ``action_stats``, the action too.

    Args:
        stats: ``{modality: {"loc", "scale"[, "squash"]}}`` (:func:`observation_stats`); entries
            with a ``"squash"`` scale are squashed ``tanh(x / scale)`` first.
        action_stats: ``{"loc", "scale"}`` (:func:`action_stats`), or None.

    Keyword Args:
        observation_key, action_key: the entries read.

    On data (:meth:`forward`: a replay buffer's samples) it standardizes the observations, the
    next observations and the action; on an env, the observations of every reset and step, and :meth:`inv` turns the
    policy's standardized action back into the env's units. The statistics are buffers: they
    travel in the transform's ``state_dict``. On a replay buffer, ``extend`` applies :meth:`inv`
    to what it writes (TorchRL's convention: written data is in the transformed space), so append
    this transform after the raw data are written, as
    :func:`~torchrl_test.methods.window_buffer` does.
    """

    def __init__(self, stats: Mapping[str, Mapping[str, torch.Tensor]], action_stats: Mapping | None = None, *,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action") -> None:
        observation_key = unravel_key(observation_key)
        prefix = observation_key if isinstance(observation_key, tuple) else (observation_key,)
        self.modalities = list(stats)
        keys = [(*prefix, m) for m in self.modalities]
        inv = [action_key] if action_stats is not None else []
        super().__init__(in_keys=keys, out_keys=keys, in_keys_inv=inv, out_keys_inv=inv)
        self.action_key = action_key
        self.standardize_actions = action_stats is not None
        for m in self.modalities:
            self.register_buffer(f"_loc_{m}", torch.as_tensor(stats[m]["loc"]).float())
            self.register_buffer(f"_scale_{m}", torch.as_tensor(stats[m]["scale"]).float())
            if stats[m].get("squash") is not None:
                self.register_buffer(f"_squash_{m}", torch.as_tensor(stats[m]["squash"]).float())
        if self.standardize_actions:
            self.register_buffer("_action_loc", torch.as_tensor(action_stats["loc"]).float())
            self.register_buffer("_action_scale", torch.as_tensor(action_stats["scale"]).float())

    @property
    def stats(self) -> dict:
        """The statistics, as :func:`observation_stats` gives them."""
        out = {}
        for m in self.modalities:
            out[m] = {"loc": getattr(self, f"_loc_{m}"), "scale": getattr(self, f"_scale_{m}")}
            if hasattr(self, f"_squash_{m}"):
                out[m]["squash"] = getattr(self, f"_squash_{m}")
        return out

    @property
    def action_stats(self) -> dict | None:
        """The action statistics (:func:`action_stats`), or None."""
        return {"loc": self._action_loc, "scale": self._action_scale} if self.standardize_actions else None

    def _normalize(self, td: TensorDictBase, prefix: tuple = ()) -> TensorDictBase:
        for m, key in zip(self.modalities, self.in_keys, strict=True):
            key = (*prefix, *key)
            x = td.get(key, None)
            if x is not None:
                x = x.float()
                squash = getattr(self, f"_squash_{m}", None)
                if squash is not None:
                    x = _squash(x, squash)
                td.set(key, (x - getattr(self, f"_loc_{m}")) / getattr(self, f"_scale_{m}"))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._normalize(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._normalize(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Observations, next observations and (with action statistics) the action of data standardized."""
        self._normalize(tensordict)
        self._normalize(tensordict, ("next",))
        action = tensordict.get(self.action_key, None) if self.standardize_actions else None
        if action is not None:
            tensordict.set(self.action_key, (action.float() - self._action_loc) / self._action_scale)
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None) if self.standardize_actions else None
        if action is not None:
            tensordict.set(self.action_key, action * self._action_scale + self._action_loc)
        return tensordict

    def action_from_env(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict``'s action in the env's units standardized: the action :meth:`inv` maps onto it."""
        if self.standardize_actions:
            action = tensordict.get(self.action_key)
            tensordict.set(self.action_key, (action.float() - self._action_loc) / self._action_scale)
        return tensordict

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        if not self.standardize_actions:
            return action_spec
        spec = action_spec[self.action_key] if isinstance(action_spec, Composite) else action_spec
        standardized = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        if isinstance(action_spec, Composite):
            action_spec[self.action_key] = standardized
            return action_spec
        return standardized

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key in observation_spec.keys(True):
                spec = observation_spec[key]
                observation_spec[key] = Unbounded(shape=spec.shape, dtype=torch.float32, device=spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(modalities={self.modalities}, actions={self.standardize_actions})"
