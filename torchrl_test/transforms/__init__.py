"""TorchRL transforms for goal-conditioned sub-skill data: rewards, hindsight relabeling, the
hole's frame for observations and actions (each skill's: the pick's stays the world's), the
dataset's standardization, and constant skill labels.

The frame and the standardization are used unchanged on a replay buffer in training
(:meth:`~torchrl.envs.transforms.Transform.forward` on samples) and on the env at deployment
(observations forward, the action back by :meth:`~torchrl.envs.transforms.Transform.inv`).
"""

from torchrl_test.transforms.hole_frame import FRAMES, WORLD_FRAME_SKILLS, HoleFrame, check_frame
from torchrl_test.transforms.normalization import (
    DEFAULT_IGNORE_FIELDS,
    DEFAULT_SQUASH_FIELDS,
    DatasetNorm,
    action_stats,
    ignored_entries,
    observation_stats,
    squashed_entries,
)
from torchrl_test.transforms.relabel import STRATEGIES, HindsightRelabel, suffix_sum, window_mask
from torchrl_test.transforms.reward import GoalConditionedReward
from torchrl_test.transforms.skill_labels import ConstantSkill

__all__ = ["DEFAULT_IGNORE_FIELDS", "DEFAULT_SQUASH_FIELDS", "FRAMES", "STRATEGIES", "WORLD_FRAME_SKILLS",
           "ConstantSkill", "DatasetNorm", "GoalConditionedReward", "HindsightRelabel", "HoleFrame", "action_stats",
           "check_frame", "ignored_entries", "observation_stats", "squashed_entries", "suffix_sum", "window_mask"]
