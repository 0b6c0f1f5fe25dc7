"""A tiny goal-reaching env for the transforms' env checks (no simulator)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class PointGoalEnv(EnvBase):
    """A point that moves by its action towards a fixed goal; the base reward is always zero."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(
            state=Composite(achieved=Unbounded(shape=(2,))),
            goal=Unbounded(shape=(2,)),
            skill=Categorical(5, shape=(), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict=None):
        return TensorDict(
            {"state": {"achieved": torch.zeros(2)}, "goal": torch.tensor([0.3, 0.0]), "skill": torch.tensor(1)},
            batch_size=[],
        )

    def _step(self, tensordict):
        achieved = tensordict["state", "achieved"] + 0.1 * tensordict["action"]
        return TensorDict(
            {
                "state": {"achieved": achieved},
                "goal": tensordict["goal"],
                "skill": tensordict["skill"],
                "reward": torch.zeros(1),
                "done": torch.zeros(1, dtype=torch.bool),
                "terminated": torch.zeros(1, dtype=torch.bool),
            },
            batch_size=[],
        )

    def _set_seed(self, seed):
        return seed


@pytest.fixture
def point_env():
    return PointGoalEnv()
