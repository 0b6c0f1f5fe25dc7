"""TorchRL transforms for goal-conditioned sub-skill data: rewards, hindsight relabeling, and the
hole's frame for observations and actions (each skill's: the pick's stays the world's)."""

from torchrl_test.transforms.hole_frame import (
    WORLD_FRAME_SKILLS,
    HoleFrameActor,
    action_to_world,
    to_hole_frame,
    world_skills_of,
)
from torchrl_test.transforms.relabel import STRATEGIES, HindsightRelabel, suffix_sum, window_mask
from torchrl_test.transforms.reward import GoalConditionedReward

__all__ = ["GoalConditionedReward", "HindsightRelabel", "HoleFrameActor", "STRATEGIES", "WORLD_FRAME_SKILLS",
           "action_to_world", "suffix_sum", "to_hole_frame", "window_mask", "world_skills_of"]
