"""`make demo`: the end-to-end slice of the pipeline that has landed so far.

Runs the heuristic skill policies, chained by their finite state machine, on the square table in
the tactile assembly cell (the TorchRL env), and prints, per episode, the policy steps spent in
each skill and whether the leg was assembled. Later stages extend this script.
"""

from __future__ import annotations

import argparse
import collections
import time

import torch

from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.skills import SKILL_NAMES


def scripted_assembly(furniture: str = "square_table", episodes: int = 3, seed: int = 0) -> list[dict]:
    """Heuristic assemblies of ``furniture``: per-episode success, steps and steps per skill."""
    env = FurnitureEnv(furniture, seed=seed)
    results = []
    for episode in range(episodes):
        env.set_seed(seed + episode)
        policy = HeuristicPolicy(furniture, seed=seed + episode)
        with torch.no_grad():
            td = env.rollout(env.task.config.max_steps, policy, break_when_any_done=True)
        per_skill = collections.Counter(SKILL_NAMES[z] for z in td["skill"].tolist())
        results.append({
            "episode": episode,
            "success": bool(td["next", "success"][-1]),
            "steps": td.shape[0],
            "per_skill": {name: per_skill.get(name, 0) for name in SKILL_NAMES},
            "thread_depth_mm": 1e3 * float(td["next", "state", "thread_depth"][-1]),
        })
    env.close()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--furniture", default="square_table")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start = time.perf_counter()
    results = scripted_assembly(args.furniture, args.episodes, args.seed)
    print(f"Scripted one-leg assembly of the {args.furniture} (heuristic skill policies + FSM)")
    header = "episode  success  steps  " + "  ".join(f"{name:>6s}" for name in SKILL_NAMES) + "  thread(mm)"
    print(header)
    for r in results:
        skills = "  ".join(f"{r['per_skill'][name]:6d}" for name in SKILL_NAMES)
        print(f"{r['episode']:7d}  {str(r['success']):>7s}  {r['steps']:5d}  {skills}  {r['thread_depth_mm']:10.2f}")
    rate = sum(r["success"] for r in results) / len(results)
    print(f"success rate {rate:.2f}, mean steps {sum(r['steps'] for r in results) / len(results):.1f}, "
          f"{time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
