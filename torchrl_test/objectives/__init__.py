"""TorchRL loss modules of TEST.

- :class:`STMLoss`: negative log-likelihood of the next skill (Skill Transition Model);
- :class:`TEPOLoss`: action negative log-likelihood minus ``lambda`` times the entropy (Tactile
  Ensemble Policy Optimization), ``lambda`` fixed or learned;
- :class:`TESTLoss`: both from one forward pass of the TEST model, joint or alternating.

All read their tensordict keys through ``_AcceptedKeys`` (:meth:`~torchrl.objectives.LossModule.set_keys`),
respect the ``"mask"`` padding entry of context windows and support ``reduction``.
"""

from torchrl_test.objectives.common import REDUCTIONS, EntropyWeight, SequenceLossBase
from torchrl_test.objectives.stm import STMLoss, skill_transition_terms
from torchrl_test.objectives.stm_tepo import MODES, TESTLoss
from torchrl_test.objectives.tepo import TEPOLoss, action_terms

__all__ = [
    "EntropyWeight",
    "MODES",
    "REDUCTIONS",
    "STMLoss",
    "SequenceLossBase",
    "TEPOLoss",
    "TESTLoss",
    "action_terms",
    "skill_transition_terms",
]
