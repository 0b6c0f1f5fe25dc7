"""The Skill Transition Model loss: negative log-likelihood of the next skill (the paper's eq. stm).

``L_STM = E[-log p_theta(z' | z, c)]`` with ``p_theta = Categorical(logits)``.

Examples:
    >>> import torch
    >>> from torchrl_test.objectives.stm import skill_transition_terms
    >>> nll, correct, entropy = skill_transition_terms(torch.zeros(2, 3, 5), torch.zeros(2, 3, dtype=torch.long))
    >>> round(float(nll[0, 0]), 4), bool(correct.any())
    (1.6094, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch

from torchrl_test.objectives.common import SequenceLossBase, checking_inputs

__all__ = ["STMLoss", "check_skill_targets", "skill_transition_terms"]


def check_skill_targets(target: torch.Tensor, num_skills: int | None) -> None:
    """Raise a ``ValueError`` for skill targets outside ``[0, num_skills)`` (``None``: below 0)."""
    target = target.long()
    outside = target < 0 if num_skills is None else (target < 0) | (target >= num_skills)
    if bool(outside.any()):
        bound = "[0, inf)" if num_skills is None else f"[0, {num_skills})"
        raise ValueError(f"skill targets must lie in {bound}, got {target.unique().tolist()}")


def skill_transition_terms(logits: torch.Tensor, target: torch.Tensor, label_smoothing: float = 0.0, *,
                           check: bool = True):
    """Per-position ``(nll, correct, entropy)`` of categorical ``logits [..., S]`` against ``target [...]``.

    ``check``: refuse targets outside ``[0, S)`` (a data-dependent test: the losses pass
    ``check=False`` under ``torch.compile`` and :func:`torch.vmap`).
    """
    if target.shape != logits.shape[:-1]:
        raise ValueError(
            f"skill target of shape {tuple(target.shape)} does not match logits of shape {tuple(logits.shape)}"
        )
    num_skills = logits.shape[-1]
    target = target.long()
    if check:
        check_skill_targets(target, num_skills)
    nll = F.cross_entropy(
        logits.reshape(-1, num_skills), target.reshape(-1), reduction="none", label_smoothing=label_smoothing
    ).reshape(target.shape)
    log_p = logits.detach().log_softmax(-1)
    entropy = -(log_p.exp() * log_p).sum(-1)
    correct = logits.detach().argmax(-1) == target
    return nll, correct, entropy


class STMLoss(SequenceLossBase):
    """Negative log-likelihood of the next skill under the STM's categorical distribution.

    Works with any network that reads a batch and writes skill logits (the TEST model's
    :meth:`~torchrl_test.modules.TESTModel.skill_network`, a plain MLP, ...).

    Args:
        skill_network: a TensorDict module writing ``skill_logits``.

    Keyword Args:
        label_smoothing: cross-entropy label smoothing (``0`` is the paper's plain NLL).
        reduction: ``"mean"`` (over real steps), ``"sum"`` or ``"none"`` (``[B, H]``, zeros at
            padding).
        functional: hold the network's parameters functionally (TorchRL's default for losses)
            or use the network as-is (slightly faster, needed for DDP).

    Output keys: ``loss_stm``, and detached ``skill_accuracy`` (argmax matches the target) and
    ``skill_entropy`` (entropy of the predicted distribution), both masked means.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> net = TensorDictModule(torch.nn.Linear(3, 5), in_keys=["obs"], out_keys=["skill_logits"])
        >>> loss = STMLoss(net)
        >>> loss.set_keys(skill_target="label")
        >>> td = TensorDict({"obs": torch.randn(2, 4, 3), "label": torch.zeros(2, 4, dtype=torch.long),
        ...                  "mask": torch.ones(2, 4, dtype=torch.bool)}, batch_size=[2, 4])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['loss_stm', 'skill_accuracy', 'skill_entropy']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`set_keys`).

        Attributes:
            skill_logits: logits written by the network. Defaults to ``"skill_logits"``.
            skill_target: the next skill ``z'`` (int64). Defaults to ``"next_skill"``.
            mask: True at real steps, False at left padding (optional in the input). Defaults to
                ``"auto"``: ``"mask"`` when present, else ``("collector", "mask")`` (TorchRL's
                :class:`~torchrl.data.SliceSampler` with ``pad_output=True``), else no mask.
        """

        skill_logits: NestedKey = "skill_logits"
        skill_target: NestedKey = "next_skill"
        mask: NestedKey = "auto"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    skill_network: TensorDictModuleBase
    skill_network_params: TensorDictBase
    target_skill_network_params: TensorDictBase

    def __init__(
        self,
        skill_network: TensorDictModuleBase,
        *,
        label_smoothing: float = 0.0,
        reduction: str | None = None,
        functional: bool = True,
    ) -> None:
        super().__init__()
        self._init_loss(skill_network, "skill_network", functional=functional, reduction=reduction)
        self.label_smoothing = float(label_smoothing)

    @property
    def in_keys(self):
        return self._sequence_in_keys(self.skill_network, self.tensor_keys.skill_target)

    def _default_out_keys(self):
        return ["loss_stm", "skill_accuracy", "skill_entropy"]

    def validate(self, tensordict: TensorDictBase) -> None:
        super().validate(tensordict)
        target = self._target(tensordict, self.tensor_keys.skill_target)
        check_skill_targets(self._padded_to_zero(target, self._mask(tensordict, tensordict.batch_size)),
                            self._num_skills())

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        target = self._target(tensordict, self.tensor_keys.skill_target)
        tensordict = tensordict.copy()
        with self._network("skill_network"):
            out = self.skill_network(tensordict)
        logits = out.get(self.tensor_keys.skill_logits, None)
        if logits is None:
            raise KeyError(f"STMLoss: the skill network wrote no entry {self.tensor_keys.skill_logits!r}")
        mask = self._mask(tensordict, tensordict.batch_size)
        nll, correct, entropy = skill_transition_terms(logits, self._padded_to_zero(target, mask),
                                                       self.label_smoothing, check=checking_inputs(self, logits))
        return TensorDict(
            {
                "loss_stm": self._reduce_loss(nll, tensordict),
                "skill_accuracy": self._masked_mean(correct, mask),
                "skill_entropy": self._masked_mean(entropy, mask),
            },
            batch_size=[],
        )
