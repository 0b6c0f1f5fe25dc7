"""The Tactile Ensemble Policy Optimization loss (the paper's eq. nll).

``L_TEPO = E[-log pi_phi(a | c, z) - lambda H[pi_phi(. | c, z)]]``, with ``lambda`` fixed or
learned towards a target entropy. With ``beta > 0`` the likelihood term is the beta-NLL of Seitzer
et al. (2022): each action dimension's negative log-likelihood is weighted by its (detached)
variance to the power ``beta``.

Examples:
    >>> import torch
    >>> from torchrl.modules import IndependentNormal
    >>> from torchrl_test.objectives.tepo import action_terms
    >>> dist = IndependentNormal(torch.zeros(2, 3, 4, 7), torch.ones(2, 3, 4, 7))   # 4 members
    >>> log_prob, entropy = action_terms(dist, torch.zeros(2, 3, 7), batch_dims=2)
    >>> log_prob.shape, entropy.shape
    (torch.Size([2, 3]), torch.Size([2, 3]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch
from torch import distributions as D

from torchrl_test.objectives.common import EntropyWeight, SequenceLossBase

__all__ = ["TEPOLoss", "action_terms"]


def action_terms(dist: D.Distribution, target: torch.Tensor, batch_dims: int, entropy_samples: int = 1,
                 beta: float = 0.0):
    """Per-position ``(log_prob, entropy)`` of ``target`` under ``dist``, averaged over ensemble dims.

    ``dist`` may carry extra batch dimensions after the first ``batch_dims`` (ensemble members):
    the target is broadcast over them and both terms are averaged, so every member is trained by
    its own likelihood. Distributions without a closed-form entropy (e.g.
    :class:`~torchrl.modules.TanhNormal`) get a reparametrised Monte-Carlo estimate.

    ``beta > 0`` returns the beta-weighted log-likelihood instead: the sum over action dimensions
    of ``sigma_d^(2 beta) log N(a_d; mu_d, sigma_d)`` with ``sigma`` detached. Plain likelihood
    lets a dimension that is hard to fit keep a large ``sigma`` and with it a vanishing gradient
    on its mean (``(mu - a) / sigma^2``) while the easy dimensions take the capacity; ``beta = 1``
    gives every mean the gradient of a squared error. Needs a diagonal Gaussian.
    """
    extra = len(dist.batch_shape) - batch_dims
    if extra < 0:
        raise ValueError(
            f"the action distribution has batch shape {tuple(dist.batch_shape)}, fewer than the "
            f"{batch_dims} batch dimensions of the input"
        )
    event_dims = len(dist.event_shape)
    expected = (*dist.batch_shape[:batch_dims], *dist.event_shape)
    if tuple(target.shape) != expected:
        raise ValueError(f"action target has shape {tuple(target.shape)}, expected {expected}")
    for _ in range(extra):
        target = target.unsqueeze(batch_dims)
    if event_dims and not torch.is_floating_point(target):
        target = target.to(torch.get_default_dtype())
    if beta > 0:
        normal = dist.base_dist if isinstance(dist, D.Independent) else None
        if not isinstance(normal, D.Normal) or event_dims != 1:
            raise ValueError(f"beta > 0 needs a diagonal Gaussian (Independent(Normal)), got {type(dist).__name__}")
        weight = normal.scale.detach().pow(2 * beta)
        log_prob = (weight * normal.log_prob(target)).sum(-1)
    else:
        log_prob = dist.log_prob(target)
    try:
        entropy = dist.entropy()
    except NotImplementedError:
        sample = dist.rsample((entropy_samples,))
        entropy = -dist.log_prob(sample).mean(0)
    for _ in range(extra):
        log_prob, entropy = log_prob.mean(-1), entropy.mean(-1)
    return log_prob, entropy


class TEPOLoss(SequenceLossBase):
    """Negative log-likelihood of the demonstrated action minus ``lambda`` times the entropy.

    Works with any probabilistic actor that exposes ``get_dist`` (a
    :class:`~torchrl.modules.ProbabilisticActor` over the TEST model or over a plain MLP). With
    an actor over an ensemble's members (``TESTModel.make_actor(ensemble=True)``, batch shape
    ``[B, H, K]``) each member is trained by its own likelihood and the terms are averaged over
    members.

    Args:
        actor_network: a probabilistic actor whose distribution is over ``action`` values.

    Keyword Args:
        lambda_init: initial (or fixed) entropy weight ``lambda``.
        learn_lambda: learn ``lambda`` SAC-style towards ``target_entropy``.
        target_entropy: the entropy target; ``"auto"`` is ``-action_dim`` (read from the batch).
        min_lambda, max_lambda: optional clamp of a learned lambda.
        entropy_samples: Monte-Carlo samples for distributions without a closed-form entropy.
        beta: weight the likelihood per action dimension by the detached variance to this power
            (beta-NLL, Seitzer et al. 2022; ``0`` is the plain likelihood, ``0.5`` their default;
            diagonal Gaussians only). Actions whose dimensions differ in scale or in how hard
            they are to predict need it: see :func:`action_terms`.
        reduction: ``"mean"`` (over real steps), ``"sum"`` or ``"none"`` (``[B, H]``).
        functional: hold the actor's parameters functionally (TorchRL's default) or use it as-is.

    Output keys: ``loss_nll``, ``loss_entropy`` (``-lambda * H``, lambda detached) and, with a
    learned lambda, ``loss_lambda``; detached diagnostics ``entropy``, ``lambda`` and
    ``action_error`` (mean absolute error of the distribution's mean).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, NormalParamExtractor
        >>> from torchrl.modules import ProbabilisticActor, IndependentNormal
        >>> net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                        in_keys=["obs"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=IndependentNormal)
        >>> loss = TEPOLoss(actor, lambda_init=0.1, learn_lambda=True)
        >>> td = TensorDict({"obs": torch.randn(2, 5, 3), "action": torch.rand(2, 5, 2)}, batch_size=[2, 5])
        >>> sorted(loss(td).keys())
        ['action_error', 'entropy', 'lambda', 'loss_entropy', 'loss_lambda', 'loss_nll']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`set_keys`).

        Attributes:
            action: the demonstrated action (the target). Defaults to ``"action"``.
            mask: True at real steps, False at left padding (optional in the input).
                Defaults to ``"mask"``.
        """

        action: NestedKey = "action"
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ProbabilisticTensorDictSequential
    actor_network_params: TensorDictBase
    target_actor_network_params: TensorDictBase

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        lambda_init: float = 0.01,
        learn_lambda: bool = False,
        target_entropy: float | str = "auto",
        min_lambda: float | None = None,
        max_lambda: float | None = None,
        entropy_samples: int = 1,
        beta: float = 0.0,
        reduction: str | None = None,
        functional: bool = True,
    ) -> None:
        super().__init__()
        self.beta = self._check_beta(beta)
        self._init_loss(actor_network, "actor_network", functional=functional, reduction=reduction, needs_dist=True)
        self._auto_target = target_entropy == "auto"
        self.lambda_weight = EntropyWeight(
            lambda_init,
            learn=learn_lambda,
            target_entropy=0.0 if self._auto_target else float(target_entropy),
            min_value=min_lambda,
            max_value=max_lambda,
        )
        self.entropy_samples = int(entropy_samples)

    @property
    def in_keys(self):
        return self._sequence_in_keys(self.actor_network, self.tensor_keys.action)

    @property
    def out_keys(self):
        keys = ["loss_nll", "loss_entropy", "entropy", "lambda", "action_error"]
        if self.lambda_weight.learn:
            keys.insert(2, "loss_lambda")
        return keys

    def action_loss_terms(self, dist: D.Distribution, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The TEPO entries of the output for ``dist``, evaluated on ``tensordict``'s actions and mask."""
        target = self._target(tensordict, self.tensor_keys.action)
        if self._auto_target and self.lambda_weight.learn:
            self.lambda_weight.target_entropy.fill_(-float(target.shape[-1]))
        log_prob, entropy = action_terms(dist, target, tensordict.batch_dims, self.entropy_samples, self.beta)
        mask = self._mask(tensordict, log_prob.shape)
        lam = self.lambda_weight.value
        out = {
            "loss_nll": self._reduce_loss(-log_prob, tensordict),
            "loss_entropy": self._reduce_loss(-lam * entropy, tensordict),
        }
        mean_entropy = self._masked_mean(entropy, mask)
        lambda_loss = self.lambda_weight.loss(mean_entropy)
        if lambda_loss is not None:
            out["loss_lambda"] = lambda_loss
        mean = (dist.deterministic_sample if hasattr(dist, "deterministic_sample") else dist.mean).detach()
        while mean.ndim > target.ndim:  # ensemble members: the acting mean is their average
            mean = mean.mean(tensordict.batch_dims)
        out["entropy"] = mean_entropy
        out["lambda"] = lam
        out["action_error"] = self._masked_mean((mean - target).abs().mean(-1), mask)
        return out

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.copy()
        with self._network("actor_network"):
            dist = self.actor_network.get_dist(tensordict)
        return TensorDict(self.action_loss_terms(dist, tensordict), batch_size=[])
