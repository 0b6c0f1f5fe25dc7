"""Cost of the full multimodal cell against raw ``mujoco.mj_step`` on the same compiled model.

For each embodiment, demonstrator episodes are recorded, then their actions are replayed
through ``env.rollout`` (what a collector runs: the 100 Hz controller, 30 Hz tactile with contact
shear, 15 Hz vision with ray-cast occlusion, safety monitor, observations, goals, rewards and
TorchRL's step bookkeeping). The replay is deterministic, so a second replay meets the same
states: there, before each policy step the physics state is copied, and the same compiled model
is stepped raw from it as many times as the step took, so the baseline meets the same contacts.

Printed, per embodiment: control ticks/s and the real-time factor of the env and of raw physics;
``env_over_raw`` (the env's wall time over raw physics of the same ticks), ``cell_over_raw``
(the controlled moves alone: controller, thread, tactile, camera and safety, over raw physics),
and ``step_overhead_ms``, what a policy step costs outside the physics' moves, split into the
task (action decoding, termination, goal, reward), the observation and its TensorDict, and the
rest (TorchRL's step and rollout bookkeeping, the env's input checks). The machine's speed can
move between runs: compare the ratios, or the milliseconds over a raw physics tick of the same
run (``10 / raw_real_time_factor`` ms).
"""

from __future__ import annotations

import copy
import functools
import time

import mujoco
import torch
from torchrl.envs.utils import step_mdp

from benchmarks.common import report
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv


class _Replay:
    """A policy that writes recorded actions in order: two ``set`` calls a step, the recorded
    tensors split beforehand, so the rollout's policy costs next to nothing."""

    def __init__(self, actions):
        self.actions, self.skills = actions["action"].unbind(0), actions["skill"].unbind(0)
        self.t = 0

    def __call__(self, td):
        td.set("action", self.actions[self.t])
        td.set("skill", self.skills[self.t])
        self.t += 1
        return td


def _timed(obj, name: str, totals: dict) -> None:
    """Accumulate the wall time of ``obj.name`` calls into ``totals[name]``."""
    fn = getattr(obj, name)
    totals[name] = 0.0

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] += time.perf_counter() - start

    setattr(obj, name, wrapper)


def _raw_physics(env, recorded) -> tuple[float, int]:
    """Raw ``mj_step`` wall time of the physics steps each recorded policy step took, from its state."""
    cell = env.task.cell
    wall, steps = 0.0, 0
    for ep, actions in enumerate(recorded):
        env.set_seed(ep)
        td = env.reset()
        for i in range(actions.shape[0]):
            snapshot, t0 = copy.copy(cell.data), cell.data.time
            td = step_mdp(env.step(td.update(actions[i])))
            n = int(round((cell.data.time - t0) / cell.model.opt.timestep))
            start = time.perf_counter()
            for _ in range(n):
                mujoco.mj_step(cell.model, snapshot)
            wall += time.perf_counter() - start
            steps += n
    return wall, steps


def bench(embodiment: str, furniture: str = "square_table", episodes: int = 3, steps: int = 80) -> dict:
    torch.set_num_threads(1)
    env = FurnitureEnv(furniture, embodiment, seed=0)
    cell = env.task.cell
    recorded = []
    for ep in range(episodes):
        env.set_seed(ep)
        recorded.append(env.rollout(steps, HeuristicPolicy(furniture, seed=ep), break_when_any_done=True)
                        .select("action", "skill"))
    raw_wall, raw_steps = _raw_physics(env, recorded)
    totals: dict[str, float] = {}
    _timed(cell, "move", totals)
    _timed(env.task, "step", totals)
    _timed(env, "_observe", totals)
    wall = sim_time = 0.0
    policy_steps = 0
    for ep, actions in enumerate(recorded):
        env.set_seed(ep)
        before = totals["_observe"]
        td = env.reset()  # outside the timing, as in the raw baseline
        totals["_observe"] = before
        start = time.perf_counter()
        out = env.rollout(actions.shape[0], _Replay(actions), auto_reset=False, tensordict=td,
                          break_when_any_done=False)
        wall += time.perf_counter() - start
        policy_steps += out.shape[0]
        sim_time += cell.data.time
    # Each episode's reset settles physics outside the policy steps; the raw baseline starts after it.
    ticks = raw_steps / cell._substeps
    raw_tick_s = raw_wall / ticks
    move, task, observe = totals["move"], totals["step"], totals["_observe"]
    return {
        "ticks_per_s": ticks / wall,
        "policy_steps_per_s": policy_steps / wall,
        "real_time_factor": sim_time / wall,
        "raw_real_time_factor": cell.config.control_dt / raw_tick_s,
        "env_over_raw": wall / raw_wall,
        "cell_over_raw": move / raw_wall,
        "step_overhead_ms": (wall - move) / policy_steps * 1e3,
        "task_ms": (task - move) / policy_steps * 1e3,
        "observation_ms": observe / policy_steps * 1e3,
        "rest_ms": (wall - task - observe) / policy_steps * 1e3,
        "ticks_per_policy_step": ticks / policy_steps,
    }


def main() -> None:
    figures = {emb: bench(emb) for emb in ("floating", "jaco")}
    report("env", furniture="square_table", threads=1, **{f"{emb}_{k}": round(v, 3) for emb, f in figures.items()
                                                          for k, v in f.items()},
           goal="cell_over_raw <= 1.3 floating, 1.5 jaco; step_overhead_ms <= 0.3")


if __name__ == "__main__":
    main()
