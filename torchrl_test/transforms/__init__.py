"""TorchRL transforms for goal-conditioned sub-skill data: rewards and hindsight relabeling."""

from torchrl_test.transforms.relabel import STRATEGIES, HindsightRelabel, suffix_sum, window_mask
from torchrl_test.transforms.reward import GoalConditionedReward

__all__ = ["GoalConditionedReward", "HindsightRelabel", "STRATEGIES", "suffix_sum", "window_mask"]
