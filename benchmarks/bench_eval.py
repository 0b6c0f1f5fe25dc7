"""Evaluation throughput: episodes/s of TEST's hierarchical policy against the heuristic.

Both run on the same fixed initial states of the square table (one thread). The learned policy
is a checkpoint when ``--checkpoint`` is given (e.g. ``results/reproduce/checkpoints/test_seed0.pt``),
else a TEST model of the reproduction's size and preprocessing (``recipes/config/training.yaml``)
trained for a few batches on synthetic data (its
speed does not depend on training, its episode lengths do: compare ``policy_steps_per_s``).
Printed: episodes/s and policy steps/s of each, the per-step decision latency of the learned
policy (the median of single calls on a full window, one thread; goal: <= 2 ms on an idle
machine), and the cost ratio of a learned step over a heuristic step (env included); and the
decision latency of an ensemble (the reproduction's TEST row "ensemble of seeds": the
``--ensemble`` paths, else ``--ensemble-size`` copies of the one policy's checkpoint, which cost
the same per step) against the one policy's (goal: <= 1.5), batched
(:class:`~torchrl_test.modules.StackedTEST`) and with its members called one by one. The
policies' calls alternate, so the machine's load weighs on each alike; ``load_average`` says how
loaded it was.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import torch

from benchmarks.common import peak_rss_mib, report
from recipes.utils import load_config, training_sections
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.evaluation import evaluate_policy, initial_state_list, make_eval_env
from torchrl_test.methods import load_policy, train_method
from torchrl_test.modules import ActorEnsemble


def _timed(policy, states) -> dict:
    start = time.perf_counter()
    episodes = evaluate_policy(policy, "square_table", states, progress=False)
    wall = time.perf_counter() - start
    steps = sum(e["episode_steps"] for e in episodes)
    return {"episodes_per_s": len(episodes) / wall, "policy_steps_per_s": steps / wall, "steps": steps,
            "success": sum(e["success"] for e in episodes) / len(episodes)}


def decision_latencies(policies: dict, td, calls: int) -> dict[str, float]:
    """Median seconds of one decision of each policy on (a copy of) ``td``, the calls alternating."""
    samples = {name: [] for name in policies}
    for _ in range(10):  # warm-up: the windows fill
        for policy in policies.values():
            policy(td.clone())
    for _ in range(calls):
        for name, policy in policies.items():
            step = td.clone()
            start = time.perf_counter()
            policy(step)
            samples[name].append(time.perf_counter() - start)
    return {name: statistics.median(s) for name, s in samples.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--ensemble", nargs="*", default=None, help="checkpoints deployed as one ensemble")
    parser.add_argument("--ensemble-size", type=int, default=3, help="copies of the checkpoint when --ensemble is not given")
    parser.add_argument("--calls", type=int, default=300, help="timed decisions per policy")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    states = initial_state_list("square_table", args.episodes, seed=1234)
    path = args.checkpoint
    if path is None:
        training = training_sections(load_config("training", ["train.num_batches=2", "data.batch_size=8"]))
        path = train_method("test", synthetic_trajectories(8, seed=0), tempfile.mkdtemp() + "/test.pt", training)
    members = args.ensemble or [path] * args.ensemble_size
    policy = load_policy(path)
    heuristic = _timed(HeuristicPolicy("square_table", seed=0), states)
    learned = _timed(policy, states)
    # decision latency alone: the policy on a recorded observation (in its transformed env), window full
    env = make_eval_env("square_table", transform=policy.env_transform, seed=0, initial_states=states[:1])
    td = env.reset()
    for _ in range(policy.context_length):
        td = env.step(policy(td))["next"].clone()
    env.close()

    ensemble = load_policy(members)
    looped = load_policy(members)
    looped.actor = ActorEnsemble(list(looped.actor.actors), batched=False)  # the members one by one
    latencies = decision_latencies({"one": policy, "ensemble": ensemble, "looped": looped}, td, args.calls)
    latency, ensemble_latency, looped_latency = (latencies[k] for k in ("one", "ensemble", "looped"))
    report("eval", furniture="square_table", episodes=args.episodes, threads=1,
           checkpoint=args.checkpoint or "synthetic-trained TEST (recipes/config/training.yaml's models.test)",
           learned_episodes_per_s=round(learned["episodes_per_s"], 3),
           learned_policy_steps_per_s=round(learned["policy_steps_per_s"], 2),
           learned_success=learned["success"],
           heuristic_episodes_per_s=round(heuristic["episodes_per_s"], 3),
           heuristic_policy_steps_per_s=round(heuristic["policy_steps_per_s"], 2),
           heuristic_success=heuristic["success"],
           learned_decision_latency_ms=round(1e3 * latency, 3),
           ensemble_size=len(members),
           ensemble_batched=ensemble.actor.batched,
           ensemble_decision_latency_ms=round(1e3 * ensemble_latency, 3),
           latency_ratio_ensemble_over_one=round(ensemble_latency / latency, 3),
           ensemble_looped_decision_latency_ms=round(1e3 * looped_latency, 3),
           latency_ratio_looped_ensemble_over_one=round(looped_latency / latency, 3),
           load_average=round(os.getloadavg()[0], 2),
           step_cost_ratio_learned_over_heuristic=round(heuristic["policy_steps_per_s"] / learned["policy_steps_per_s"], 3),
           peak_rss_mib=round(peak_rss_mib(), 1))


if __name__ == "__main__":
    main()
