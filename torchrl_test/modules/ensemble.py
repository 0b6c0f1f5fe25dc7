"""Several actors acting as one: :class:`ActorEnsemble` (a deep ensemble of trained networks)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["ActorEnsemble"]


class ActorEnsemble(TensorDictModuleBase):
    """Several deployed actors acting as one: the mean of their actions and, where every member
    writes skill logits, the log of the mean of their skill probabilities.

    The members read the same input (each its own shallow copy); the other outputs (embeddings)
    are the first member's. :func:`~torchrl_test.methods.load_policy` builds one from a list of checkpoints, such as the
    training seeds of one method: a deep ensemble over independently trained networks, where
    TEPO's heads share one encoder.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> members = [TensorDictModule(lambda x, c=c: x + c, in_keys=["x"], out_keys=["action"]) for c in (0.0, 2.0)]
        >>> ActorEnsemble(members)(TensorDict({"x": torch.zeros(1, 2)}, [1]))["action"].tolist()
        [[1.0, 1.0]]
    """

    def __init__(self, actors: Sequence[TensorDictModuleBase], *, action_key: NestedKey = "action",
                 skill_logits_key: NestedKey = "skill_logits") -> None:
        super().__init__()
        if len(actors) < 1:
            raise ValueError("ActorEnsemble needs at least one actor")
        self.actors = torch.nn.ModuleList(actors)
        self.action_key, self.skill_logits_key = action_key, skill_logits_key
        self.in_keys = list(dict.fromkeys(k for a in actors for k in a.in_keys))
        self.out_keys = list(actors[0].out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        outs = [actor(tensordict.copy()) for actor in self.actors]
        out = outs[0]
        out.set(self.action_key, torch.stack([o.get(self.action_key) for o in outs]).mean(0))
        logits = [o.get(self.skill_logits_key, None) for o in outs]
        if all(x is not None for x in logits):
            log_p = torch.stack([x.log_softmax(-1) for x in logits])
            out.set(self.skill_logits_key, log_p.logsumexp(0) - math.log(len(logits)))
        return out
