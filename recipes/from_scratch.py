"""A small run of the whole pipeline from scratch: ``python -m recipes.from_scratch`` (about 5-10 minutes on 2 cores).

1. a scripted assembly: the heuristic skill policies, chained by their finite state machine, on
   the square table in the tactile cell (per-episode steps in each skill);
2. collect a small heuristic dataset on the square table;
3. train TEST and one baseline (LSTM+GMM) briefly on it;
4. evaluate them and the heuristic on the square table (in distribution) and the stool (zero-shot)
   on the same fixed initial states, and print Table 1's layout.

The full reproduction is ``python -m recipes.reproduce`` (see ``docs/results.rst``). Rerunning the
run reuses what it already wrote under ``--results-dir`` (delete the folder for a fresh run). Its TEST
trains for minutes on a small dataset and assembles few legs: ``make demo`` shows the
reproduction's own policy instead (``recipes/demo.py``).
"""

from __future__ import annotations

import argparse
import collections
import time

import torch

from recipes.reproduce import run
from recipes.utils import load_config
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.evaluation import MAX_STEPS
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


def print_scripted(furniture: str, results: list[dict], seconds: float) -> None:
    print(f"Scripted one-leg assembly of the {furniture} (heuristic skill policies + FSM)")
    print("episode  success  steps  " + "  ".join(f"{name:>6s}" for name in SKILL_NAMES) + "  thread(mm)")
    for r in results:
        skills = "  ".join(f"{r['per_skill'][name]:6d}" for name in SKILL_NAMES)
        print(f"{r['episode']:7d}  {str(r['success']):>7s}  {r['steps']:5d}  {skills}  {r['thread_depth_mm']:10.2f}")
    rate = sum(r["success"] for r in results) / len(results)
    print(f"success rate {rate:.2f}, mean steps {sum(r['steps'] for r in results) / len(results):.1f}, "
          f"{seconds:.1f} s\n")


def small_config(args: argparse.Namespace) -> dict:
    """The reproduction's configuration (``recipes/config/reproduce.yaml``), scaled to a quickstart."""
    return load_config("reproduce", [
        f"results_dir={args.results_dir}",
        f"dataset.path={args.dataset}",
        "dataset.num_segments=null",
        f"dataset.num_episodes={args.collect_episodes}",
        "methods=[lstm_gmm,test,heuristic]",
        f"seeds=[{args.seed}]",
        f"train.num_batches={args.batches}",
        f"optim.warmup_steps={min(100, args.batches // 10)}",
        f"eval.episodes={args.eval_episodes}",
        "noise.levels_cm=[]",
        "figures.tsne_episodes=0",
        "figures.videos=false",
        f"progress={not args.quiet}",
    ])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results-dir", default="results/from_scratch")
    parser.add_argument("--dataset", default="datasets/from_scratch")
    parser.add_argument("--collect-episodes", type=int, default=60)
    parser.add_argument("--batches", type=int, default=800)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--scripted-episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.scripted_episodes > 0:
        t = time.perf_counter()
        print_scripted("square_table", scripted_assembly("square_table", args.scripted_episodes, args.seed),
                       time.perf_counter() - t)
    report = run(small_config(args))
    print(f"finished in {time.perf_counter() - start:.0f} s (AR: return normalized by the heuristic's; "
          f"ASR: success rate; AS: policy steps, failures at {MAX_STEPS}). Full run: python -m recipes.reproduce")
    return report


if __name__ == "__main__":
    main()
