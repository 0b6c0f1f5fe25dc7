"""Pieces shared by the TEST losses: the padding-aware base class and the entropy weight lambda.

Examples:
    >>> import torch
    >>> from torchrl_test.objectives.common import EntropyWeight
    >>> weight = EntropyWeight(0.1, learn=True, target_entropy=-7.0)
    >>> round(float(weight.value), 3)
    0.1
    >>> weight.loss(torch.tensor(-5.0)).requires_grad
    True
"""

from __future__ import annotations

import contextlib
import math

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.objectives import LossModule

__all__ = ["EntropyWeight", "SequenceLossBase", "REDUCTIONS"]

REDUCTIONS = ("mean", "sum", "none")


class EntropyWeight(nn.Module):
    """The weight ``lambda`` of TEPO's entropy regulariser, fixed or learned.

    A learned weight is parametrised by ``log lambda`` and trained SAC-style towards a target
    entropy: ``loss = lambda * (H - H_target).detach()`` raises lambda while the policy's entropy
    is below the target and lowers it above.

    Args:
        init: initial value of lambda (``0`` with ``learn=False`` disables the regulariser).
        learn: learn lambda (``True``) or keep it fixed (``False``).
        target_entropy: ``H_target``; required when ``learn=True``.
        min_value, max_value: optional clamp of the learned lambda.

    Examples:
        >>> EntropyWeight(0.0).loss(torch.tensor(1.0)) is None
        True
    """

    def __init__(
        self,
        init: float = 0.0,
        *,
        learn: bool = False,
        target_entropy: float | None = None,
        min_value: float | None = None,
        max_value: float | None = None,
    ) -> None:
        super().__init__()
        if init < 0:
            raise ValueError(f"the entropy weight must be >= 0, got {init}")
        if learn and init <= 0:
            raise ValueError("a learned entropy weight needs a positive initial value")
        if learn and target_entropy is None:
            raise ValueError("a learned entropy weight needs target_entropy")
        self.learn = bool(learn)
        log_init = torch.tensor(math.log(init) if init > 0 else -math.inf)
        if self.learn:
            self.log_lambda = nn.Parameter(log_init)
        else:
            self.register_buffer("log_lambda", log_init)
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy or 0.0)))
        self.min_log = math.log(min_value) if min_value else None
        self.max_log = math.log(max_value) if max_value else None

    @property
    def value(self) -> torch.Tensor:
        """Current lambda, detached."""
        log_lambda = self.log_lambda.detach()
        if self.min_log is not None or self.max_log is not None:
            log_lambda = log_lambda.clamp(self.min_log, self.max_log)
        return log_lambda.exp()

    def loss(self, entropy: torch.Tensor) -> torch.Tensor | None:
        """The loss that trains lambda (``None`` for a fixed lambda)."""
        if not self.learn:
            return None
        log_lambda = self.log_lambda
        if self.min_log is not None or self.max_log is not None:
            log_lambda = log_lambda.clamp(self.min_log, self.max_log)
        return log_lambda.exp() * (entropy.detach() - self.target_entropy)


class SequenceLossBase(LossModule):
    """Base of the TEST losses: a network held functionally (or not) and a padding mask key.

    Subclasses declare ``_AcceptedKeys`` with a ``mask`` field; positions where that entry is
    False (left padding of context windows) contribute nothing to any loss or diagnostic, and
    an input without it is treated as unpadded. ``reduction="none"`` keeps the ``[B, H]`` shape
    of each loss (zeros at padding); diagnostics are always masked means.

    Examples:
        >>> from torchrl_test.objectives import STMLoss
        >>> issubclass(STMLoss, SequenceLossBase)
        True
    """

    def _init_loss(self, network: TensorDictModuleBase, name: str, *, functional: bool, reduction: str | None,
                   needs_dist: bool = False) -> None:
        """Register ``network`` as ``name``, check ``reduction`` and keep the padding mask in step.

        ``needs_dist``: the network must be a probabilistic actor (with ``get_dist``).
        """
        if needs_dist and not hasattr(network, "get_dist"):
            raise TypeError(f"{type(self).__name__} needs a probabilistic actor with get_dist, "
                            f"got {type(network).__name__}")
        self._register_network(network, name, functional)
        self.reduction = self._check_reduction(reduction)
        self.loss_mask_key = self.tensor_keys.mask

    def _register_network(self, network: TensorDictModuleBase, name: str, functional: bool) -> None:
        self._functional = bool(functional)
        if self._functional:
            self.convert_to_functional(network, name, create_target_params=False)
        else:
            setattr(self, name, network)
            setattr(self, name + "_params", None)
            setattr(self, "target_" + name + "_params", None)

    @property
    def functional(self) -> bool:
        return self._functional

    def _network(self, name: str):
        """Context manager that puts the loss's parameters into network ``name``."""
        params = getattr(self, name + "_params")
        if params is None:
            return contextlib.nullcontext()
        return params.to_module(getattr(self, name), preserve_module_state=False)

    def _check_reduction(self, reduction: str | None) -> str:
        reduction = "mean" if reduction is None else reduction
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        return reduction

    def _sequence_in_keys(self, network: TensorDictModuleBase, target: NestedKey) -> list:
        """The keys a loss reads: its network's inputs, its target and the padding mask, sorted."""
        return sorted(set(network.in_keys) | {target, self.tensor_keys.mask}, key=str)

    @staticmethod
    def _check_beta(beta: float) -> float:
        """The beta-NLL weight (see :func:`~torchrl_test.objectives.tepo.action_terms`), in [0, 1]."""
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1], got {beta}")
        return float(beta)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: keep the padding mask in step with the mask key.
        self.loss_mask_key = self.tensor_keys.mask

    def _target(self, tensordict: TensorDictBase, key) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: the input has no entry {key!r}")
        if value.requires_grad:
            raise RuntimeError(f"{type(self).__name__}: the target {key!r} must not require grad")
        return value

    def _mask(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor | None:
        mask = tensordict.get(self.tensor_keys.mask, None)
        if mask is None:
            return None
        mask = mask.bool()
        if mask.shape != shape and mask.shape == (*shape, 1):
            mask = mask.squeeze(-1)
        if mask.shape != shape:
            raise ValueError(
                f"{type(self).__name__}: mask {self.tensor_keys.mask!r} has shape {tuple(mask.shape)}, "
                f"expected {tuple(shape)}"
            )
        return mask

    def _masked_mean(self, value: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        value = value.detach()
        if mask is None:
            return value.float().mean()
        value = torch.where(mask, value, torch.zeros_like(value))
        return value.float().sum() / mask.sum().clamp_min(1)
