"""`make demo`: the end-to-end slice of the pipeline that has landed so far.

Today: the goal-conditioned reward of the paper evaluated on a hand-built approach to a goal.
Each pipeline issue extends this script (scripted assembly, collection, training, evaluation).
"""

import torch

from torchrl_test.skills import GOAL_DIM, SKILL_NAMES, Skill, goal_reward


def main() -> None:
    goal = torch.zeros(GOAL_DIM)
    goal[3] = goal[10] = 1.0
    steps = torch.linspace(0.2, 0.0, 6)
    achieved = goal.repeat(len(steps), 1)
    achieved[:, 7] = steps  # the leg approaches its goal along x
    rewards = goal_reward(achieved, goal, Skill.REACH)
    print("skills:", ", ".join(SKILL_NAMES))
    for x, r in zip(steps.tolist(), rewards.tolist(), strict=True):
        print(f"reach: leg {100 * x:5.1f} cm from goal -> reward {r:+.3f}")


if __name__ == "__main__":
    main()
