"""``make demo``: the reproduction's TEST policy against its demonstrator, in about a minute and a half on 2 cores.

1. the TEST policy shipped with the package (``load_policy("pretrained:test")``, seed 0 of the
   reproduction) and the demonstrator that collected its data, on the same seeded initial states
   of the square table (in distribution) and the stool (never in the data): a small table with
   the paper's columns, and the steps of the episodes each assembled;
2. a video of one TEST episode per furniture and a plot of that episode's touch against its
   skills, written to ``--results-dir``;
3. the commands that collect, train and reproduce from scratch.

The states are the first ``--episodes`` of the reproduction's evaluation states, so the table is
a slice of Table 1's seed-0 and heuristic cells (``docs/results.rst``). ``--furniture`` picks
other registered pieces (``--furniture-module my_pieces`` imports a module that registers yours
first).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from recipes.utils import load_config, log, make_heuristic
from torchrl_test.envs.observations import PROPRIO
from torchrl_test.envs.rendering import record_episode
from torchrl_test.evaluation import (
    RAW_OBSERVATION_KEY,
    TABLE_FURNITURE,
    check_furniture,
    episode_cap,
    evaluate_policy,
    import_furniture_modules,
    initial_state_list,
    make_eval_env,
    plot_tactile_episode,
)
from torchrl_test.evaluation.report import markdown_table1, table1_rows
from torchrl_test.methods import load_policy, pretrained_manifest

COMMANDS = """From scratch:
  python -m recipes.collect num_workers=2             # the 16,000-segment dataset (about 20 min)
  python -m recipes.train                             # TEST on it (about 8 min a seed)
  python -m recipes.evaluate policies=[outputs/train/policy.pt]
  python -m recipes.reproduce num_workers=2           # every table and figure of docs/results.rst (hours)
  python -m recipes.from_scratch                      # all of it scaled down (about 10 min; a weak policy)"""


def compare(policy, cfg: dict, episodes: int, progress: bool, furniture=TABLE_FURNITURE) -> dict:
    """TEST's and the demonstrator's episodes on the first ``episodes`` evaluation states of each of ``furniture``."""
    e = cfg["eval"]
    out = {}
    for f in furniture:
        states = initial_state_list(f, episodes, e["state_seed"])
        for name, actor in (("test", policy), ("heuristic", make_heuristic(cfg["dataset"], f))):
            label = f"{name} {f}" if progress else False
            out[(name, f)] = {0: evaluate_policy(actor, f, states, seed=e["env_seed"], progress=label)}
    return out


def assembled_steps(episodes: dict, furniture=TABLE_FURNITURE) -> str:
    """One line per piece of ``furniture``: how many episodes each assembled and their median steps."""
    lines = ["Assembled episodes (median steps):"]
    for f in furniture:
        parts = []
        for name, label in (("test", "TEST"), ("heuristic", "the demonstrator")):
            steps = sorted(e["steps"] for e in episodes[(name, f)][0] if e["success"])
            median = f"{np.median(steps):.0f} steps" if steps else "-"
            parts.append(f"{label} {len(steps)} of {len(episodes[(name, f)][0])} ({median})")
        lines.append(f"  {f.replace('_', ' ')}: " + ", ".join(parts))
    return "\n".join(lines)


def cap_of(furniture) -> int:
    """The episode cap of ``furniture``'s evaluation env (the step count of a failure)."""
    env = make_eval_env(furniture)
    cap = episode_cap(env)
    env.close()
    return cap


def show_episode(policy, furniture: str, state: dict, root: Path, seed: int) -> tuple[Path, Path, int, bool]:
    """A video of TEST's episode from ``state`` and the plot of its touch; returns both paths, its steps and success."""
    env = make_eval_env(furniture, transform=policy.env_transform, initial_states=[state], seed=seed)
    video, rollout = record_episode(env, policy, root / f"test_{furniture}.mp4")
    env.close()
    raw = ("next", RAW_OBSERVATION_KEY)
    figure = plot_tactile_episode(rollout[(*raw, "tactile")].numpy(), rollout["skill"].numpy(),
                                  root / f"tactile_{furniture}.png",
                                  pad_force=rollout[(*raw, "proprio")][:, PROPRIO.slice("pad_force")].numpy(),
                                  title=f"TEST on the {furniture.replace('_', ' ')}: touch per pad against its skills")
    return video, figure, rollout.shape[0], bool(rollout["next", "success"][-1])


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results-dir", default="results/demo", help="where the videos and plots go")
    parser.add_argument("--episodes", type=int, default=10, help="initial states per furniture")
    parser.add_argument("--no-video", action="store_true", help="skip the videos and touch plots")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--furniture", nargs="+", default=list(TABLE_FURNITURE), metavar="NAME",
                        help="registered pieces to compare on (default: the tables', %(default)s)")
    parser.add_argument("--furniture-module", action="append", default=None, metavar="MODULE",
                        help="import MODULE first (it registers pieces with torchrl_test.envs.register_furniture)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    try:
        import_furniture_modules(args.furniture_module, field="--furniture-module")
        furniture = [check_furniture(f) for f in args.furniture]
    except (ImportError, TypeError, ValueError) as e:
        parser.error(str(e))
    torch.set_num_threads(1)
    start = time.perf_counter()
    cfg = load_config("reproduce", [])
    manifest = pretrained_manifest("test")
    policy = load_policy("pretrained:test")
    log(f"TEST: the shipped policy (seed {manifest['seed']}, {manifest['train']['num_batches']} batches on "
        f"{manifest['dataset']['counts']['episodes']} demonstration episodes)")
    episodes = compare(policy, cfg, args.episodes, not args.quiet, furniture)
    references = {f: float(np.mean([e["return"] for e in episodes[("heuristic", f)][0]])) for f in furniture}
    rows = table1_rows(episodes, references, furniture)
    table = markdown_table1(rows, furniture)
    caps = sorted({cap_of(f) for f in furniture})
    print(f"\nTEST and its demonstrator on {args.episodes} states per furniture (state seed "
          f"{cfg['eval']['state_seed']}; failures counted at {' / '.join(map(str, caps))} steps)\n\n{table}")
    print(assembled_steps(episodes, furniture))
    if not args.no_video:
        root = Path(args.results_dir)
        for f in furniture:
            state = initial_state_list(f, 1, cfg["eval"]["state_seed"])[0]
            video, figure, steps, success = show_episode(policy, f, state, root, cfg["eval"]["env_seed"])
            log(f"{f}: TEST {'assembled' if success else 'did not assemble'} in {steps} steps; wrote {video} "
                f"and {figure}")
    print(f"\n{COMMANDS}\n")
    log(f"demo finished in {time.perf_counter() - start:.0f} s")
    return table


if __name__ == "__main__":
    main()
