"""The paper's learned baselines as TensorDict modules: BC+GSA and LSTM+GMM.

Both read ``[..., H]`` context windows in the dataset schema (as the TEST model does), so the
same window sampler trains them and the same :class:`~torchrl_test.modules.HierarchicalPolicy`
drives them in the cell. Neither reads skills: they act over the whole horizon.

- :class:`GSAPolicyNet` (BC+GSA, Akrour et al. 2018): an unsupervised state abstraction (k-means
  over standardized observation features, fitted once with :meth:`GSAPolicyNet.fit_abstraction`)
  and one Gaussian behaviour-cloning policy per abstract state; each step is acted on by the
  policy of its abstract state.
- :class:`LSTMGMMNet` (robomimic's BC-RNN-GMM): per-modality encoders, a 2-layer LSTM over the
  window (sequence length 10) and a 5-mode Gaussian-mixture action head; :class:`GMM` is its
  distribution, whose deterministic sample is the mean of the most likely mode (robomimic's
  low-noise evaluation).

Examples:
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> window = synthetic_trajectories(1, seed=0)[:6].unsqueeze(0)
    >>> net = LSTMGMMNet.from_example(window, hidden_size=16)
    >>> net.make_actor()(window.copy())["action"].shape
    torch.Size([1, 6, 7])
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from torch import distributions as D
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor

from torchrl_test.modules.skill_transformer import observation_shapes as _observation_shapes

__all__ = ["GMM", "GSAPolicyNet", "LSTMGMMNet", "observation_shapes"]

DEFAULT_MODALITIES = ("proprio", "vision", "tactile")


def observation_shapes(example: TensorDictBase, modalities: Sequence[str] | None = None,
                       observation_key: str = "observation") -> dict[str, tuple[int, ...]]:
    """Per-step feature shape of each modality present in ``example`` (batch dims stripped); the
    baselines default to :data:`DEFAULT_MODALITIES` (no pixels)."""
    return _observation_shapes(example, modalities, observation_key, candidates=DEFAULT_MODALITIES)


def _flat_features(td: TensorDictBase, keys: Mapping[str, NestedKey], shapes: Mapping[str, tuple]) -> torch.Tensor:
    lead = td.batch_size
    parts = []
    for name, key in keys.items():
        x = td.get(key, None)
        if x is None:
            raise KeyError(f"the input has no entry {key!r} (modality {name!r})")
        if tuple(x.shape[len(lead):]) != tuple(shapes[name]):
            raise ValueError(f"entry {key!r} has feature shape {tuple(x.shape[len(lead):])}, "
                             f"the network was built for {tuple(shapes[name])}")
        parts.append(x.reshape(*lead, -1).float())
    return torch.cat(parts, -1)


def _seeded(seed):
    return torch.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext()


class GSAPolicyNet(TensorDictModuleBase):
    """BC+GSA: k-means abstract states and one Gaussian BC policy per abstract state.

    Args:
        feature_shapes: modality -> per-step shape (policy inputs, flattened and concatenated).
        action_dim: action size.

    Keyword Args:
        num_clusters: abstract states (default 5, the number of skills).
        cluster_modalities: modalities the abstraction clusters on (default proprio and vision:
            the pose of the tool and the parts).
        hidden: width of each policy's two hidden layers.
        min_scale: lower bound of the action standard deviation.
        observation_key: root of the modality entries.
        loc_key, scale_key, abstract_key: output keys.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> steps = synthetic_trajectories(2, seed=0)
        >>> net = GSAPolicyNet.from_example(steps, hidden=16, seed=0)
        >>> net.fit_abstraction(steps, seed=0)
        >>> out = net(steps[:4].copy())
        >>> out["loc"].shape, out["abstract_state"].shape
        (torch.Size([4, 7]), torch.Size([4]))
    """

    def __init__(self, feature_shapes: Mapping[str, Sequence[int]], action_dim: int, *, num_clusters: int = 5,
                 cluster_modalities: Sequence[str] = ("proprio", "vision"), hidden: int = 128,
                 min_scale: float = 1e-3, observation_key: str = "observation", loc_key: NestedKey = "loc",
                 scale_key: NestedKey = "scale", abstract_key: NestedKey = "abstract_state") -> None:
        super().__init__()
        self.feature_shapes = {m: tuple(int(s) for s in v) for m, v in feature_shapes.items()}
        cluster_modalities = [m for m in cluster_modalities if m in self.feature_shapes]
        if not cluster_modalities:
            raise ValueError(f"none of the cluster modalities is among {sorted(self.feature_shapes)}")
        self.cluster_modalities = tuple(cluster_modalities)
        self.modality_keys = {m: (observation_key, m) for m in self.feature_shapes}
        self.action_dim, self.num_clusters, self.min_scale = int(action_dim), int(num_clusters), float(min_scale)
        in_dim = sum(math.prod(s) for s in self.feature_shapes.values())
        cluster_dim = sum(math.prod(self.feature_shapes[m]) for m in self.cluster_modalities)
        self.register_buffer("input_mean", torch.zeros(in_dim))
        self.register_buffer("input_std", torch.ones(in_dim))
        self.register_buffer("cluster_mean", torch.zeros(cluster_dim))
        self.register_buffer("cluster_std", torch.ones(cluster_dim))
        self.register_buffer("centers", torch.zeros(self.num_clusters, cluster_dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        self.policies = nn.ModuleList(
            nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                          nn.Linear(hidden, 2 * self.action_dim))
            for _ in range(self.num_clusters)
        )
        self.loc_key, self.scale_key, self.abstract_key = loc_key, scale_key, abstract_key
        self.in_keys = list(self.modality_keys.values())
        self.out_keys = [loc_key, scale_key, abstract_key]

    @classmethod
    def from_example(cls, example: TensorDictBase, *, modalities: Sequence[str] | None = None,
                     action_key: NestedKey = "action", seed: int | None = None, **kwargs) -> GSAPolicyNet:
        """Sizes read from ``example`` (flat steps or windows); ``seed`` fixes the weights."""
        shapes = observation_shapes(example, modalities)
        with _seeded(seed):
            if seed is not None:
                torch.manual_seed(seed)
            return cls(shapes, example.get(action_key).shape[-1], **kwargs)

    def _cluster_features(self, td: TensorDictBase) -> torch.Tensor:
        keys = {m: self.modality_keys[m] for m in self.cluster_modalities}
        return _flat_features(td, keys, self.feature_shapes)

    @torch.no_grad()
    def fit_abstraction(self, steps: TensorDictBase, *, seed: int = 0, max_points: int = 20000) -> None:
        """Fit the feature normalization and the k-means abstraction on flat ``[N]`` dataset steps."""
        from sklearn.cluster import KMeans

        if steps.batch_dims != 1:
            raise ValueError(f"fit_abstraction needs flat [N] steps, got batch size {tuple(steps.batch_size)}")
        if steps.shape[0] < self.num_clusters:
            raise ValueError(f"{steps.shape[0]} steps cannot make {self.num_clusters} abstract states")
        gen = torch.Generator().manual_seed(seed)
        index = torch.randperm(steps.shape[0], generator=gen)[:max_points]
        sub = steps[index]
        x = _flat_features(sub, self.modality_keys, self.feature_shapes)
        self.input_mean.copy_(x.mean(0))
        self.input_std.copy_(x.std(0).clamp_min(1e-4))
        c = self._cluster_features(sub)
        self.cluster_mean.copy_(c.mean(0))
        self.cluster_std.copy_(c.std(0).clamp_min(1e-4))
        c = ((c - self.cluster_mean) / self.cluster_std).numpy()
        km = KMeans(self.num_clusters, n_init=4, random_state=seed).fit(c)
        self.centers.copy_(torch.as_tensor(km.cluster_centers_, dtype=torch.float32))
        self.fitted.fill_(True)

    def validate(self, td: TensorDictBase | None = None) -> None:
        """Refuse a network whose abstraction is not fitted (the data-dependent check of
        :meth:`abstract_state`, which a forward traced by ``torch.compile`` skips)."""
        if not bool(self.fitted):
            raise RuntimeError("GSAPolicyNet: call fit_abstraction(steps) before using the network")

    def abstract_state(self, td: TensorDictBase) -> torch.Tensor:
        """Index of the nearest k-means centre of each step (int64, shape ``td.batch_size``)."""
        if not torch.compiler.is_compiling():  # a compiled call is checked beforehand (validate)
            self.validate(td)
        c = (self._cluster_features(td) - self.cluster_mean) / self.cluster_std
        dist = ((c.unsqueeze(-2) - self.centers) ** 2).sum(-1)
        return dist.argmin(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cluster = self.abstract_state(tensordict)
        x = (_flat_features(tensordict, self.modality_keys, self.feature_shapes) - self.input_mean) / self.input_std
        outs = torch.stack([policy(x) for policy in self.policies], dim=-2)  # [..., K, 2A]
        index = cluster[..., None, None].expand(*cluster.shape, 1, outs.shape[-1])
        out = outs.gather(-2, index).squeeze(-2)
        loc, scale = out.chunk(2, -1)
        tensordict.set(self.loc_key, loc)
        tensordict.set(self.scale_key, nn.functional.softplus(scale) + self.min_scale)
        tensordict.set(self.abstract_key, cluster)
        return tensordict

    def make_actor(self, action_key: NestedKey = "action") -> ProbabilisticActor:
        """A deterministic-by-default Gaussian actor (mode = the mean of the abstract state's policy)."""
        return ProbabilisticActor(self, in_keys={"loc": self.loc_key, "scale": self.scale_key}, out_keys=[action_key],
                                  distribution_class=IndependentNormal,
                                  default_interaction_type=InteractionType.DETERMINISTIC)


class GMM(D.MixtureSameFamily):
    """A mixture of diagonal Gaussians over the last dimension (``logits [..., M]``, ``loc/scale [..., M, A]``).

    Its :attr:`deterministic_sample` (TorchRL's mode) is the mean of the most likely component.

    Examples:
        >>> import torch
        >>> d = GMM(torch.tensor([0.0, 2.0]), torch.tensor([[1.0], [-1.0]]), torch.ones(2, 1))
        >>> d.deterministic_sample.tolist(), d.log_prob(torch.zeros(1)).shape
        ([-1.0], torch.Size([]))
    """

    def __init__(self, logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__(D.Categorical(logits=logits), D.Independent(D.Normal(loc, scale), 1), validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        best = self.mixture_distribution.logits.argmax(-1)
        loc = self.component_distribution.base_dist.loc
        index = best[..., None, None].expand(*best.shape, 1, loc.shape[-1])
        return loc.gather(-2, index).squeeze(-2)


class LSTMGMMNet(TensorDictModuleBase):
    """robomimic-style BC-RNN-GMM: modality encoders, a multi-layer LSTM and a Gaussian-mixture head.

    Reads ``[..., H]`` windows (left padding, marked by ``mask`` False, is zeroed before the LSTM)
    and writes ``(gmm_key, "logits" | "loc" | "scale")`` with shapes ``[..., H, M]`` and
    ``[..., H, M, A]``.

    Args:
        feature_shapes: modality -> per-step shape.
        action_dim: action size.

    Keyword Args:
        hidden_size: LSTM width (robomimic: 400; smaller here for CPU).
        num_layers: LSTM layers (2).
        num_modes: mixture components (5).
        min_scale: lower bound of each component's standard deviation, in the units of the actions
            it is trained on (:func:`~torchrl_test.methods.train_method` standardizes them).
            With robomimic's tiny floor the mixture's likelihood is maximized by modes collapsed
            onto the dataset's exact action values, and the mean of the most likely mode acts
            badly: in the cell a floor of 0.001 assembles no leg, 0.1 most.
        observation_key, mask_key, gmm_key: keys.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> window = synthetic_trajectories(1, seed=0)[:10].unsqueeze(0)
        >>> net = LSTMGMMNet.from_example(window, hidden_size=16, seed=0)
        >>> net(window.copy())["gmm", "loc"].shape
        torch.Size([1, 10, 5, 7])
    """

    def __init__(self, feature_shapes: Mapping[str, Sequence[int]], action_dim: int, *, hidden_size: int = 128,
                 num_layers: int = 2, num_modes: int = 5, min_scale: float = 0.1, observation_key: str = "observation",
                 mask_key: NestedKey = "mask", gmm_key: str = "gmm") -> None:
        super().__init__()
        self.feature_shapes = {m: tuple(int(s) for s in v) for m, v in feature_shapes.items()}
        self.modality_keys = {m: (observation_key, m) for m in self.feature_shapes}
        self.action_dim, self.num_modes, self.min_scale = int(action_dim), int(num_modes), float(min_scale)
        self.encoders = nn.ModuleDict({m: nn.Sequential(nn.Linear(math.prod(s), hidden_size), nn.GELU())
                                       for m, s in self.feature_shapes.items()})
        self.lstm = nn.LSTM(hidden_size * len(self.feature_shapes), hidden_size, num_layers=num_layers, batch_first=True)
        self.head = nn.Linear(hidden_size, num_modes * (1 + 2 * self.action_dim))
        self.mask_key, self.gmm_key = mask_key, gmm_key
        self.in_keys = list(self.modality_keys.values())
        self.out_keys = [(gmm_key, "logits"), (gmm_key, "loc"), (gmm_key, "scale")]

    @classmethod
    def from_example(cls, example: TensorDictBase, *, modalities: Sequence[str] | None = None,
                     action_key: NestedKey = "action", seed: int | None = None, **kwargs) -> LSTMGMMNet:
        """Sizes read from ``example``; ``seed`` fixes the weights."""
        shapes = observation_shapes(example, modalities)
        with _seeded(seed):
            if seed is not None:
                torch.manual_seed(seed)
            return cls(shapes, example.get(action_key).shape[-1], **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.batch_size
        if len(lead) == 0:
            raise ValueError("LSTMGMMNet needs a TensorDict with a time dimension, got batch_size []")
        flat = torch.Size([lead[:-1].numel(), lead[-1]])
        feats = []
        for name, key in self.modality_keys.items():
            x = tensordict.get(key, None)
            if x is None:
                raise KeyError(f"LSTMGMMNet: the input has no entry {key!r}")
            if tuple(x.shape[len(lead):]) != self.feature_shapes[name]:
                raise ValueError(f"entry {key!r} has feature shape {tuple(x.shape[len(lead):])}, "
                                 f"the network was built for {self.feature_shapes[name]}")
            feats.append(self.encoders[name](x.reshape(*flat, -1).float()))
        x = torch.cat(feats, -1)
        mask = tensordict.get(self.mask_key, None)
        if mask is not None:
            x = x * mask.reshape(*flat, 1).to(x.dtype)
        h, _ = self.lstm(x)
        out = self.head(h).reshape(*lead, self.num_modes, 1 + 2 * self.action_dim)
        logits = out[..., 0]
        loc = out[..., 1:1 + self.action_dim]
        scale = nn.functional.softplus(out[..., 1 + self.action_dim:]) + self.min_scale
        tensordict.set((self.gmm_key, "logits"), logits)
        tensordict.set((self.gmm_key, "loc"), loc)
        tensordict.set((self.gmm_key, "scale"), scale)
        return tensordict

    def make_actor(self, action_key: NestedKey = "action") -> ProbabilisticActor:
        """A :class:`GMM` actor, deterministic by default (mean of the most likely mode)."""
        g = self.gmm_key
        return ProbabilisticActor(self, in_keys={"logits": (g, "logits"), "loc": (g, "loc"), "scale": (g, "scale")},
                                  out_keys=[action_key], distribution_class=GMM,
                                  default_interaction_type=InteractionType.DETERMINISTIC)
