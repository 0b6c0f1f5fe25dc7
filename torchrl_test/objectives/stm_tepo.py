"""TESTLoss: the STM and TEPO losses of one TEST model, trained jointly or alternately (Algorithm 1).

Examples:
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.modules import TESTModel
    >>> from torchrl_test.objectives import TESTLoss
    >>> batch = synthetic_trajectories(2, seed=0)[:16].reshape(2, 8)
    >>> model = TESTModel.from_example(batch, embed_dim=16, num_layers=1, num_heads=2, seed=0)
    >>> loss = TESTLoss(model.make_actor(ensemble=True))
    >>> out = loss(batch)
    >>> [k for k in out.keys() if k.startswith("loss_")]
    ['loss_nll', 'loss_entropy', 'loss_stm']
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch

from torchrl_test.objectives.common import checking_inputs
from torchrl_test.objectives.stm import check_skill_targets, skill_transition_terms
from torchrl_test.objectives.tepo import TEPOLoss

__all__ = ["TESTLoss", "MODES"]

MODES = ("joint", "alternating")


class TESTLoss(TEPOLoss):
    """STM + TEPO losses from a single forward pass of an actor that also writes skill logits.

    The actor (e.g. ``TESTModel.make_actor(ensemble=True)``) runs once; its deterministic part
    writes the STM logits, its distribution gives the TEPO terms (see
    :class:`~torchrl_test.objectives.TEPOLoss`, whose options this loss shares).

    Keyword Args:
        mode: ``"joint"`` (every call returns all losses with gradients: one optimiser step on
            their sum) or ``"alternating"`` (Algorithm 1: calls alternate between an STM phase and
            a TEPO phase; the losses of the other phase are returned detached, so the same summed
            optimiser step updates only one objective. Run two optimisation steps per batch).
        stm_coef: weight of ``loss_stm``.
        label_smoothing: STM cross-entropy label smoothing.
        **tepo_kwargs: as :class:`~torchrl_test.objectives.TEPOLoss` (``lambda_init``,
            ``learn_lambda``, ``target_entropy``, ``reduction``, ``functional``, ...).

    Output keys: ``loss_nll``, ``loss_entropy``, ``loss_lambda`` (learned lambda only),
    ``loss_stm``; detached ``entropy``, ``lambda``, ``action_error``, ``skill_accuracy``,
    ``skill_entropy`` and, in alternating mode, ``phase`` (0 = STM, 1 = TEPO).

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> from torchrl_test.modules import TESTModel
        >>> batch = synthetic_trajectories(2, seed=0)[:16].reshape(2, 8)
        >>> model = TESTModel.from_example(batch, embed_dim=16, num_layers=1, num_heads=2, seed=0)
        >>> loss = TESTLoss(model.make_actor(ensemble=True), mode="alternating")
        >>> out = loss(batch)
        >>> int(out["phase"]), out["loss_stm"].requires_grad, out["loss_nll"].requires_grad
        (0, True, False)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`set_keys`).

        Attributes:
            action: the demonstrated action (TEPO target). Defaults to ``"action"``.
            skill_logits: STM logits written by the actor's deterministic part.
                Defaults to ``"skill_logits"``.
            skill_target: the next skill ``z'`` (STM target). Defaults to ``"next_skill"``.
            mask: True at real steps, False at left padding (optional in the input). Defaults to
                ``"auto"``: ``"mask"`` when present, else ``("collector", "mask")`` (TorchRL's
                :class:`~torchrl.data.SliceSampler` with ``pad_output=True``), else no mask.
        """

        action: NestedKey = "action"
        skill_logits: NestedKey = "skill_logits"
        skill_target: NestedKey = "next_skill"
        mask: NestedKey = "auto"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        mode: str = "joint",
        stm_coef: float = 1.0,
        label_smoothing: float = 0.0,
        **tepo_kwargs,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if not hasattr(actor_network, "get_dist_params"):
            raise TypeError(
                "TESTLoss needs a ProbabilisticTensorDictSequential (e.g. TESTModel.make_actor()), "
                f"got {type(actor_network).__name__}"
            )
        super().__init__(actor_network, **tepo_kwargs)
        self.mode = mode
        self.stm_coef = float(stm_coef)
        self.label_smoothing = float(label_smoothing)
        self.register_buffer("phase", torch.zeros((), dtype=torch.long))
        self._phase = 0  # the buffer's value as a Python int: no .item() in a compiled forward
        self.register_load_state_dict_post_hook(_sync_phase)

    @property
    def in_keys(self):
        return sorted(set(super().in_keys) | {self.tensor_keys.skill_target}, key=str)

    def _default_out_keys(self):
        keys = [*super()._default_out_keys(), "loss_stm", "skill_accuracy", "skill_entropy"]
        if self.mode == "alternating":
            keys.append("phase")
        return keys

    def validate(self, tensordict: TensorDictBase) -> None:
        super().validate(tensordict)
        target = self._target(tensordict, self.tensor_keys.skill_target)
        check_skill_targets(self._padded_to_zero(target, self._mask(tensordict, tensordict.batch_size)),
                            self._num_skills())

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        skill_target = self._target(tensordict, self.tensor_keys.skill_target)
        tensordict = tensordict.copy()
        with self._network("actor_network"):
            params = self.actor_network.get_dist_params(tensordict)
            dist = self.actor_network.build_dist_from_params(params)
        logits = params.get(self.tensor_keys.skill_logits, None)
        if logits is None:
            raise KeyError(f"TESTLoss: the actor wrote no entry {self.tensor_keys.skill_logits!r}")
        out = self.action_loss_terms(dist, tensordict)
        mask = self._mask(tensordict, tensordict.batch_size)
        nll, correct, entropy = skill_transition_terms(logits, self._padded_to_zero(skill_target, mask),
                                                       self.label_smoothing, check=checking_inputs(self, logits))
        out["loss_stm"] = self.stm_coef * self._reduce_loss(nll, tensordict)
        out["skill_accuracy"] = self._masked_mean(correct, mask)
        out["skill_entropy"] = self._masked_mean(entropy, mask)
        if self.mode == "alternating":
            phase = self._phase
            for key in list(out):
                if key.startswith("loss_") and (key == "loss_stm") != (phase == 0):
                    out[key] = out[key].detach()
            out["phase"] = self.phase.clone()
            if torch.is_grad_enabled():
                self.phase.fill_(1 - phase)
                self._phase = 1 - phase
        return TensorDict(out, batch_size=[])


def _sync_phase(module: TESTLoss, incompatible_keys) -> None:
    """Keep the Python mirror of the ``phase`` buffer in step after ``load_state_dict``."""
    module._phase = int(module.phase)
