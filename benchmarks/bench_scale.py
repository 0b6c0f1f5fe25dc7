"""Scaling out: collection throughput (1 and 2 local workers, Ray actors) and DDP training samples/s.

``python -m benchmarks.bench_scale`` prints one JSON line:

- ``collect``: episodes/s and steps/s of ``collect_dataset`` for ``--episodes`` square-table
  episodes with the local backend (1 and 2 worker processes) and the Ray backend (2 actors on a
  local Ray cluster started for the run; ``null`` with the reason when ray is not installed),
  end to end (start-up included: Ray's cluster start is most of it) and in the steady state (after
  the first wave of one episode per worker); ``scaling_efficiency`` is the 2-worker steady rate over twice
  the 1-worker rate;
- ``train``: windows/s of data-parallel training (``torchrun``, gloo, one intra-op thread per
  rank) at the recipes' default model and batch (``recipes/config/training.yaml``: TEST's network,
  ``data.batch_size`` windows of ``data.context_length`` steps per rank, each rank sampling its own
  shard of window ends), with 1 and 2 ranks, and one process with 2 threads (the same cores,
  without DDP); ``scaling_efficiency``
  is the 2-rank rate over twice the 1-rank rate (weak scaling: the global batch doubles);
- ``cpu_count`` and ``load_average`` (on a shared machine timings compare only at similar load).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import report

ROOT = Path(__file__).resolve().parents[1]


def _collect(path: Path, episodes: int, workers: int, backend: str) -> dict:
    from torchrl_test.data import collect_dataset, read_manifest

    start = time.perf_counter()
    collect_dataset(path, num_episodes=episodes, num_workers=workers, seed=0, progress=False, backend=backend)
    seconds = time.perf_counter() - start
    manifest = read_manifest(path)
    session, counts = manifest["sessions"][-1], manifest["counts"]
    steady_s = session["seconds"] - session["first_episode_seconds"]
    return {
        "backend": backend,
        "workers": workers,
        "episodes": counts["episodes"],
        "steps": counts["steps"],
        "seconds": round(seconds, 3),
        "episodes_per_s": round(counts["episodes"] / seconds, 3),
        "steps_per_s": round(counts["steps"] / seconds, 1),
        "startup_s": session["first_episode_seconds"],
        # After the first wave (one episode per worker, which all arrive together).
        "steady_episodes_per_s": round((counts["episodes"] - workers) / steady_s, 3) if steady_s > 0 else None,
    }


def bench_collect(episodes: int) -> dict:
    from torchrl_test.data.distributed import ray_available

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out[f"local_{workers}"] = _collect(Path(tmp) / f"local{workers}", episodes, workers, "local")
        if ray_available():
            out["ray_2"] = _collect(Path(tmp) / "ray2", episodes, 2, "ray")
        else:
            out["ray_2"] = None
            out["ray_skipped"] = "ray is not installed: pip install 'torchrl_test[ray]'"
    one, two = out["local_1"]["steady_episodes_per_s"], out["local_2"]["steady_episodes_per_s"]
    out["scaling_efficiency"] = round(two / (2 * one), 3) if one and two else None
    if out["ray_2"] and one and out["ray_2"]["steady_episodes_per_s"]:
        out["ray_scaling_efficiency"] = round(out["ray_2"]["steady_episodes_per_s"] / (2 * one), 3)
    return out


def _train_worker(batches: int, warmup: int, out: str) -> None:
    """One rank of the training benchmark (run under torchrun)."""
    import torch

    from recipes.utils import load_config
    from torchrl_test.data import window_replay_buffer
    from torchrl_test.data.synthetic import synthetic_trajectories
    from torchrl_test.modules import TESTModel
    from torchrl_test.objectives import TESTLoss
    from torchrl_test.trainers import make_offline_trainer
    from torchrl_test.trainers.distributed import init_distributed

    ctx = init_distributed("gloo", device="cpu")
    training = load_config("training")
    context, batch = int(training["data"]["context_length"]), int(training["data"]["batch_size"])
    steps = synthetic_trajectories(16, seed=0)
    model = TESTModel.from_example(steps[:2], context_length=context, seed=0, **training["models"]["test"])
    loss = TESTLoss(model.make_actor(ensemble=True))
    windows = window_replay_buffer(steps, context, batch, num_shards=ctx.world_size, shard=ctx.rank)
    trainer = make_offline_trainer(loss, windows, num_batches=warmup + batches, warmup_steps=1, progress_bar=False,
                                   seed=0)
    stamps = []
    trainer.register_op("post_steps", lambda: stamps.append(time.perf_counter()))
    trainer.train()
    if ctx.is_main:
        seconds = stamps[-1] - stamps[warmup - 1]
        samples = batches * batch * ctx.world_size
        Path(out).write_text(json.dumps({
            "ranks": ctx.world_size, "threads_per_rank": torch.get_num_threads(), "batches": batches,
            "global_batch": batch * ctx.world_size, "seconds": round(seconds, 3),
            "samples_per_s": round(samples / seconds, 1),
        }))
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def _train_run(ranks: int, threads: int, batches: int, warmup: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "train.json"
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={ranks}", "--master_port",
               str(29400 + os.getpid() % 1000 + ranks), "-m", "benchmarks.bench_scale", "--train-worker",
               "--batches", str(batches), "--warmup", str(warmup), "--out", str(out)]
        subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, text=True)
        return json.loads(out.read_text())


def bench_train(batches: int, warmup: int) -> dict:
    runs = {"ranks_1": _train_run(1, 1, batches, warmup), "ranks_2": _train_run(2, 1, batches, warmup),
            "one_process_2_threads": _train_run(1, 2, batches, warmup)}
    one, two = runs["ranks_1"]["samples_per_s"], runs["ranks_2"]["samples_per_s"]
    runs["scaling_efficiency"] = round(two / (2 * one), 3)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per collection run")
    parser.add_argument("--batches", type=int, default=8, help="timed training batches per run")
    parser.add_argument("--warmup", type=int, default=2, help="untimed training batches first")
    parser.add_argument("--train-worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.train_worker:
        _train_worker(args.batches, args.warmup, args.out)
        return
    collect = bench_collect(args.episodes)
    train = bench_train(args.batches, args.warmup)
    report("bench_scale", collect=collect, train=train, cpu_count=os.cpu_count(),
           load_average=round(os.getloadavg()[0], 2))


if __name__ == "__main__":
    main()
