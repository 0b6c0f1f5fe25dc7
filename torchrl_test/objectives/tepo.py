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

import math
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch
from torch import distributions as D
from torchrl.data import Composite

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
    gives every mean the gradient of a squared error. Needs a diagonal Gaussian
    (``Independent(Normal)``) or a squashed one (:class:`~torchrl.modules.TanhNormal`, any
    :class:`~torch.distributions.TransformedDistribution` of a diagonal Gaussian by elementwise
    transforms): there the per-dimension log-likelihood is that of the pre-tanh value
    ``x = tanh^-1(a)`` minus the per-dimension log-Jacobian, and the weight is the pre-tanh base
    Gaussian's variance ``sigma_d^(2 beta)``: the ``1 / sigma^2`` that beta-NLL compensates is
    the one of the Gaussian term's gradient, which lives in the pre-tanh space (the Jacobian term
    does not depend on ``sigma``).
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
        log_prob_d, scale = _per_dimension_log_prob(dist, target, event_dims)
        weight = scale.detach().pow(2 * beta)
        log_prob = (weight * log_prob_d).sum(-1)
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


def _per_dimension_log_prob(dist: D.Distribution, target: torch.Tensor, event_dims: int):
    """``(log_prob [..., A], scale [..., A])`` of a diagonal (possibly squashed) Gaussian, per dimension."""
    name = type(dist).__name__
    if event_dims == 1 and isinstance(dist, D.Independent) and isinstance(dist.base_dist, D.Normal):
        return dist.base_dist.log_prob(target), dist.base_dist.scale
    if event_dims == 1 and isinstance(dist, D.TransformedDistribution):
        root = dist.base_dist
        while isinstance(root, D.Independent):
            root = root.base_dist
        if isinstance(root, D.Normal) and all(t.event_dim == 0 for t in dist.transforms):
            y, log_jacobian = target, torch.zeros_like(target)
            for transform in reversed(dist.transforms):
                x = transform.inv(y)
                log_jacobian = log_jacobian + transform.log_abs_det_jacobian(x, y)
                y = x
            return root.log_prob(y) - log_jacobian, root.scale
    raise ValueError(f"beta > 0 needs a diagonal Gaussian (Independent(Normal)) or a TanhNormal, got {name}")


def action_spec_entropy(actor, action_key: NestedKey = "action") -> float | None:
    """TorchRL's ``"auto"`` target entropy, ``-prod(action shape)``, from ``actor.spec`` (None without one)."""
    spec = getattr(actor, "spec", None)
    if spec is None:
        return None
    if isinstance(spec, Composite):
        leaves = {k: spec[k] for k in spec.keys(True, True) if spec[k] is not None}
        sampled = [k for k in getattr(actor, "dist_sample_keys", ()) if k in leaves]
        if action_key in leaves:
            spec = leaves[action_key]
        elif len(sampled) == 1:  # the one entry the actor samples (ProbabilisticActor(out_keys=[...]))
            spec = leaves[sampled[0]]
        else:
            spec = next(iter(leaves.values())) if len(leaves) == 1 else None
    if spec is None or spec.shape is None or len(spec.shape) == 0:
        return None
    return -float(math.prod(spec.shape))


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
        target_entropy: the entropy target; ``"auto"`` is TorchRL's ``-prod(action shape)``, read
            from the actor's action ``spec`` when it has one (``ProbabilisticActor(spec=...)``,
            ``TESTModel.make_actor(spec=...)``), else from the first batch's action (see
            :attr:`target_entropy`).
        min_lambda, max_lambda: optional clamp of a learned lambda.
        entropy_samples: Monte-Carlo samples for distributions without a closed-form entropy.
        beta: weight the likelihood per action dimension by the detached variance to this power
            (beta-NLL, Seitzer et al. 2022; ``0`` is the plain likelihood, ``0.5`` their default;
            diagonal Gaussians and :class:`~torchrl.modules.TanhNormal`, weighted by the pre-tanh
            variance). Actions whose dimensions differ in scale or in how hard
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
            mask: True at real steps, False at left padding (optional in the input). Defaults to
                ``"auto"``: ``"mask"`` when present, else ``("collector", "mask")`` (TorchRL's
                :class:`~torchrl.data.SliceSampler` with ``pad_output=True``), else no mask.
        """

        action: NestedKey = "action"
        mask: NestedKey = "auto"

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
        auto = isinstance(target_entropy, str) and target_entropy == "auto"
        self._spec_entropy = action_spec_entropy(actor_network, self.tensor_keys.action) if auto else None
        spec_target = self._spec_entropy
        # "auto" without an action spec: resolved from the batch's action (at every call)
        self._auto_target = auto and spec_target is None
        self.lambda_weight = EntropyWeight(
            lambda_init,
            learn=learn_lambda,
            target_entropy=(spec_target or 0.0) if auto else float(target_entropy),
            min_value=min_lambda,
            max_value=max_lambda,
        )
        self.entropy_samples = int(entropy_samples)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # set_keys(action=...): the "auto" target follows the spec of the newly named action entry
        if kwargs.get("action") is not None and getattr(self, "_spec_entropy", None) is not None:
            spec_target = action_spec_entropy(self.actor_network, self.tensor_keys.action)
            if spec_target is not None:
                self._spec_entropy = spec_target
                self.lambda_weight.target_entropy.fill_(spec_target)

    @property
    def target_entropy(self) -> torch.Tensor:
        """The entropy target of a learned lambda (a buffer: ``"auto"`` without a spec is 0 until
        the first batch, then ``-action_dim``)."""
        return self.lambda_weight.target_entropy

    @property
    def in_keys(self):
        return self._sequence_in_keys(self.actor_network, self.tensor_keys.action)

    def _default_out_keys(self):
        keys = ["loss_nll", "loss_entropy", "entropy", "lambda", "action_error"]
        if self.lambda_weight.learn:
            keys.insert(2, "loss_lambda")
        return keys

    def action_loss_terms(self, dist: D.Distribution, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The TEPO entries of the output for ``dist``, evaluated on ``tensordict``'s actions and mask."""
        target = self._target(tensordict, self.tensor_keys.action)
        if self._auto_target and self.lambda_weight.learn:
            self.lambda_weight.target_entropy.fill_(-float(target.shape[-1]))
        mask = self._mask(tensordict, tensordict.batch_size)
        target = self._padded_to_zero(target, mask)
        log_prob, entropy = action_terms(dist, target, tensordict.batch_dims, self.entropy_samples, self.beta)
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
