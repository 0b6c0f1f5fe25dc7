"""Cost of the full multimodal cell against raw ``mujoco.mj_step`` on the same compiled model.

For each embodiment: a heuristic episode runs through the task (100 Hz controller, 30 Hz tactile
with contact shear, 15 Hz vision with ray-cast occlusion, safety monitor) and through the TorchRL
env; the same model is then stepped raw from the same states. Printed: control ticks/s, policy
steps/s, the real-time factor, and the task/raw cost ratio per control tick.
"""

from __future__ import annotations

import copy
import time

import mujoco
import numpy as np
import torch

from benchmarks.common import report
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv


def bench(embodiment: str, furniture: str = "square_table", episodes: int = 3) -> dict:
    torch.set_num_threads(1)
    env = FurnitureEnv(furniture, embodiment, seed=0)
    cell = env.task.cell
    ticks = steps = 0
    sim_time = wall = 0.0
    snapshots = []
    for ep in range(episodes):
        env.set_seed(ep)
        policy = HeuristicPolicy(furniture, seed=ep)
        start_wall = time.perf_counter()
        td = env.rollout(80, policy, break_when_any_done=True)
        wall += time.perf_counter() - start_wall
        steps += td.shape[0]
        sim_time += cell.data.time
        ticks += int(round(cell.data.time / cell.config.control_dt))
        snapshots.append(copy.copy(cell.data))
    # Raw physics: the same model stepped from the final states of the episodes.
    raw_steps = 0
    raw_wall = 0.0
    for data in snapshots:
        start = time.perf_counter()
        for _ in range(2000):
            mujoco.mj_step(cell.model, data)
        raw_wall += time.perf_counter() - start
        raw_steps += 2000
    raw_tick_s = raw_wall / raw_steps * cell._substeps
    task_tick_s = wall / ticks
    return {
        "ticks_per_s": ticks / wall,
        "policy_steps_per_s": steps / wall,
        "real_time_factor": sim_time / wall,
        "raw_physics_steps_per_s": raw_steps / raw_wall,
        "raw_ticks_per_s": 1.0 / raw_tick_s,
        "task_over_raw_ratio": task_tick_s / raw_tick_s,
        "ticks_per_policy_step": ticks / steps,
    }


def main() -> None:
    figures = {emb: bench(emb) for emb in ("floating", "jaco")}
    report("env", furniture="square_table", threads=1, **{f"{emb}_{k}": round(v, 3) for emb, f in figures.items()
                                                          for k, v in f.items()},
           goal="task_over_raw_ratio <= 1.3 and real_time_factor >= 50")


if __name__ == "__main__":
    main()
