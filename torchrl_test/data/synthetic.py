"""Small synthetic trajectories in the dataset's schema, for tests, docs and benchmarks.

They are not demonstrations from the cell: the achieved state moves towards each segment's goal
along a straight line with noise, and actions point at the goal. What they share with the real
dataset is the *schema* (keys, shapes, dtypes, the meaning of ``segment``, ``goal``,
``skill_done`` and the rewards), so every stage downstream of the dataset can be developed and
tested without running the simulator.

Examples:
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> td = synthetic_trajectories(num_episodes=2, seed=0)
    >>> td["observation", "tactile"].shape[1:]
    torch.Size([2, 4, 9, 7])
    >>> bool((td["next", "skill_done"].squeeze(-1) == (td["segment"] != td["segment"].roll(-1))).all())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_test.envs.observations import ACTION_DIM, PROPRIO_DIM, VISION_DIM
from torchrl_test.skills import (
    ALPHA,
    GOAL_DIM,
    GOAL_FIELDS,
    NUM_SKILLS,
    R_PENALTY,
    Skill,
    goal_reward,
    segment_return_to_go,
)

__all__ = ["TACTILE_SHAPE", "synthetic_trajectories"]

#: The cell's taxel image per step: (pads, channels, rows, columns).
TACTILE_SHAPE = (2, 4, 9, 7)

# A one-leg assembly: pick, reach, insert, then screw/adjust cycles.
_SKILL_PLAN = (Skill.PICK, Skill.REACH, Skill.INSERT, Skill.SCREW, Skill.ADJUST, Skill.SCREW)


def _unit_quat(n: int, gen: torch.Generator) -> torch.Tensor:
    q = torch.zeros(n, 4)
    q[:, 0] = 1.0
    q = q + 0.05 * torch.randn(n, 4, generator=gen)
    return q / q.norm(dim=-1, keepdim=True)


def synthetic_trajectories(
    num_episodes: int = 4,
    *,
    min_segment_length: int = 2,
    max_segment_length: int = 8,
    seed: int = 0,
    r_penalty: float = R_PENALTY,
    alpha: float = ALPHA,
) -> TensorDict:
    """A flat ``[N]`` TensorDict of ``num_episodes`` episodes, episodes and segments contiguous.

    Keys: ``("observation", "proprio" | "vision" | "tactile")``, ``"action"``, ``"skill"``,
    ``"next_skill"``, ``"segment"``, ``"episode"``, ``"timestep"``, ``"goal"``,
    ``("state", "achieved")``, ``"return_to_go"``, and under ``"next"``:
    ``("state", "achieved")``, ``"reward"``, ``"skill_done"``, ``"done"``, ``"terminated"``,
    ``"truncated"``, ``"success"``. The goal of a segment is the achieved state at its last step,
    where ``skill_done`` is set; rewards follow :func:`torchrl_test.skills.goal_reward`, and the
    reward-to-go sums them to the segment's end.
    """
    gen = torch.Generator().manual_seed(seed)
    rows = []
    segment_id = 0
    for episode in range(num_episodes):
        achieved = torch.zeros(GOAL_DIM)
        achieved[3:7] = _unit_quat(1, gen)[0]
        achieved[10:14] = _unit_quat(1, gen)[0]
        t = 0
        ep_rows = []
        for k, skill in enumerate(_SKILL_PLAN):
            length = int(torch.randint(min_segment_length, max_segment_length + 1, (1,), generator=gen))
            goal = achieved.clone()
            goal[GOAL_FIELDS["ee_pos"][0] : GOAL_FIELDS["ee_pos"][1]] += 0.05 * torch.randn(3, generator=gen)
            goal[GOAL_FIELDS["leg_pos"][0] : GOAL_FIELDS["leg_pos"][1]] += 0.05 * torch.randn(3, generator=gen)
            goal[14] += 0.002 * (skill == Skill.SCREW)
            start = achieved.clone()
            next_skill = _SKILL_PLAN[k + 1] if k + 1 < len(_SKILL_PLAN) else skill
            for i in range(length):
                frac = (i + 1) / length
                nxt = start + frac * (goal - start)
                if i < length - 1:
                    nxt = nxt + 0.002 * torch.randn(GOAL_DIM, generator=gen)
                for a, b in (GOAL_FIELDS["ee_quat"], GOAL_FIELDS["leg_quat"]):
                    nxt[a:b] = nxt[a:b] / nxt[a:b].norm()
                done_skill = i == length - 1
                direction = (goal - achieved)[:ACTION_DIM]
                action = (direction / (direction.abs().max() + 1e-6)).clamp(-1, 1)
                ep_rows.append(
                    dict(
                        achieved=achieved.clone(),
                        next_achieved=nxt.clone(),
                        goal=goal.clone(),
                        skill=int(skill),
                        next_skill=int(next_skill),
                        segment=segment_id,
                        timestep=t,
                        skill_done=done_skill,
                        action=action + 0.05 * torch.randn(ACTION_DIM, generator=gen),
                    )
                )
                achieved = nxt
                t += 1
            segment_id += 1
        n = len(ep_rows)
        goal = torch.stack([r["goal"] for r in ep_rows])
        next_achieved = torch.stack([r["next_achieved"] for r in ep_rows])
        skill = torch.tensor([r["skill"] for r in ep_rows])
        skill_done = torch.tensor([r["skill_done"] for r in ep_rows]).unsqueeze(-1)
        reward = goal_reward(
            next_achieved, goal, skill, r_penalty=r_penalty, alpha=alpha, reached=skill_done.squeeze(-1)
        ).unsqueeze(-1)
        last = torch.zeros(n, 1, dtype=torch.bool)
        last[-1] = True
        proprio = torch.cat(
            [torch.stack([r["achieved"] for r in ep_rows])[:, :7], torch.randn(n, PROPRIO_DIM - 7, generator=gen)], -1
        )
        vision = torch.cat(
            [torch.stack([r["achieved"] for r in ep_rows])[:, 7:14], torch.randn(n, VISION_DIM - 7, generator=gen)], -1
        )
        rows.append(
            TensorDict(
                {
                    "observation": {
                        "proprio": proprio,
                        "vision": vision,
                        "tactile": torch.rand(n, *TACTILE_SHAPE, generator=gen),
                    },
                    "state": {"achieved": torch.stack([r["achieved"] for r in ep_rows])},
                    "action": torch.stack([r["action"] for r in ep_rows]).clamp(-1, 1),
                    "skill": skill,
                    "next_skill": torch.tensor([r["next_skill"] for r in ep_rows]),
                    "segment": torch.tensor([r["segment"] for r in ep_rows]),
                    "episode": torch.full((n,), episode),
                    "timestep": torch.tensor([r["timestep"] for r in ep_rows]),
                    "goal": goal,
                    "return_to_go": segment_return_to_go(reward, torch.tensor([r["segment"] for r in ep_rows])),
                    "next": {
                        "state": {"achieved": next_achieved},
                        "reward": reward,
                        "skill_done": skill_done,
                        "done": last.clone(),
                        "terminated": last.clone(),
                        "truncated": torch.zeros(n, 1, dtype=torch.bool),
                        "success": last.clone(),
                    },
                },
                batch_size=[n],
            )
        )
    td = torch.cat(rows, 0)
    assert int(td["skill"].max()) < NUM_SKILLS
    return td
