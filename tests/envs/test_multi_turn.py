"""Threads of several turns: the cell drives them, the demonstrator regrasps at one height along
the leg until they are home, and the step cap grows with the turns."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from tests.envs.conftest import grasp_leg, leg_above_hole, noise_free_heuristic
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.cell import AssemblyCell
from torchrl_test.envs.furniture import MAX_THREAD_TURNS, get_furniture
from torchrl_test.envs.geometry import axis_angle_quat, quat_mul, quat_rotate
from torchrl_test.envs.observations import PROPRIO
from torchrl_test.envs.scene import grasp_candidates, leg_geometry
from torchrl_test.envs.task import OneLegAssembly, TaskConfig, step_cap
from torchrl_test.evaluation.metrics import MAX_STEPS
from torchrl_test.skills import Skill


def threaded(turns: float, pitch: float = 0.004, **changes):
    """The square table with a thread of ``turns`` turns of ``pitch`` (stub and top as long and
    thick as the travel needs)."""
    travel = turns * pitch
    need = 0.008 + travel + 0.002
    return get_furniture("square_table").replace(
        name=f"thread_{turns:g}_turns", thread_pitch=pitch, thread_travel=travel,
        thread_length=max(0.026, need), top_size=(0.1625, 0.1625, max(0.031, need)), **changes)


def test_step_cap_is_300_for_the_built_in_pieces_and_grows_with_the_turns():
    assert step_cap("square_table") == step_cap("stool") == MAX_STEPS == 300
    caps = [step_cap(threaded(t)) for t in (1, 2, 3, 4, 5, MAX_THREAD_TURNS)]
    assert caps == [300, 400, 500, 650, 750, 900]
    assert step_cap(threaded(0.5)) == 300  # never under the built-in pieces' cap
    # The turns set it, not the pitch: 3 turns of 8 mm need what 3 turns of 4 mm do.
    assert step_cap(threaded(3, pitch=0.008)) == step_cap(threaded(3)) == 500
    assert all(c % 50 == 0 for c in caps)


def test_max_steps_none_is_the_pieces_cap_and_an_explicit_value_overrides_it():
    assert TaskConfig().max_steps is None
    config = TaskConfig()
    three = threaded(3)
    assert OneLegAssembly(three, config=config).config.max_steps == 500
    assert config.max_steps is None  # resolved in the task's copy: the same config serves another piece
    assert OneLegAssembly("stool", config=config).config.max_steps == 300
    assert FurnitureEnv(three).task.config.max_steps == 500
    assert FurnitureEnv(three, max_steps=40).task.config.max_steps == 40
    assert OneLegAssembly(three, config=TaskConfig(max_steps=120)).config.max_steps == 120
    for bad in (0, -3, 2.5, True, "300"):
        with pytest.raises(ValueError, match="TaskConfig.max_steps must be an integer >= 1"):
            TaskConfig(max_steps=bad).validate()


def test_a_three_turn_thread_is_assembled_by_a_scripted_sequence_of_cell_moves():
    # Insert, then screw and regrasp as a script would: twist the closed gripper to near the
    # wrist's stop following the pitch, release, back off, turn the wrist back, come down to the
    # leg's grasp point and close, until the thread is home (about seven regrasps).
    spec = threaded(3)
    cell = AssemblyCell(spec)
    cell.reset(np.random.default_rng(0))
    grasp_leg(cell)
    cell.move(*leg_above_hole(cell, height=0.01), 0.3)
    cell.move(*leg_above_hole(cell, height=-(spec.entry_depth + 0.0025)), 0.3)
    assert cell.engaged
    limit = cell.config.wrist_limit
    regrasps = 0
    while cell.thread_depth < spec.thread_travel - 0.5e-3 and regrasps < 10:
        while cell.wrist_twist > -limit + math.radians(40) and cell.thread_depth < spec.thread_travel - 0.5e-3:
            pos = cell.tcp_pos - [0, 0, spec.thread_pitch * 30 / 360]
            cell.move(pos, quat_mul(axis_angle_quat([0, 0, math.radians(-30)]), cell.tcp_quat), 0.3)
        if cell.thread_depth >= spec.thread_travel - 0.5e-3:
            break
        cell.move(cell.tcp_pos, cell.tcp_quat, -1.0)
        up = cell.tcp_pos + [0, 0, 0.008]
        cell.move(up, cell.tcp_quat, -1.0)
        cell.move(up, quat_mul(axis_angle_quat([0, 0, 0.9 * limit - cell.wrist_twist]), cell.tcp_quat), -1.0)
        grasp, _ = grasp_candidates(spec, cell.body_pose(cell.leg_body))
        cell.move(grasp, cell.tcp_quat, -1.0)
        cell.move(grasp, cell.tcp_quat, 0.3)
        assert cell.grasped
        regrasps += 1
    assert 5 <= regrasps < 10
    assert cell.engaged and cell.thread_depth == pytest.approx(spec.thread_travel, abs=0.5e-3)


def _regrasp_heights(rows, spec) -> torch.Tensor:
    """Where each regrasp closed, along the bar from the leg's grasp point (m, + towards its end):
    the tool after the first screw step that follows an adjust."""
    skills = rows["skill"]
    closes = torch.nonzero((skills[1:] == Skill.SCREW) & (skills[:-1] == Skill.ADJUST)).squeeze(-1) + 1
    axis = leg_geometry(spec)["bar_axis"]
    heights = []
    for t in closes.tolist():
        leg = rows["next", "state", "leg_pose"][t].double().numpy()
        tcp = PROPRIO.get(rows["next", "observation", "proprio"][t], "tcp_pos").double().numpy()
        grasp, _ = grasp_candidates(spec, leg)
        heights.append(float((tcp - grasp) @ quat_rotate(leg[3:], axis)))
    return torch.tensor(heights)


def test_the_nominal_demonstrator_regrasps_a_four_turn_thread_at_one_height_and_assembles_it():
    # Each regrasp used to come down to where the tool had released, and ended a millimetre
    # short of it (the tool lags its target; screw closes where the move ended): the grasp crept
    # up the bar by about 1 mm per regrasp until the pads left it after five, and the adjust
    # repeated for good. Aimed at the leg's grasp point, every regrasp closes within a
    # millimetre and a half of it.
    spec = threaded(4)
    env = FurnitureEnv(spec, seed=0)
    assert env.task.config.max_steps == step_cap(spec) == 650
    policy = HeuristicPolicy(spec, seed=1, config=noise_free_heuristic(), task_config=env.task.config)
    rows = env.rollout(env.task.config.max_steps, policy, break_when_any_done=True)
    assert bool(rows["next", "success"][-1]), float(rows["next", "state", "thread_depth"][-1])
    heights = _regrasp_heights(rows, spec)
    assert len(heights) >= 6, heights
    assert heights.abs().max() < 1.5e-3, heights
    assert heights.max() - heights.min() < 1e-3, heights
    assert len(rows) <= step_cap(spec) / 1.25


@pytest.mark.slow
@pytest.mark.parametrize("turns", [2, 3, 5])
def test_the_collecting_demonstrator_at_nominal_pace_assembles_threads_of_several_turns(turns):
    # The reproduction's collection settings (kicks, missed descents, noisy approaches) at the
    # nominal pace, on three collection states: assembled, within a quarter of margin of the cap.
    from torchrl_test.data.episodes import EpisodeRunner

    heuristic = dict(approach_noise=0.006, approach_angle_noise=0.052, perturb_prob=0.3, perturb_noise=0.006,
                     perturb_angle_noise=0.05, perturb_label="planned", reach_miss_prob=0.3, pace_range=(1.0, 1.0))
    spec = threaded(turns)
    runner = EpisodeRunner(spec, seed=0, heuristic=heuristic)
    assert runner.max_steps == step_cap(spec)
    for k in range(3):
        rows = runner(k)
        assert bool(rows["next", "success"][-1]), (k, len(rows))
        assert len(rows) <= step_cap(spec) / 1.25, (k, len(rows))


def test_a_config_shared_by_two_pieces_keeps_each_ones_cap():
    config = TaskConfig()
    caps = [FurnitureEnv(spec, task_config=config).task.config.max_steps for spec in (threaded(5), threaded(1))]
    assert caps == [750, 300] and config.max_steps is None
    assert dataclasses.asdict(config)["max_steps"] is None
