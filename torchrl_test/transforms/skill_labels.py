"""Skill labels held constant: the data of a policy that is given no skill information.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"skill": torch.tensor([0, 1, 2]), "next_skill": torch.tensor([1, 2, 3])}, [3])
    >>> ConstantSkill()(td)["skill"].tolist()
    [0, 0, 0]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_test.skills import NUM_SKILLS, Skill

__all__ = ["ConstantSkill"]


class ConstantSkill(Transform):
    """Writes ``skill`` into every ``keys`` entry present (default: the step's and the next skill labels).

    On data (a replay buffer's samples) only: a policy trained on its output never sees which
    skill a step belongs to, and is deployed announcing ``skill`` at every step
    (:class:`~torchrl_test.modules.HierarchicalPolicy` with ``condition_on_skill=False``).
    """

    def __init__(self, skill: int = int(Skill.PICK), keys: Sequence[NestedKey] = ("skill", "next_skill")) -> None:
        if not 0 <= int(skill) < NUM_SKILLS:
            raise ValueError(f"ConstantSkill: skill must lie in [0, {NUM_SKILLS}), got {skill}")
        super().__init__(in_keys=list(keys), out_keys=list(keys))
        self.skill = int(skill)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is not None:
                tensordict.set(key, torch.full_like(value, self.skill))
        return tensordict

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase) or getattr(container, "parent", None) is not None:
            raise ValueError(f"{type(self).__name__} rewrites the skill labels of stored data and cannot be appended "
                             "to an env; use it on a replay buffer's samples (rb.append_transform) or call it on data.")
        super().set_container(container)
