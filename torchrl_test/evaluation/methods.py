"""Every method of the paper's tables, trained on the same dataset and deployed as one policy type.

:data:`METHODS` names them; :func:`train_method` trains one learned method on flat dataset steps
(the TorchRL offline :class:`~torchrl.trainers.Trainer` of :mod:`torchrl_test.trainers`, context
windows of :class:`~torchrl_test.trainers.ContextWindows`) and writes a checkpoint that
:func:`load_policy` turns back into a :class:`~torchrl_test.evaluation.HierarchicalPolicy`
(loaded with ``weights_only=True``; another observation layout than the env's is refused).

- ``test``: TEST (STM + TEPO heads on the tactile skill transformer), STM switching;
- ``test_wo_tepo``: the same without the tactile modality (skill structure kept);
- ``test_wo_stm``: the same transformer trained with no skill information (constant skill token,
  no STM loss): one goal-conditioned policy over the whole horizon;
- ``lstm_gmm``: robomimic BC-RNN-GMM (2-layer LSTM, 5 modes, sequence length 10);
- ``bc_gsa``: k-means state abstraction + per-abstract-state BC policies;
- ``heuristic``: the data-collecting heuristic with privileged state and skill labels
  (:class:`~torchrl_test.data.heuristics.HeuristicPolicy`, not trained).

Examples:
    >>> import tempfile
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> steps = synthetic_trajectories(4, seed=0)
    >>> path = tempfile.mkdtemp() + "/lstm.pt"
    >>> _ = train_method("lstm_gmm", steps, path, num_batches=2, batch_size=4, model={"hidden_size": 16})
    >>> type(load_policy(path)).__name__
    'HierarchicalPolicy'
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_test._atomic import write_atomically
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
from torchrl_test.evaluation.policy import HierarchicalPolicy
from torchrl_test.modules import TESTModel
from torchrl_test.modules.baselines import GSAPolicyNet, LSTMGMMNet, observation_shapes
from torchrl_test.objectives import TESTLoss
from torchrl_test.objectives.behavior_cloning import BCLoss
from torchrl_test.trainers import ContextWindows, WeightAveragingHook, make_offline_trainer
from torchrl_test.transforms.hole_frame import HoleFrameActor, check_frame, to_hole_frame

__all__ = ["METHODS", "LEARNED_METHODS", "POLICY_CHECKPOINT_FORMAT", "LayoutError", "ObservationNormalizer",
           "check_method", "observation_stats", "DEFAULT_SQUASH", "DEFAULT_SQUASH_FIELDS", "DEFAULT_IGNORE",
           "DEFAULT_IGNORE_FIELDS", "OBSERVATION_FIELDS", "SQUASH_MODES", "ignored_entries", "squashed_entries",
           "action_stats", "check_layout", "env_layout", "load_policy", "read_checkpoint", "target_return_of",
           "train_method"]

#: method -> label in the paper's tables, in the tables' row order.
METHODS = {
    "bc_gsa": "BC+GSA",
    "lstm_gmm": "LSTM+GMM",
    "test_wo_stm": "TEST w/o STM",
    "test_wo_tepo": "TEST w/o TEPO",
    "test": "TEST (Ours)",
    "heuristic": "Heuristic Policy",
}
LEARNED_METHODS = tuple(m for m in METHODS if m != "heuristic")
POLICY_CHECKPOINT_FORMAT = "torchrl_test.policy_checkpoint"
_TEST_DEFAULTS = dict(embed_dim=64, num_layers=2, num_heads=4, dropout=0.1, ensemble_size=5, modality_dropout=0.1,
                      skill_heads=True)


class LayoutError(ValueError):
    """A checkpoint's observation layout differs from the env's."""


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


def check_method(method: str) -> str:
    """``method`` if it is one of :data:`METHODS`, else a ``ValueError`` listing them."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known methods: {list(METHODS)}")
    return method


def target_return_of(steps: TensorDictBase, quantile: float = 0.9) -> float:
    """The ``quantile`` of the dataset's episode returns (reward-to-go at each episode's first step)."""
    first = steps.get("timestep").reshape(-1) == 0
    returns = steps.get("return_to_go").reshape(-1)[first]
    if returns.numel() == 0:
        raise ValueError("the steps hold no episode start (timestep 0)")
    return float(torch.quantile(returns.float(), quantile))


def _modalities(method: str, model: Mapping) -> list[str]:
    modalities = list(model.get("modalities", ("proprio", "vision", "tactile")))
    if method == "test_wo_tepo":
        modalities = [m for m in modalities if m != "tactile"]
    return modalities


def _build(method: str, example: TensorDictBase, build: Mapping, context_length: int, seed: int, beta: float = 0.0):
    """(network, actor for the loss, loss, policy keyword arguments) of a learned method.

    ``beta`` is the beta-NLL weight of the methods with a diagonal Gaussian policy (the TEST
    variants and BC+GSA); LSTM+GMM keeps its mixture's plain likelihood.
    """
    kwargs = dict(build)
    modalities = kwargs.pop("modalities")
    if method.startswith("test"):
        kwargs = {**_TEST_DEFAULTS, **kwargs}
        net = TESTModel.from_example(example, modalities=modalities, context_length=context_length, seed=seed, **kwargs)
        no_stm = method == "test_wo_stm"
        loss = TESTLoss(net.make_actor(ensemble=True), stm_coef=0.0 if no_stm else 1.0, beta=beta)
        policy_kwargs = dict(skill_source="chain" if no_stm else "stm", condition_on_skill=not no_stm)
        return net, net.make_actor(), loss, policy_kwargs
    if method == "lstm_gmm":
        net = LSTMGMMNet.from_example(example, modalities=modalities, seed=seed, **kwargs)
    elif method == "bc_gsa":
        net = GSAPolicyNet.from_example(example, modalities=modalities, seed=seed, **kwargs)
    else:
        raise ValueError(f"method {method!r} is not trained (learned methods: {list(LEARNED_METHODS)})")
    actor = net.make_actor()
    loss = BCLoss(actor, beta=beta if method == "bc_gsa" else 0.0)
    return net, actor, loss, dict(skill_source="chain", condition_on_skill=False)


def train_method(method: str, steps: TensorDictBase, path: str | Path, *, seed: int = 0, num_batches: int = 1000,
                 batch_size: int = 32, context_length: int = 10, lr: float = 3e-4, warmup_steps: int = 50,
                 model: Mapping | None = None, target_quantile: float = 0.9, beta: float = 0.5,
                 progress: bool = False, dataset_schema: int | None = None,
                 squash: Mapping | None = DEFAULT_SQUASH, ignore: Mapping | None = DEFAULT_IGNORE,
                 frame: str = "hole", standardize_actions: bool = True, ema_decay: float | None = None,
                 history_dropout: float = 0.0) -> Path:
    """Train ``method`` on flat ``[N]`` dataset ``steps`` and write its policy checkpoint to ``path``.

    ``model`` holds the network's keyword arguments (TEST: ``embed_dim``, ``num_layers``, ...;
    LSTM+GMM: ``hidden_size``, ``num_layers``, ``num_modes``; BC+GSA: ``num_clusters``, ``hidden``)
    and ``modalities``. ``beta`` is the beta-NLL weight of the diagonal-Gaussian policies (see
    :class:`~torchrl_test.objectives.TEPOLoss`: with the plain likelihood the cell's small, hard
    dimensions, such as the pick's sideways approach, are never fitted). ``dataset_schema`` (the
    dataset's schema version, recorded in the checkpoint) lets :func:`load_policy` refuse the
    checkpoint once the cell's observations mean something else. ``squash``: per-element squashing
    of observation entries before standardization (:data:`DEFAULT_SQUASH`, for every method
    alike; None: none; modalities a method does not read are skipped); ``ignore``: the entries no
    method reads (:data:`DEFAULT_IGNORE`; None: none); ``frame``: ``"hole"`` (default) trains on
    observations and actions read in the hole's frame
    (:func:`~torchrl_test.transforms.to_hole_frame`; the checkpoint records it and
    :func:`load_policy` deploys it so), ``"world"`` on the cell's own; ``standardize_actions``
    (default True): train on actions standardized per dimension (:func:`action_stats`, recorded
    in the checkpoint); ``ema_decay``: the checkpoint holds an exponential moving average of the
    weights with this decay (:class:`~torchrl_test.trainers.WeightAveragingHook`; None: the last
    weights); ``history_dropout``: the share of training windows whose history is cut to a random
    length (:class:`~torchrl_test.trainers.ContextWindows`). Same ``seed``, same weights and
    batches. Returns ``path``.
    """
    check_method(method)
    check_frame(frame)
    if steps.batch_dims != 1:
        raise ValueError(f"train_method needs flat [N] steps, got batch size {tuple(steps.batch_size)}")
    model = dict(model or {})
    build = {**model, "modalities": _modalities(method, model)}
    if method == "test_wo_stm":  # no skill information reaches the network or its loss
        steps = steps.clone(False)
        steps.set("skill", torch.zeros_like(steps.get("skill")))
        steps.set("next_skill", torch.zeros_like(steps.get("next_skill")))
    if frame == "hole":
        steps = to_hole_frame(steps)
    squash, ignore = ({m: v for m, v in (spec or {}).items() if m in build["modalities"]} for spec in (squash, ignore))
    stats = observation_stats(steps, build["modalities"], squash=squash, ignore=ignore)
    actions = action_stats(steps) if standardize_actions else None
    steps = ObservationNormalizer(_Identity(), stats, action_stats=actions).normalize(steps)
    torch.manual_seed(seed)
    net, _, loss, policy_kwargs = _build(method, steps[:2], build, context_length, seed, beta)
    if isinstance(net, GSAPolicyNet):
        net.fit_abstraction(steps, seed=seed)
    windows = ContextWindows(steps, context_length, batch_size, history_dropout=history_dropout)
    start = time.perf_counter()
    trainer = make_offline_trainer(loss, windows, num_batches=num_batches, lr=lr, warmup_steps=warmup_steps,
                                   progress_bar=progress, seed=seed, log_interval=max(1, num_batches))
    averaging = WeightAveragingHook(net, ema_decay) if ema_decay is not None else None
    if averaging is not None:
        averaging.register(trainer)
    trainer.train()
    if averaging is not None:
        averaging.copy_to()
    seconds = time.perf_counter() - start
    net.eval()
    with torch.no_grad():
        probe = windows.sample(min(256, len(windows)))
        final = {k: float(v) for k, v in loss(probe).items() if v.numel() == 1}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = {
        "format": POLICY_CHECKPOINT_FORMAT,
        "version": 1,
        "method": method,
        "seed": int(seed),
        "layout": {m: list(s) for m, s in observation_shapes(steps[:2], build["modalities"]).items()},
        "build": {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in build.items()},
        "context_length": int(context_length),
        "target_return": target_return_of(steps, target_quantile),
        "policy": policy_kwargs,
        "train": {"num_batches": int(num_batches), "batch_size": int(batch_size), "beta": float(beta),
                  "ema_decay": ema_decay, "history_dropout": float(history_dropout), "seconds": seconds,
                  "final": final},
        "state_dict": net.state_dict(),
        "observation_stats": stats,
        "dataset_schema": dataset_schema,
        "frame": frame,
        "action_stats": actions,
    }
    write_atomically(path, lambda tmp: torch.save(checkpoint, tmp))
    return path


class _Identity(TensorDictModuleBase):
    in_keys: list = []
    out_keys: list = []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def read_checkpoint(path: str | Path) -> dict:
    """The policy checkpoint at ``path`` (``weights_only=True``), checked for format and method."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy checkpoint at {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != POLICY_CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a policy checkpoint of torchrl_test.evaluation (format {POLICY_CHECKPOINT_FORMAT!r})")
    check_method(ckpt["method"])
    return ckpt


def env_layout(env) -> dict[str, list[int]]:
    """Modality -> per-step shape of an env's ``("observation", ...)`` spec."""
    spec = env.observation_spec["observation"]
    return {k: list(spec[k].shape[env.batch_dims if hasattr(env, "batch_dims") else 0:]) for k in spec.keys()}


def check_layout(checkpoint_layout: Mapping, layout: Mapping, source: str = "checkpoint") -> None:
    """Raise :class:`LayoutError` unless every modality of the checkpoint has the same shape in ``layout``."""
    for name, shape in checkpoint_layout.items():
        if name not in layout:
            raise LayoutError(f"the {source} was trained on modality {name!r}, which the env does not observe "
                              f"(env observations: {dict(layout)})")
        if list(layout[name]) != list(shape):
            raise LayoutError(f"the {source} was trained on observation layout {dict(checkpoint_layout)}; the env "
                              f"gives {name!r} with shape {list(layout[name])} instead of {list(shape)}")


def load_policy(path: str | Path, *, env=None, target_return: float | None = None,
                record_keys=()) -> HierarchicalPolicy:
    """The :class:`HierarchicalPolicy` of a checkpoint written by :func:`train_method`.

    With ``env`` given, its observation layout must match the checkpoint's (else
    :class:`LayoutError`). ``target_return`` overrides the checkpoint's; ``record_keys`` are actor
    outputs copied to the env's tensordict at each step (e.g. ``["hidden"]`` for the t-SNE).
    """
    ckpt = read_checkpoint(path)
    from torchrl_test.data.dataset import SCHEMA_VERSION

    schema = ckpt.get("dataset_schema")
    if schema is not None and schema != SCHEMA_VERSION:
        raise LayoutError(f"checkpoint {path} was trained on a dataset of schema version {schema}; the cell's "
                          f"observations now follow version {SCHEMA_VERSION} (their meaning changed): retrain it")
    if env is not None:
        check_layout(ckpt["layout"], env_layout(env), source=f"checkpoint {path}")
    example_fields = {("observation", m): torch.zeros(2, *s) for m, s in ckpt["layout"].items()}
    from tensordict import TensorDict

    from torchrl_test.envs.task import ACTION_DIM

    example = TensorDict({**example_fields, "action": torch.zeros(2, ACTION_DIM)}, batch_size=[2])
    net, actor, _, policy_kwargs = _build(ckpt["method"], example, ckpt["build"], ckpt["context_length"], ckpt["seed"])
    net.load_state_dict(ckpt["state_dict"])
    net.eval()
    ret = ckpt["target_return"] if target_return is None else float(target_return)
    if not math.isfinite(ret):
        raise ValueError(f"target return {ret} is not finite")
    keys = [("observation", m) for m in ckpt["layout"]]
    if ckpt.get("observation_stats") or ckpt.get("action_stats"):
        actor = ObservationNormalizer(actor, ckpt.get("observation_stats") or {}, action_stats=ckpt.get("action_stats"))
    if check_frame(ckpt.get("frame", "world")) == "hole":  # checkpoints before the option: world
        actor = HoleFrameActor(actor)
    return HierarchicalPolicy(actor, context_length=ckpt["context_length"], target_return=ret, observation_keys=keys,
                              record_keys=record_keys, **ckpt["policy"])
