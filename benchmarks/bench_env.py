"""Cost of the full multimodal cell against raw ``mujoco.mj_step`` on the same compiled model.

For each embodiment, heuristic episodes are recorded, then their actions are replayed through
the TorchRL env (100 Hz controller, 30 Hz tactile with contact shear, 15 Hz vision with ray-cast
occlusion, safety monitor, observations and rewards). Before each policy step the physics state
is copied, and the same compiled model is stepped raw from it as many times as the step took,
so the baseline meets the same contacts. Printed: control ticks/s, policy steps/s, the real-time
factor, and the cost ratio of the task over raw physics.
"""

from __future__ import annotations

import copy
import time

import mujoco
import torch
from torchrl.envs.utils import step_mdp

from benchmarks.common import report
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv


def bench(embodiment: str, furniture: str = "square_table", episodes: int = 3) -> dict:
    torch.set_num_threads(1)
    env = FurnitureEnv(furniture, embodiment, seed=0)
    cell = env.task.cell
    # Record heuristic episodes once, then time their actions replayed (the policy's own cost is
    # not the task's); the replay is deterministic, so it meets the same states.
    recorded = []
    for ep in range(episodes):
        env.set_seed(ep)
        recorded.append(env.rollout(80, HeuristicPolicy(furniture, seed=ep), break_when_any_done=True).select("action", "skill"))
    ticks = steps = 0
    sim_time = wall = raw_wall = 0.0
    raw_steps = 0
    for ep, actions in enumerate(recorded):
        env.set_seed(ep)
        td = env.reset()
        for i in range(actions.shape[0]):
            snapshot, t0 = copy.copy(cell.data), cell.data.time
            start = time.perf_counter()
            td = step_mdp(env.step(td.update(actions[i])))
            wall += time.perf_counter() - start
            # Raw physics baseline: the same model stepped as many times from the same state.
            n = int(round((cell.data.time - t0) / cell.model.opt.timestep))
            start = time.perf_counter()
            for _ in range(n):
                mujoco.mj_step(cell.model, snapshot)
            raw_wall += time.perf_counter() - start
            raw_steps += n
        steps += actions.shape[0]
        sim_time += cell.data.time
        ticks += int(round(cell.data.time / cell.config.control_dt))
    raw_tick_s = raw_wall / raw_steps * cell._substeps
    task_tick_s = wall / ticks
    return {
        "ticks_per_s": ticks / wall,
        "policy_steps_per_s": steps / wall,
        "real_time_factor": sim_time / wall,
        "raw_physics_steps_per_s": raw_steps / raw_wall,
        "raw_real_time_factor": 1.0 / raw_tick_s * cell.config.control_dt,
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
