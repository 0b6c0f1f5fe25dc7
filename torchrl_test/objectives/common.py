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

__all__ = ["EntropyWeight", "SequenceLossBase", "REDUCTIONS", "AUTO_MASK_KEYS", "checking_inputs"]

REDUCTIONS = ("mean", "sum", "none")
#: The entries the ``"auto"`` mask key resolves to, the first present wins: the windows' own
#: ``"mask"`` (:func:`~torchrl_test.data.every_window`, the package's samplers), then the
#: ``("collector", "mask")`` that TorchRL's :class:`~torchrl.data.SliceSampler` writes with
#: ``pad_output=True``. Neither present: every step counts.
AUTO_MASK_KEYS: tuple[NestedKey, ...] = ("mask", ("collector", "mask"))


def checking_inputs(module: nn.Module, *tensors: torch.Tensor) -> bool:
    """Whether ``module`` should run its data-dependent input checks (``.any()``, ``.item()``) now.

    True unless ``module.check_inputs`` is False, the call is being traced by ``torch.compile``
    (the checks would break the graph) or runs under :func:`torch.vmap` (data-dependent control
    flow is refused there): those checks are eager-mode diagnostics, never part of the result.
    """
    if not getattr(module, "check_inputs", True) or torch.compiler.is_compiling():
        return False
    return not any(torch._C._functorch.is_batchedtensor(t) for t in tensors)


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
    an input without it is treated as unpadded. The default ``"auto"`` follows TorchRL's
    :attr:`~torchrl.objectives.LossModule.loss_mask_key`: it resolves, per input, to the first
    of :data:`AUTO_MASK_KEYS` present (``"mask"``, else the ``("collector", "mask")`` of
    :class:`~torchrl.data.SliceSampler`), else no mask; ``set_keys(mask=key)`` names one entry
    and ``loss.loss_mask_key = None`` disables masking. The mask is optional, so it is not among
    :attr:`in_keys`. ``reduction="none"`` keeps the ``[B, H]`` shape of each loss (zeros at
    padding); diagnostics are always masked means.

    :meth:`select_out_keys` works as for any TorchRL loss (it sets :attr:`out_keys`;
    :meth:`reset_out_keys` restores them). ``check_inputs`` (default True) runs the
    data-dependent target checks in eager mode; they are skipped under ``torch.compile`` and
    :func:`torch.vmap` (see :func:`checking_inputs`): :meth:`validate` runs them, and those of the
    network's modules, outside a compiled call (as the compiled training step does).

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
        self.check_inputs = True

    def _register_network(self, network: TensorDictModuleBase, name: str, functional: bool) -> None:
        self.__dict__.setdefault("_network_names", []).append(name)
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

    def validate(self, tensordict: TensorDictBase) -> None:
        """Run eagerly the data-dependent checks that a compiled forward skips (a ``.any()`` or
        ``.item()`` would break its graph): those of every module of the network that has a
        ``validate(tensordict)`` method (e.g. :meth:`SkillTransformer.validate
        <torchrl_test.modules.SkillTransformer.validate>`), and the loss's own targets. Raises
        the errors the eager forward raises."""
        for name in self.__dict__.get("_network_names", ()):
            with self._network(name):  # a functional loss's parameters and buffers in place
                for module in getattr(self, name).modules():
                    if callable(getattr(module, "validate", None)):
                        module.validate(tensordict)

    def _num_skills(self) -> int | None:
        """The network's skill vocabulary size (an integer ``num_skills`` of one of its modules), or None."""
        for name in self.__dict__.get("_network_names", ()):
            for module in getattr(self, name).modules():
                value = getattr(module, "num_skills", None)
                if isinstance(value, int) and not isinstance(value, bool):
                    return value
        return None

    def _check_reduction(self, reduction: str | None) -> str:
        reduction = "mean" if reduction is None else reduction
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        return reduction

    def _sequence_in_keys(self, network: TensorDictModuleBase, target: NestedKey) -> list:
        """The entries a loss requires: its network's inputs and its target, sorted (the padding
        mask is optional, so it is not listed: ``td.select(*loss.in_keys)`` works without one)."""
        return sorted(set(network.in_keys) | {target}, key=str)

    # -- out keys (TorchRL's select_out_keys / reset_out_keys) ---------------------------
    def _default_out_keys(self) -> list:
        raise NotImplementedError

    @property
    def out_keys(self) -> list:
        selected = self.__dict__.get("_selected_out_keys")
        return list(selected) if selected is not None else self._default_out_keys()

    @out_keys.setter
    def out_keys(self, values) -> None:
        self.__dict__["_selected_out_keys"] = list(values)

    def reset_out_keys(self):
        super().reset_out_keys()
        self.__dict__.pop("_selected_out_keys", None)
        return self

    # -- padding mask --------------------------------------------------------------------
    @property
    def loss_mask_key(self):
        """The padding mask key (``tensor_keys.mask``): ``"auto"``, a key, or None (no masking)."""
        return self.tensor_keys.mask

    @loss_mask_key.setter
    def loss_mask_key(self, value) -> None:
        if value is not None and not (isinstance(value, str) or
                                      (isinstance(value, tuple) and all(isinstance(k, str) for k in value))):
            raise ValueError(f"loss_mask_key must be 'auto', None or a NestedKey, got {value!r}.")
        self.tensor_keys.mask = value

    def _loss_mask_keys(self) -> tuple:
        # TorchRL's own lookup is replaced by ``_mask_key`` (first present wins, see AUTO_MASK_KEYS).
        return ()

    def _mask_key(self, tensordict: TensorDictBase):
        """The mask entry of ``tensordict`` this loss reads, or None."""
        key = self.tensor_keys.mask
        if key is None:
            return None
        candidates = AUTO_MASK_KEYS if isinstance(key, str) and key == "auto" else (key,)
        for candidate in candidates:
            if tensordict.get(candidate, None) is not None:
                return candidate
        return None

    def _reduce_loss(self, loss: torch.Tensor, tensordict: TensorDictBase | None = None, *,
                     mask: torch.Tensor | None = None, reduction: str | None = None,
                     weights: torch.Tensor | None = None) -> torch.Tensor:
        """TorchRL's reduction with the resolved padding mask: masked steps are selected out
        (``torch.where``, so junk there cannot leak NaN), ``"mean"`` is over real steps and
        ``"none"`` keeps the input's shape with zeros at padding."""
        if tensordict is not None and mask is None and weights is None:
            padding = self._mask(tensordict, loss.shape)
            if padding is not None:
                reduction = self.reduction if reduction is None else reduction
                loss = torch.where(padding, loss, torch.zeros_like(loss))
                if reduction == "none":
                    return loss
                if reduction == "mean":
                    return loss.sum() / padding.sum().clamp_min(1)
                return loss.sum()
        return super()._reduce_loss(loss, None, mask=mask, reduction=reduction, weights=weights)

    @staticmethod
    def _check_beta(beta: float) -> float:
        """The beta-NLL weight (see :func:`~torchrl_test.objectives.tepo.action_terms`), in [0, 1]."""
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1], got {beta}")
        return float(beta)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator; the padding mask is read through tensor_keys.mask directly.
        pass

    def _target(self, tensordict: TensorDictBase, key) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: the input has no entry {key!r}")
        if value.requires_grad:
            raise RuntimeError(f"{type(self).__name__}: the target {key!r} must not require grad")
        return value

    def _mask(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor | None:
        key = self._mask_key(tensordict)
        if key is None:
            return None
        mask = tensordict.get(key).bool()
        if mask.shape != shape and mask.shape == (*shape, 1):
            mask = mask.squeeze(-1)
        if mask.shape != shape:
            raise ValueError(
                f"{type(self).__name__}: mask {key!r} has shape {tuple(mask.shape)}, "
                f"expected {tuple(shape)}"
            )
        return mask

    @staticmethod
    def _padded_to_zero(value: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """``value`` with its padded steps set to 0, so junk there (NaN, out-of-range labels)
        reaches neither the loss nor its gradient (``torch.where`` alone would still give NaN
        gradients through the discarded branch)."""
        if mask is None:
            return value
        mask = mask.reshape(*mask.shape, *(1,) * (value.ndim - mask.ndim))
        return torch.where(mask, value, torch.zeros_like(value))

    def _masked_mean(self, value: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        value = value.detach()
        if mask is None:
            return value.float().mean()
        value = torch.where(mask, value, torch.zeros_like(value))
        return value.float().sum() / mask.sum().clamp_min(1)
