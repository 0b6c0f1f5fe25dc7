"""Behaviour cloning loss of the baselines: negative log-likelihood of the demonstrated action.

Examples:
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.modules.baselines import LSTMGMMNet
    >>> batch = synthetic_trajectories(2, seed=0)[:16].reshape(2, 8)
    >>> loss = BCLoss(LSTMGMMNet.from_example(batch, hidden_size=16, seed=0).make_actor())
    >>> sorted(loss(batch).keys())
    ['action_error', 'loss_bc']
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, dispatch

from torchrl_test.objectives.common import SequenceLossBase
from torchrl_test.objectives.tepo import action_terms

__all__ = ["BCLoss"]


class BCLoss(SequenceLossBase):
    """``-log pi(a | context)`` of any probabilistic actor (Gaussian, mixture), padding-aware.

    Args:
        actor_network: a :class:`~tensordict.nn.ProbabilisticTensorDictSequential` (e.g. the
            ``make_actor()`` of :class:`~torchrl_test.modules.baselines.GSAPolicyNet` or
            :class:`~torchrl_test.modules.baselines.LSTMGMMNet`).

    Keyword Args:
        beta: beta-NLL weight of a diagonal Gaussian actor (see
            :class:`~torchrl_test.objectives.TEPOLoss`); ``0`` is the plain likelihood, the only
            choice for a mixture.
        reduction: ``"mean"`` (over real steps), ``"sum"`` or ``"none"``.
        functional: hold the actor's parameters functionally.

    Output keys: ``loss_bc`` and the detached ``action_error`` (mean absolute error of the
    distribution's deterministic sample).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, IndependentNormal
        >>> net = TensorDictModule(torch.nn.Linear(3, 4), in_keys=["obs"], out_keys=["loc"])
        >>> scale = TensorDictModule(lambda x: torch.ones_like(x), in_keys=["loc"], out_keys=["scale"])
        >>> from tensordict.nn import TensorDictSequential
        >>> actor = ProbabilisticActor(TensorDictSequential(net, scale), in_keys=["loc", "scale"],
        ...                            distribution_class=IndependentNormal)
        >>> td = TensorDict(obs=torch.randn(5, 3), action=torch.zeros(5, 4), batch_size=[5])
        >>> BCLoss(actor)(td)["loss_bc"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (change them with :meth:`set_keys`).

        Attributes:
            action: the demonstrated action. Defaults to ``"action"``.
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

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, *, beta: float = 0.0,
                 reduction: str | None = None, functional: bool = True) -> None:
        super().__init__()
        self.beta = self._check_beta(beta)
        self._init_loss(actor_network, "actor_network", functional=functional, reduction=reduction, needs_dist=True)

    @property
    def in_keys(self):
        return self._sequence_in_keys(self.actor_network, self.tensor_keys.action)

    def _default_out_keys(self):
        return ["loss_bc", "action_error"]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._target(tensordict, self.tensor_keys.action)
        mask = self._mask(tensordict, tensordict.batch_size)
        action = self._padded_to_zero(action, mask)
        tensordict = tensordict.copy()
        with self._network("actor_network"):
            dist = self.actor_network.get_dist(tensordict)
        if self.beta > 0:  # beta-NLL over a diagonal Gaussian, as in TEPOLoss
            nll = -action_terms(dist, action, tensordict.batch_dims, beta=self.beta)[0]
        else:
            nll = -dist.log_prob(action)
        if nll.shape != tensordict.batch_size:
            raise ValueError(f"BCLoss: log_prob has shape {tuple(nll.shape)}, expected the batch shape "
                             f"{tuple(tensordict.batch_size)} (use a distribution over the whole action vector)")
        error = (dist.deterministic_sample - action).abs().mean(-1)
        return TensorDict({"loss_bc": self._reduce_loss(nll, tensordict),
                           "action_error": self._masked_mean(error, mask)}, batch_size=[])
