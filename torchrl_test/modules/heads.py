"""Output heads of the skill transformer: the STM's skill logits and TEPO's Gaussian ensemble.

Both are plain :class:`torch.nn.Module` s reading the hidden state of the skill token; wrap them in
a :class:`tensordict.nn.TensorDictModule` (as :class:`~torchrl_test.modules.TESTModel` does) to
read and write TensorDict keys.

Examples:
    >>> import torch
    >>> from torchrl_test.modules.heads import EnsembleGaussianHead
    >>> head = EnsembleGaussianHead(32, action_dim=7, num_skills=5, ensemble_size=3)
    >>> loc, scale, ens_loc, ens_scale, spread = head(torch.randn(4, 10, 32), torch.zeros(4, 10, dtype=torch.long))
    >>> loc.shape, ens_loc.shape
    (torch.Size([4, 10, 7]), torch.Size([4, 10, 3, 7]))
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SkillTransitionHead", "EnsembleGaussianHead", "COVARIANCES"]

COVARIANCES = ("diag", "full")


class SkillTransitionHead(nn.Module):
    """The STM head: logits ``l_theta(z, c)`` of ``p(z' | z, c) = Categorical(l_theta)``.

    Args:
        embed_dim: size of the hidden state it reads.
        num_skills: number of skills (logit size).
        hidden_dim: width of the hidden layer (defaults to ``embed_dim``).

    Examples:
        >>> import torch
        >>> SkillTransitionHead(16, 5)(torch.randn(2, 3, 16)).shape
        torch.Size([2, 3, 5])
    """

    def __init__(self, embed_dim: int, num_skills: int, *, hidden_dim: int | None = None) -> None:
        super().__init__()
        hidden_dim = hidden_dim or embed_dim
        self.net = nn.Sequential(nn.Linear(embed_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, num_skills))

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.net(hidden)


class _EnsembleLinear(nn.Module):
    """``K`` independent linear layers applied at once: ``[..., K, i] -> [..., K, o]``."""

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(ensemble_size, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...ki,kio->...ko", x, self.weight) + self.bias


class EnsembleGaussianHead(nn.Module):
    """TEPO's policy head: ``K`` Gaussian heads ``pi_k(a | c, z)``, their mean and their spread.

    Each member reads the hidden state of the skill token concatenated with an embedding of the
    current skill ``z`` (the policy is skill-conditioned). The ensemble acts through the moment-
    matched Gaussian of the members: ``loc = mean_k loc_k`` and covariance
    ``mean_k Sigma_k + Cov_k[loc_k]``; ``uncertainty`` is the standard deviation of the members'
    means (``[..., action_dim]``, zero for ``K = 1``).

    Args:
        embed_dim: size of the hidden state.
        action_dim: action size.
        num_skills: number of skills (for the skill embedding).
        ensemble_size: ``K``.
        hidden_dim: width of each member's hidden layer (defaults to ``embed_dim``).
        covariance: ``"diag"`` (outputs standard deviations) or ``"full"`` (lower-triangular
            Cholesky factors ``[..., action_dim, action_dim]``).
        min_scale: lower bound of every standard deviation / Cholesky diagonal.
        init_scale: standard deviation at initialisation.
        skill_embed_dim: size of the skill embedding (``0`` disables skill conditioning).
        skill_heads: give every skill its own output layer (the paper's set of intra-skill
            policies ``pi(a | c, z)`` on a shared trunk): the members' hidden layer is shared,
            the layer that maps it to the action distribution is chosen by ``z``. A skill
            embedding alone lets the skills' data pull one output layer in different directions:
            on the cell's reach, a shared layer conditioned by a one-hot skill completed 0 of
            10 reaches where per-skill output layers completed 6.

    ``forward(hidden, skill)`` returns ``(loc, scale, member_loc, member_scale, uncertainty)``
    with member tensors carrying the ensemble dimension before the action dimension(s).

    Examples:
        >>> import torch
        >>> head = EnsembleGaussianHead(16, 3, 5, ensemble_size=2, covariance="full")
        >>> out = head(torch.randn(4, 16), torch.zeros(4, dtype=torch.long))
        >>> [tuple(t.shape) for t in out]
        [(4, 3), (4, 3, 3), (4, 2, 3), (4, 2, 3, 3), (4, 3)]
    """

    def __init__(
        self,
        embed_dim: int,
        action_dim: int,
        num_skills: int,
        *,
        ensemble_size: int = 5,
        hidden_dim: int | None = None,
        covariance: str = "diag",
        min_scale: float = 1e-3,
        init_scale: float = 0.5,
        skill_embed_dim: int = 16,
        skill_heads: bool = False,
    ) -> None:
        super().__init__()
        if covariance not in COVARIANCES:
            raise ValueError(f"covariance must be one of {COVARIANCES}, got {covariance!r}")
        if ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {ensemble_size}")
        if init_scale <= min_scale:
            raise ValueError(f"init_scale ({init_scale}) must exceed min_scale ({min_scale})")
        self.action_dim = int(action_dim)
        self.ensemble_size = int(ensemble_size)
        self.num_skills = int(num_skills)
        self.skill_heads = bool(skill_heads)
        self.covariance = covariance
        self.min_scale = float(min_scale)
        self.skill_embedding = nn.Embedding(num_skills, skill_embed_dim) if skill_embed_dim else None
        hidden_dim = hidden_dim or embed_dim
        in_features = embed_dim + skill_embed_dim
        self.layer1 = nn.Linear(in_features, self.ensemble_size * hidden_dim)
        n_scale = self.action_dim if covariance == "diag" else self.action_dim * (self.action_dim + 1) // 2
        groups = self.num_skills if self.skill_heads else 1
        self.layer2 = _EnsembleLinear(groups * self.ensemble_size, hidden_dim, self.action_dim + n_scale)
        # softplus(x + bias) + min_scale == init_scale at x == 0
        self.scale_bias = math.log(math.expm1(init_scale - min_scale))
        if covariance == "full":
            rows, cols = torch.tril_indices(self.action_dim, self.action_dim)
            self.register_buffer("_tril_rows", rows, persistent=False)
            self.register_buffer("_tril_cols", cols, persistent=False)

    def _positive(self, x: torch.Tensor) -> torch.Tensor:
        return F.softplus(x + self.scale_bias) + self.min_scale

    def forward(self, hidden: torch.Tensor, skill: torch.Tensor):
        x = hidden
        if self.skill_embedding is not None:
            x = torch.cat([hidden, self.skill_embedding(skill.long())], dim=-1)
        y = F.gelu(self.layer1(x)).unflatten(-1, (self.ensemble_size, -1))
        if self.skill_heads:  # each sample through its skill's K output layers
            # index_select, not indexing: its backward sums in a fixed order (indexing's
            # accumulating scatter does not on several CPU threads: the same seed, other weights).
            k, index = self.ensemble_size, skill.long()
            weight = self.layer2.weight.unflatten(0, (self.num_skills, k)).index_select(0, index.reshape(-1))
            bias = self.layer2.bias.unflatten(0, (self.num_skills, k)).index_select(0, index.reshape(-1))
            weight, bias = weight.reshape(*index.shape, *weight.shape[1:]), bias.reshape(*index.shape, *bias.shape[1:])
            y = torch.einsum("...ki,...kio->...ko", y, weight) + bias
        else:
            y = self.layer2(y)
        member_loc, raw_scale = y[..., : self.action_dim], y[..., self.action_dim :]
        loc = member_loc.mean(-2)
        deviation = member_loc - loc.unsqueeze(-2)
        uncertainty = deviation.pow(2).mean(-2).sqrt()
        if self.covariance == "diag":
            member_scale = self._positive(raw_scale)
            scale = (member_scale.pow(2).mean(-2) + uncertainty.pow(2)).sqrt()
            return loc, scale, member_loc, member_scale, uncertainty
        a = self.action_dim
        tril = raw_scale.new_zeros(*raw_scale.shape[:-1], a, a)
        tril[..., self._tril_rows, self._tril_cols] = raw_scale
        diag = torch.diagonal(tril, dim1=-2, dim2=-1)
        member_tril = tril - torch.diag_embed(diag) + torch.diag_embed(self._positive(diag))
        covariance = (member_tril @ member_tril.transpose(-1, -2)).mean(-3)
        covariance = covariance + (deviation.unsqueeze(-1) * deviation.unsqueeze(-2)).mean(-3)
        scale_tril = torch.linalg.cholesky(covariance)
        return loc, scale_tril, member_loc, member_tril, uncertainty
