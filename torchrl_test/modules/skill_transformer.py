"""The Tactile Ensemble Skill Transformer: token layout, causal encoder and the TEST TensorDict model.

Each step ``t`` of a context window contributes the tokens of the paper's figure, in order::

    R_t, o^p_t, o^v_t, o^c_t, [pixels_t], z_t, a_t

(reward-to-go, one token per configured modality, skill, action). Tokens are interleaved by
stacking per step and reshaping (``[B, H, T, D] -> [B, H*T, D]``), never by concatenating along
time. The STM and TEPO heads read the hidden state of the ``z_t`` token, which has seen the whole
history up to and including ``z_t`` but not ``a_t``.

Examples:
    >>> import torch
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.modules import TESTModel
    >>> steps = synthetic_trajectories(2, seed=0)
    >>> window = steps[:10].unsqueeze(0)          # one [1, 10] context window
    >>> model = TESTModel.from_example(window, embed_dim=32, num_layers=1, num_heads=2, seed=0)
    >>> out = model(window.copy())
    >>> out["skill_logits"].shape, out["loc"].shape, out["ensemble", "loc"].shape
    (torch.Size([1, 10, 5]), torch.Size([1, 10, 7]), torch.Size([1, 10, 5, 7]))
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import torch
from tensordict import NestedKey, TensorDictBase, is_tensor_collection
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictSequential,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torch.distributions import MultivariateNormal
from torchrl.data import Bounded, Composite
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_test.modules.heads import EnsembleGaussianHead, SkillTransitionHead
from torchrl_test.modules.tokenizers import (
    PixelTokenizer,
    TactileTokenizer,
    VectorTokenizer,
)
from torchrl_test.modules.transformer import CausalTransformer
from torchrl_test.skills import NUM_SKILLS

__all__ = ["SkillTransformer", "TESTModel", "HeadModule", "DEFAULT_MODALITIES", "DISTRIBUTIONS", "resolve_device"]

DEFAULT_MODALITIES = ("proprio", "vision", "tactile", "pixels")
DISTRIBUTIONS = {"normal": IndependentNormal, "tanh_normal": TanhNormal}
#: Standard deviation of the skill and timestep embedding tables at initialisation.
EMBEDDING_INIT_STD = 0.02


def observation_shapes(example: TensorDictBase, modalities: Sequence[str] | None = None,
                       observation_key: NestedKey = "observation", *,
                       candidates: Sequence[str] = DEFAULT_MODALITIES,
                       modality_keys: Mapping[str, NestedKey] | None = None) -> dict[str, tuple[int, ...]]:
    """Per-step feature shape of each modality in ``example`` (batch dims stripped).

    Without ``modalities``: the keys of ``modality_keys`` if given, else those of ``candidates``
    (the cell's names) present under ``observation_key``, else every tensor entry under
    ``observation_key`` (e.g. ``("observation", "position")`` gives a ``"position"`` modality),
    else -- ``observation_key`` is itself a tensor (a flat observation) -- that entry alone. An
    example with none of these is refused with an error listing its entries. Modality ``name``
    is read from ``modality_keys[name]`` (default ``(observation_key, name)``).
    """
    keys = dict(modality_keys or {})
    observations = example.get(observation_key, None)
    if modalities is None:
        if keys:
            modalities = list(keys)
        elif is_tensor_collection(observations):
            modalities = [m for m in candidates if m in observations.keys()]
            if not modalities:
                modalities = [k for k in observations.keys() if not is_tensor_collection(observations.get(k))]
        elif isinstance(observations, torch.Tensor):
            name = observation_key if isinstance(observation_key, str) else "_".join(observation_key)
            modalities, keys = [name], {name: observation_key}
        if not modalities:
            found = sorted(str(k) for k in example.keys(True, True))
            raise ValueError(
                f"cannot infer the observation modalities: the example has no tensor under {observation_key!r} "
                f"(its entries: {found}). Pass observation_key=<the observation entry>, or modalities=[names] "
                "with modality_keys={name: key}, e.g. modalities=['obs'], modality_keys={'obs': 'obs'}"
            )
    shapes = {}
    for name in modalities:
        key = keys.get(name, (observation_key, name))
        value = example.get(key, None)
        if value is None:
            raise KeyError(f"example has no entry {key!r} for modality {name!r} (pass modality_keys={{{name!r}: key}})")
        shapes[name] = tuple(value.shape[example.batch_dims:])
    return shapes


class WindowInputs(NamedTuple):
    """The checked inputs of :class:`SkillTransformer` (:meth:`SkillTransformer.read_window`), as
    ``N`` flat windows of ``H`` steps."""

    lead: torch.Size  #: the input's batch size (``[..., H]``)
    return_to_go: torch.Tensor  #: ``[N, H, 1]``
    observations: dict  #: modality -> ``[N, H, *feature]`` (the dropped modalities left out)
    skill: torch.Tensor  #: ``[N, H]`` int64
    action: torch.Tensor  #: ``[N, H, A]``
    timestep: torch.Tensor  #: ``[N, H]`` int64, clamped to the timestep table
    valid: torch.Tensor | None  #: ``[N, H * tokens_per_step]`` token validity, None without padding


def _checking_inputs(module: nn.Module, *tensors: torch.Tensor) -> bool:
    """Whether ``module`` runs its data-dependent input checks now: ``module.check_inputs`` and
    neither traced by ``torch.compile`` (they would break the graph) nor under ``torch.vmap``."""
    if not getattr(module, "check_inputs", True) or torch.compiler.is_compiling():
        return False
    return not any(torch._C._functorch.is_batchedtensor(t) for t in tensors)


def _outside(skill: torch.Tensor, num_skills: int) -> bool:
    """Whether a (non-empty) tensor of skills holds one outside ``[0, num_skills)``."""
    low, high = torch.aminmax(skill)
    return int(low) < 0 or int(high) >= num_skills


def _mode_network(actor: TensorDictModuleBase):
    """``(network, sample_key, loc_key, default_interaction)`` when ``actor`` is a probabilistic actor
    over one deterministic network and a plain :class:`~torchrl.modules.IndependentNormal`, whose
    deterministic sample is its ``loc`` entry (as :meth:`TESTModel.make_actor
    <torchrl_test.modules.TESTModel.make_actor>` builds it); else None."""
    if not isinstance(actor, ProbabilisticTensorDictSequential) or len(actor.module) != 2:
        return None
    network, last = actor.module
    plain = (last.distribution_class is IndependentNormal and not last.distribution_kwargs
             and not last.return_log_prob and not getattr(last, "safe", False) and last.num_samples is None
             and getattr(last, "_generator", None) is None and getattr(last, "_generator_key", None) is None
             and not actor.return_composite and not actor._forward_hooks and not last._forward_hooks
             and not actor._forward_pre_hooks and not last._forward_pre_hooks
             and list(last.dist_keys) == ["loc", "scale"] and len(last.out_keys) == 1)
    if not plain:
        return None
    return network, last.out_keys[0], last.in_keys[0], last.default_interaction_type


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"`` (or None) -> CUDA when available, else CPU; anything else -> ``torch.device``."""
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _make_tokenizer(name: str, shape: tuple[int, ...], embed_dim: int) -> nn.Module:
    if len(shape) == 1:
        return VectorTokenizer(shape[0], embed_dim)
    if len(shape) == 3:
        return PixelTokenizer(shape, embed_dim)
    if len(shape) == 4:
        return TactileTokenizer(shape, embed_dim)
    raise ValueError(
        f"modality {name!r}: no tokenizer for feature shape {shape} (expected a vector, an image "
        "(C, H, W) or a taxel stack (pads, C, rows, cols))"
    )


class SkillTransformer(TensorDictModuleBase):
    """Tokenizers + causal transformer: writes the hidden state of every ``z_t`` token.

    Reads a ``[..., H]`` TensorDict (``H`` = context length, left-padded windows) and writes
    ``out_key`` with shape ``[..., H, embed_dim]``: every step's ``token`` (:meth:`token_position`)
    of ``forward(tensordict, token="skill")``.

    Args:
        feature_shapes: modality name -> per-step feature shape, e.g.
            ``{"proprio": (17,), "tactile": (2, 4, 9, 7)}``. Vectors get a linear tokenizer,
            ``(C, H, W)`` images a small CNN, ``(pads, C, rows, cols)`` taxel grids the tactile CNN.
        action_dim: action size.

    Keyword Args:
        modalities: the modalities that get a token, in token order (default: the keys of
            ``feature_shapes``). The w/o-TEPO ablation leaves ``"tactile"`` out.
        num_skills: skill vocabulary size.
        embed_dim, num_layers, num_heads, dropout: backbone size.
        context_length: maximum window length ``H``.
        max_timestep: size of the timestep embedding table (larger timesteps are clamped).
        rtg_scale: reward-to-go multiplier before its tokenizer.
        modality_dropout: in training mode, probability of replacing a modality's tokens of a
            window by its learned "missing" token (robustness to failed sensors).
        action_dropout: in training mode, probability of replacing each step's action token by a
            learned "no action" token, so the next action is read from the observations rather
            than copied from the last one (the copycat problem of imitation with a history).
        drop_modalities: modalities replaced by their "missing" token at all times (see also
            :meth:`dropping` and :attr:`dropped_modalities` for run-time dropping). A dropped
            modality need not be present in the input.
        modality_keys: modality -> input key (default ``("observation", name)``).
        return_to_go_key, skill_key, action_key, timestep_key, mask_key: input keys.
            ``mask_key`` (bool, True = real step) is optional in the input; absent means no padding
            (with the default ``"mask"``, TorchRL's ``("collector", "mask")`` is read when present).
        out_key: output key.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> enc = SkillTransformer({"proprio": (4,)}, action_dim=2, embed_dim=16, num_layers=1, num_heads=2)
        >>> td = TensorDict({
        ...     ("observation", "proprio"): torch.randn(3, 5, 4), "return_to_go": torch.zeros(3, 5, 1),
        ...     "skill": torch.zeros(3, 5, dtype=torch.long), "action": torch.zeros(3, 5, 2),
        ...     "timestep": torch.arange(5).expand(3, 5)}, batch_size=[3, 5])
        >>> enc(td)["hidden"].shape
        torch.Size([3, 5, 16])
        >>> enc.token_names
        ('return_to_go', 'proprio', 'skill', 'action')
    """

    def __init__(
        self,
        feature_shapes: Mapping[str, Sequence[int]],
        action_dim: int,
        *,
        modalities: Sequence[str] | None = None,
        num_skills: int = NUM_SKILLS,
        embed_dim: int = 128,
        num_layers: int = 3,
        num_heads: int = 4,
        dropout: float = 0.1,
        context_length: int = 10,
        max_timestep: int = 1024,
        rtg_scale: float = 0.01,
        modality_dropout: float = 0.0,
        action_dropout: float = 0.0,
        drop_modalities: Iterable[str] = (),
        modality_keys: Mapping[str, NestedKey] | None = None,
        return_to_go_key: NestedKey = "return_to_go",
        skill_key: NestedKey = "skill",
        action_key: NestedKey = "action",
        timestep_key: NestedKey = "timestep",
        mask_key: NestedKey = "mask",
        out_key: NestedKey = "hidden",
    ) -> None:
        super().__init__()
        modalities = tuple(feature_shapes) if modalities is None else tuple(modalities)
        unknown = [m for m in modalities if m not in feature_shapes]
        if unknown:
            raise ValueError(f"modalities {unknown} have no entry in feature_shapes {sorted(feature_shapes)}")
        if not 0.0 <= modality_dropout < 1.0:
            raise ValueError(f"modality_dropout must lie in [0, 1), got {modality_dropout}")
        if not 0.0 <= action_dropout < 1.0:
            raise ValueError(f"action_dropout must lie in [0, 1), got {action_dropout}")
        self.modalities = modalities
        self.feature_shapes = {m: tuple(int(s) for s in feature_shapes[m]) for m in modalities}
        self.action_dim = int(action_dim)
        self.num_skills = int(num_skills)
        self.embed_dim = int(embed_dim)
        self.context_length = int(context_length)
        self.max_timestep = int(max_timestep)
        self.modality_dropout = float(modality_dropout)
        self.action_dropout = float(action_dropout)
        self.token_names = ("return_to_go", *modalities, "skill", "action")
        self.tokens_per_step = len(self.token_names)
        self.skill_token = self.tokens_per_step - 2

        keys = dict(modality_keys or {})
        self.modality_keys = {m: keys.get(m, ("observation", m)) for m in modalities}
        self.return_to_go_key = return_to_go_key
        self.skill_key = skill_key
        self.action_key = action_key
        self.timestep_key = timestep_key
        self.mask_key = mask_key
        self.out_key = out_key
        self.in_keys = [return_to_go_key, *self.modality_keys.values(), skill_key, action_key, timestep_key]
        self.out_keys = [out_key]

        self.rtg_tokenizer = VectorTokenizer(1, embed_dim, scale=rtg_scale)
        self.tokenizers = nn.ModuleDict({m: _make_tokenizer(m, self.feature_shapes[m], embed_dim) for m in modalities})
        self.missing_tokens = nn.ParameterDict({m: nn.Parameter(torch.zeros(embed_dim)) for m in modalities})
        self.skill_tokenizer = nn.Embedding(num_skills, embed_dim)
        self.action_tokenizer = VectorTokenizer(self.action_dim, embed_dim)
        if self.action_dropout > 0:  # only then: checkpoints of models without it load as they are
            self.missing_action = nn.Parameter(torch.zeros(embed_dim))
        self.timestep_embedding = nn.Embedding(max_timestep, embed_dim)
        self.token_type = nn.Parameter(torch.zeros(self.tokens_per_step, embed_dim))
        # GPT-2 scale, as the backbone's own tables. At PyTorch's N(0, 1) default the timestep table
        # dwarfs the observation tokens and the model fits each timestep's mean action instead of
        # reading the observations (on the cell's data: pick-x R^2 0.0 against 0.44 at this scale).
        for table in (self.skill_tokenizer, self.timestep_embedding):
            nn.init.normal_(table.weight, std=EMBEDDING_INIT_STD)
        self.backbone = CausalTransformer(
            embed_dim, num_layers, num_heads, dropout, max_tokens=self.context_length * self.tokens_per_step
        )
        self.dropped_modalities = frozenset(drop_modalities)
        #: run the data-dependent input checks (skill range) in eager mode; they are skipped under
        #: ``torch.compile`` (no graph break) and ``torch.vmap`` whatever this says.
        self.check_inputs = True

    @property
    def dropped_modalities(self) -> frozenset[str]:
        """Modalities currently replaced by their learned "missing" token."""
        return self._dropped

    @dropped_modalities.setter
    def dropped_modalities(self, names: Iterable[str]) -> None:
        names = frozenset(names)
        unknown = names - set(self.modalities)
        if unknown:
            raise ValueError(f"cannot drop {sorted(unknown)}: the model has modalities {list(self.modalities)}")
        self._dropped = names

    @contextlib.contextmanager
    def dropping(self, *names: str):
        """Context manager dropping ``names`` (in addition to those already dropped)."""
        previous = self.dropped_modalities
        self.dropped_modalities = previous | set(names)
        try:
            yield self
        finally:
            self.dropped_modalities = previous

    def _get(self, td: TensorDictBase, key: NestedKey, hint: str = "") -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: the input has no entry {key!r}{hint}")
        return value

    def _check(self, x: torch.Tensor, key: NestedKey, lead: torch.Size, feature: tuple[int, ...]) -> None:
        if tuple(x.shape) != (*lead, *feature):
            raise ValueError(
                f"{type(self).__name__}: entry {key!r} has shape {tuple(x.shape)}, expected "
                f"{(*lead, *feature)} (batch {tuple(lead)} x features {feature})"
            )

    def token_position(self, token: str) -> int:
        """Position of ``token`` within a step: a name of :attr:`token_names`, or ``"observation"``
        (the last modality token, the last one before the step's skill token)."""
        name = self.modalities[-1] if token == "observation" and self.modalities else token
        if name not in self.token_names:
            raise ValueError(f"unknown token {token!r}: expected 'observation' or one of {self.token_names}")
        return self.token_names.index(name)

    def _check_skills(self, skill: torch.Tensor) -> None:
        if skill.numel() and _outside(skill, self.num_skills):
            raise ValueError(f"{type(self).__name__}: entry {self.skill_key!r} holds skills outside [0, {self.num_skills})")

    def validate(self, tensordict: TensorDictBase) -> None:
        """The data-dependent input check of :meth:`forward` (every skill within ``[0, num_skills)``),
        which a forward traced by ``torch.compile`` skips: run it eagerly before a compiled call
        (:meth:`~torchrl_test.objectives.common.SequenceLossBase.validate` does)."""
        skill = tensordict.get(self.skill_key, None)
        if skill is not None:
            self._check_skills(skill)

    def read_window(self, tensordict: TensorDictBase) -> WindowInputs:
        """The inputs of a ``[..., H]`` window, checked (keys, shapes, skill range) and flattened
        to ``[N, H]`` windows (:class:`WindowInputs`); a dropped modality need not be present."""
        lead = tensordict.batch_size
        if len(lead) == 0:
            raise ValueError(f"{type(self).__name__} needs a TensorDict with a time dimension, got batch_size []")
        horizon = lead[-1]
        if horizon > self.context_length:
            raise ValueError(f"context of {horizon} steps exceeds context_length={self.context_length}")
        flat = torch.Size([lead[:-1].numel(), horizon])

        rtg = self._get(tensordict, self.return_to_go_key)
        if rtg.shape == lead:
            rtg = rtg.unsqueeze(-1)
        self._check(rtg, self.return_to_go_key, lead, (1,))
        observations = {}
        for name in self.modalities:
            if name in self._dropped:
                continue
            key = self.modality_keys[name]
            x = self._get(tensordict, key, hint=f" (modality {name!r}; drop it with drop_modalities=[{name!r}])")
            self._check(x, key, lead, self.feature_shapes[name])
            observations[name] = x.reshape(*flat, *self.feature_shapes[name])

        skill = self._get(tensordict, self.skill_key)
        self._check(skill, self.skill_key, lead, ())
        if _checking_inputs(self, skill):
            self._check_skills(skill)
        action = self._get(tensordict, self.action_key)
        self._check(action, self.action_key, lead, (self.action_dim,))

        timestep = self._get(tensordict, self.timestep_key)
        if timestep.shape != lead and timestep.shape == (*lead, 1):
            timestep = timestep.squeeze(-1)
        self._check(timestep, self.timestep_key, lead, ())

        mask = tensordict.get(self.mask_key, None)
        if mask is None and self.mask_key == "mask":  # TorchRL's SliceSampler(pad_output=True) writes this one
            mask = tensordict.get(("collector", "mask"), None)
        valid = None
        if mask is not None:
            if mask.shape == (*lead, 1):
                mask = mask.squeeze(-1)
            self._check(mask, self.mask_key, lead, ())
            # A window without padding needs no mask (plain causal attention). Traced by
            # torch.compile or under vmap that test would break the graph: the mask is always built.
            if (torch.compiler.is_compiling() or torch._C._functorch.is_batchedtensor(mask)
                    or not bool(mask.all())):
                valid = mask.reshape(flat).bool().repeat_interleave(self.tokens_per_step, dim=-1)
        return WindowInputs(lead, rtg.reshape(*flat, 1), observations, skill.reshape(flat).long(),
                            action.reshape(*flat, self.action_dim),
                            timestep.reshape(flat).long().clamp(0, self.max_timestep - 1), valid)

    def forward(self, tensordict: TensorDictBase, *, token: str = "skill") -> TensorDictBase:
        position = self.skill_token if token == "skill" else self.token_position(token)  # the token read out
        inputs = self.read_window(tensordict)
        flat, dim = inputs.skill.shape, self.embed_dim
        tokens = [self.rtg_tokenizer(inputs.return_to_go)]
        drop_windows = None
        if self.training and self.modality_dropout > 0:
            drop_windows = torch.rand(len(self.modalities), flat[0], 1, 1, device=tokens[0].device)
            drop_windows = drop_windows < self.modality_dropout
        for i, name in enumerate(self.modalities):
            if name in self._dropped:
                tokens.append(self.missing_tokens[name].expand(*flat, dim))
                continue
            token = self.tokenizers[name](inputs.observations[name])
            if drop_windows is not None:
                token = torch.where(drop_windows[i], self.missing_tokens[name], token)
            tokens.append(token)
        tokens.append(self.skill_tokenizer(inputs.skill))
        action_tokens = self.action_tokenizer(inputs.action)
        if self.training and self.action_dropout > 0:
            dropped = torch.rand(*flat, 1, device=action_tokens.device) < self.action_dropout
            action_tokens = torch.where(dropped, self.missing_action, action_tokens)
        tokens.append(action_tokens)

        per_step = torch.stack(tokens, dim=-2)  # [B, H, T, D]: stack, then reshape (never concat)
        per_step = per_step + self.timestep_embedding(inputs.timestep).unsqueeze(-2) + self.token_type
        sequence = per_step.reshape(flat[0], flat[1] * self.tokens_per_step, dim)
        rows = torch.arange(flat[1], device=sequence.device) * self.tokens_per_step + position
        hidden = self.backbone(sequence, inputs.valid, rows)  # only these tokens are read out
        tensordict.set(self.out_key, hidden.reshape(*inputs.lead, dim))
        return tensordict


class HeadModule(TensorDictModuleBase):
    """A head reading ``in_keys`` and writing its outputs to ``out_keys`` with ``TensorDict.set``.

    Behaves like :class:`~tensordict.nn.TensorDictModule` for a module returning tensors, minus
    the generic output conversion that costs about 0.1 ms per key (it matters for the
    single-step decision latency).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> head = HeadModule(torch.nn.Linear(3, 2), in_keys=["h"], out_keys=["y"])
        >>> head(TensorDict(h=torch.zeros(4, 3), batch_size=[4]))["y"].shape
        torch.Size([4, 2])
    """

    def __init__(self, module: nn.Module, in_keys: Sequence[NestedKey], out_keys: Sequence[NestedKey]) -> None:
        super().__init__()
        self.module = module
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"{type(self.module).__name__}: the input has no entry {key!r}")
            inputs.append(value)
        outputs = self.module(*inputs)
        if isinstance(outputs, torch.Tensor):
            outputs = (outputs,)
        for key, value in zip(self.out_keys, outputs, strict=True):
            tensordict.set(key, value)
        return tensordict


class TESTModel(TensorDictSequential):
    """The TEST model: :class:`SkillTransformer` followed by the STM and TEPO heads.

    A :class:`~tensordict.nn.TensorDictSequential` of three modules. Reads the encoder's keys and
    writes (defaults):

    - ``"hidden"`` ``[..., H, D]``: the encoder output at the ``z_t`` tokens;
    - ``"skill_logits"`` ``[..., H, num_skills]``: STM logits of the next skill;
    - ``"loc"`` and ``"scale"`` (or ``"scale_tril"`` with full covariance) ``[..., H, A]``: the
      ensemble's Gaussian; ``("ensemble", "loc" | "scale" | "scale_tril")`` ``[..., H, K, A]``:
      the members'; ``"action_uncertainty"`` ``[..., H, A]``: the spread of the members' means.

    Build it with :meth:`from_example` (sizes inferred from a batch) and get TorchRL actors from
    :meth:`make_actor`.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> window = synthetic_trajectories(1, seed=0)[:6].unsqueeze(0)
        >>> model = TESTModel.from_example(window, embed_dim=16, num_layers=1, num_heads=2, seed=0)
        >>> actor = model.make_actor()
        >>> actor.get_dist(window.copy()).batch_shape
        torch.Size([1, 6])
        >>> model.encoder.modalities
        ('proprio', 'vision', 'tactile')
    """

    def __init__(
        self,
        encoder: SkillTransformer,
        stm_head: nn.Module,
        tepo_head: EnsembleGaussianHead,
        *,
        skill_logits_key: NestedKey = "skill_logits",
        loc_key: NestedKey = "loc",
        scale_key: NestedKey = "scale",
        ensemble_key: str = "ensemble",
        uncertainty_key: NestedKey = "action_uncertainty",
    ) -> None:
        scale_name = "scale" if tepo_head.covariance == "diag" else "scale_tril"
        if tepo_head.covariance == "full" and scale_key == "scale":
            scale_key = "scale_tril"
        ensemble_loc_key, ensemble_scale_key = (ensemble_key, "loc"), (ensemble_key, scale_name)
        stm = HeadModule(stm_head, in_keys=[encoder.out_key], out_keys=[skill_logits_key])
        tepo = HeadModule(
            tepo_head,
            in_keys=[encoder.out_key, encoder.skill_key],
            out_keys=[loc_key, scale_key, ensemble_loc_key, ensemble_scale_key, uncertainty_key],
        )
        super().__init__(encoder, stm, tepo)
        self.covariance = tepo_head.covariance
        self.loc_key, self.scale_key = loc_key, scale_key
        self.ensemble_loc_key, self.ensemble_scale_key = ensemble_loc_key, ensemble_scale_key
        self.skill_logits_key = skill_logits_key
        self.uncertainty_key = uncertainty_key

    @property
    def encoder(self) -> SkillTransformer:
        """The :class:`SkillTransformer`."""
        return self.module[0]

    @property
    def stm(self) -> HeadModule:
        """The STM head as a TensorDictModule (reads the hidden state, writes skill logits)."""
        return self.module[1]

    @property
    def tepo(self) -> HeadModule:
        """The TEPO ensemble head as a TensorDictModule."""
        return self.module[2]

    @classmethod
    def from_example(
        cls,
        example: TensorDictBase,
        *,
        modalities: Sequence[str] | None = None,
        observation_key: str = "observation",
        ensemble_size: int = 5,
        covariance: str = "diag",
        min_scale: float = 1e-3,
        skill_heads: bool = False,
        seed: int | None = None,
        device: str | torch.device | None = "cpu",
        **encoder_kwargs,
    ) -> TESTModel:
        """Build a model whose feature sizes are read from ``example``.

        ``example`` is any TensorDict in the batch schema (a flat ``[N]`` dataset slice or a
        ``[B, H]`` window batch): the feature shape of each modality is the shape of
        ``example[observation_key, name]`` after its batch dimensions, the action size that of
        ``example[action_key]``. ``modalities`` defaults to every known modality
        (``proprio``, ``vision``, ``tactile``, ``pixels``) present in ``example``. Remaining
        keyword arguments go to :class:`SkillTransformer`. On data without the cell's modality
        names the modalities are every tensor under ``observation_key`` (or that entry itself
        when it is a tensor); pass ``modalities=`` with ``modality_keys=`` for other layouts
        (see :func:`observation_shapes`: an example it cannot read is refused, never silently
        modeled without observations). The same ``seed`` gives the same
        weights. ``skill_heads`` gives every skill its own TEPO output layer
        (:class:`~torchrl_test.modules.heads.EnsembleGaussianHead`). ``device="auto"`` picks CUDA when available.
        """
        modality_keys = encoder_kwargs.pop("modality_keys", None)
        feature_shapes = observation_shapes(example, modalities, observation_key, modality_keys=modality_keys)
        modalities = list(feature_shapes)
        if modality_keys is None and isinstance(example.get(observation_key, None), torch.Tensor):
            modality_keys = {modalities[0]: observation_key}  # a flat observation entry
        keys = dict(modality_keys or {})
        encoder_kwargs["modality_keys"] = {m: keys.get(m, (observation_key, m)) for m in modalities}
        action_key = encoder_kwargs.get("action_key", "action")
        action_dim = example.get(action_key).shape[-1]
        fork = torch.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext()
        with fork:
            if seed is not None:
                torch.manual_seed(seed)
            encoder = SkillTransformer(feature_shapes, action_dim, modalities=modalities, **encoder_kwargs)
            stm = SkillTransitionHead(encoder.embed_dim, encoder.num_skills)
            tepo = EnsembleGaussianHead(
                encoder.embed_dim,
                action_dim,
                encoder.num_skills,
                ensemble_size=ensemble_size,
                covariance=covariance,
                min_scale=min_scale,
                skill_heads=skill_heads,
            )
            model = cls(encoder, stm, tepo)
        return model.to(resolve_device(device))

    def make_actor(
        self,
        distribution: str = "normal",
        *,
        ensemble: bool = False,
        action_key: NestedKey = "action",
        return_log_prob: bool = False,
        spec=None,
    ) -> ProbabilisticActor:
        """A :class:`~torchrl.modules.ProbabilisticActor` over this model.

        Args:
            distribution: ``"normal"`` (:class:`~torchrl.modules.IndependentNormal`) or
                ``"tanh_normal"`` (:class:`~torchrl.modules.TanhNormal`, bounded to [-1, 1]); with
                full covariance the distribution is a
                :class:`~torch.distributions.MultivariateNormal`.
            ensemble: build the distribution over the members (batch shape ``[..., H, K]``, as
                :class:`~torchrl_test.objectives.TEPOLoss` uses to train each member) instead
                of the ensemble's moment-matched Gaussian (the acting policy).
            action_key: where the actor writes its sample.
            return_log_prob: also write the sample's log-probability.
            spec: the action spec (TorchRL's ``ProbabilisticActor(spec=...)``): losses read their
                ``"auto"`` target entropy from it and rollouts can project onto it. A bounded spec
                with ``"tanh_normal"`` also sets the distribution's ``low``/``high``.

        The default interaction type is deterministic (the distribution's mode); use
        :func:`torchrl.envs.utils.set_exploration_type` to sample.
        """
        scale_name = "scale" if self.covariance == "diag" else "scale_tril"
        loc_key = self.ensemble_loc_key if ensemble else self.loc_key
        scale_key = self.ensemble_scale_key if ensemble else self.scale_key
        if self.covariance == "full":
            distribution_class = MultivariateNormal
        elif distribution in DISTRIBUTIONS:
            distribution_class = DISTRIBUTIONS[distribution]
        else:
            raise ValueError(f"distribution must be one of {sorted(DISTRIBUTIONS)}, got {distribution!r}")
        distribution_kwargs = {}
        leaf = spec[action_key] if isinstance(spec, Composite) and action_key in spec.keys(True, True) else spec
        if distribution_class is TanhNormal and isinstance(leaf, Bounded):
            distribution_kwargs = {"low": leaf.space.low, "high": leaf.space.high}
        if leaf is not None and leaf.shape and leaf.shape[-1] != self.encoder.action_dim:
            raise ValueError(f"make_actor: the spec's action shape {tuple(leaf.shape)} does not match the "
                             f"model's action_dim={self.encoder.action_dim}")
        return ProbabilisticActor(
            module=self,
            in_keys={"loc": loc_key, scale_name: scale_key},
            out_keys=[action_key],
            spec=spec,
            distribution_class=distribution_class,
            distribution_kwargs=distribution_kwargs or None,
            return_log_prob=return_log_prob,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )

    def embeddings(self, tensordict: TensorDictBase, token: str = "observation") -> torch.Tensor:
        """The encoder's per-step output ``[..., H, D]`` at ``token`` (``tensordict`` is left as it is).

        ``"observation"``: the step's last observation token, whose causal context holds the step's
        reward-to-go and observations and the earlier steps' tokens (their skills and actions
        included) but not the step's skill token: it does not read the current step's label.
        ``"skill"``: the skill token ``z_t`` the STM and TEPO heads read (``"hidden"``), which reads
        it. Any other name of :attr:`SkillTransformer.token_names` works too.
        """
        return self.encoder(tensordict.copy(), token=token).get(self.encoder.out_key)

    def skill_network(self) -> TensorDictSequential:
        """The encoder followed by the STM head only (what :class:`~torchrl_test.objectives.STMLoss` needs)."""
        return TensorDictSequential(self.encoder, self.stm)
