"""Physical behaviour of the cell through its public API."""

import math

import numpy as np
import pytest
import torch

from tests.envs.conftest import grasp_leg, leg_above_hole, noise_free_heuristic
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv, SafetyRule
from torchrl_test.envs.geometry import axis_angle_quat, quat_conj, quat_mul, quat_rotate


def engage(cell):
    grasp_leg(cell)
    cell.move(*leg_above_hole(cell, height=0.01), 0.3)
    # Aim past the entry: the controller stops within its 2 mm tolerance.
    pos, quat = leg_above_hole(cell, height=-(cell.spec.entry_depth + 0.0025))
    cell.move(pos, quat, 0.3)
    assert cell.engaged
    return quat


def twist(cell, degrees, grip=0.3):
    pitch = cell.spec.thread_pitch
    pos = cell.tcp_pos - [0, 0, pitch * abs(degrees) / 360]
    return cell.move(pos, quat_mul(axis_angle_quat([0, 0, math.radians(degrees)]), cell.tcp_quat), grip)


@pytest.mark.parametrize("embodiment", ["floating", "jaco"])
@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_scripted_assembly_succeeds(furniture, embodiment):
    env = FurnitureEnv(furniture, embodiment, seed=0)
    policy = HeuristicPolicy(furniture, seed=0, config=noise_free_heuristic())
    td = env.rollout(env.task.config.max_steps, policy, break_when_any_done=True)
    assert bool(td["next", "success"][-1]), f"{furniture}/{embodiment}: thread depth {float(td['next', 'state', 'thread_depth'][-1])}"
    assert bool(td["next", "terminated"][-1])
    depth = float(td["next", "state", "thread_depth"][-1])
    assert depth == pytest.approx(env.furniture.thread_travel, abs=0.6e-3)


def test_thread_drives_at_its_pitch_and_bottoms_out(table_cell):
    cell = table_cell
    engage(cell)
    depths = []
    for _ in range(6):  # 1.5 turns of wrist motion for a 1-turn thread
        cell.move(cell.tcp_pos - [0, 0, 0.008], cell.tcp_quat, -1.0)
        cell.move(cell.tcp_pos, quat_mul(axis_angle_quat([0, 0, math.radians(90 - math.degrees(cell.wrist_twist))]),
                                         cell.tcp_quat), -1.0)
        cell.move(cell.tcp_pos + [0, 0, 0.008], cell.tcp_quat, -1.0)
        cell.move(cell.tcp_pos, cell.tcp_quat, 0.3)
        start = cell.thread_depth
        twist(cell, -90)
        depths.append((start, cell.thread_depth))
    advance = depths[0][1] - depths[0][0]
    assert advance == pytest.approx(cell.spec.thread_pitch / 4, rel=0.35)
    assert cell.thread_depth <= cell.spec.thread_travel + 0.4e-3
    assert cell.thread_depth >= cell.spec.thread_travel - 0.5e-3


def test_released_leg_does_not_unscrew(table_cell):
    cell = table_cell
    engage(cell)
    twist(cell, -60)
    twist(cell, -60)
    cell.move(cell.tcp_pos, cell.tcp_quat, -1.0)
    cell.move(cell.tcp_pos + [0, 0, 0.06], cell.tcp_quat, -1.0)  # hands off
    settled = cell.thread_depth
    assert settled > 0.002
    for _ in range(200):  # 2 s with only the leg's weight on the thread
        cell._physics_tick()
    assert abs(cell.thread_depth - settled) < 5e-5


@pytest.mark.parametrize("direction", [-1, 1])
def test_pushing_or_pulling_an_engaged_leg_does_not_drive_the_thread(table_cell, direction):
    # A coarse thread is self-locking: only a turn advances it (a learned policy once screwed the
    # leg home by pushing straight down, with the tool never turning).
    cell = table_cell
    engage(cell)
    twist(cell, -45)
    start = cell.thread_depth
    for _ in range(5):
        cell.move(cell.tcp_pos + [0, 0, direction * 0.02], cell.tcp_quat, 0.3)
    assert abs(cell.thread_depth - start) < 5e-4


def test_a_thread_friction_too_small_to_lock_is_refused():
    from torchrl_test.envs.cell import AssemblyCell, CellConfig

    with pytest.raises(ValueError, match="thread_friction=0.05 does not lock"):
        AssemblyCell("square_table", config=CellConfig(thread_friction=0.05))


def test_misaligned_insertion_does_not_engage(table_cell):
    cell = table_cell
    grasp_leg(cell)
    cell.move(*leg_above_hole(cell, lateral=(0.005, 0.0), height=0.01), 0.3)
    pos, quat = leg_above_hole(cell, lateral=(0.005, 0.0), height=-(cell.spec.entry_depth + 0.0025))
    cell.move(pos, quat, 0.3)
    assert not cell.engaged
    assert cell.thread_depth == pytest.approx(0.0, abs=1e-6)


def _tip_in_hole(cell):
    hole_pos, hole_quat = cell.hole_pose
    return quat_rotate(quat_conj(hole_quat), cell.data.xpos[cell.leg_body] - hole_pos)


@pytest.mark.parametrize("tolerance", [None, 0.0015])
def test_a_stub_seated_in_a_corner_of_the_socket_engages(tolerance):
    # The square socket lets a seated stub sit up to clearance * sqrt(2) off the axis; a 1.5 mm
    # tolerance (the clearance) left a stub pressed into a corner on the ledge for good.
    from torchrl_test.envs.cell import AssemblyCell, CellConfig

    cell = AssemblyCell("square_table", config=CellConfig(engage_lateral_tolerance=tolerance))
    cell.reset(np.random.default_rng(0))
    assert cell.engage_lateral_tolerance == pytest.approx(tolerance or 0.0015 * math.sqrt(2) + 1e-4)
    grasp_leg(cell)
    corner = (0.0014, 0.0014)
    cell.move(*leg_above_hole(cell, lateral=corner, height=0.01), 0.3)
    cell.move(*leg_above_hole(cell, lateral=corner, height=-(cell.spec.entry_depth + 0.0025)), 0.3)
    tip = _tip_in_hole(cell)
    assert 0.0016 < math.hypot(tip[0], tip[1]) < 0.0021 and -tip[2] > cell.spec.entry_depth
    assert cell.engaged == (tolerance is None)


def test_a_stub_pushed_hard_stays_on_the_ledge(table_cell):
    # Unengaged (no tolerance), the stub is driven 2 cm past the ledge again and again: it stays on
    # its face (a soft 2 mm ledge once let it sink through to the socket's floor).
    from torchrl_test.envs.cell import AssemblyCell, CellConfig

    cell = AssemblyCell("square_table", config=CellConfig(engage_lateral_tolerance=0.0))
    cell.reset(np.random.default_rng(0))
    grasp_leg(cell)
    cell.move(*leg_above_hole(cell, height=0.01), 0.3)
    depths = []
    for _ in range(6):
        cell.move(*leg_above_hole(cell, height=-0.03), 0.3)
        depths.append(-_tip_in_hole(cell)[2])
    assert not cell.engaged
    assert cell.spec.entry_depth < min(depths) and max(depths) < cell.spec.entry_depth + 0.0015, depths
    with pytest.raises(ValueError, match="engage_lateral_tolerance"):
        AssemblyCell("square_table", config=CellConfig(engage_lateral_tolerance=-0.001))


def test_pressing_registers_depth_on_the_pressing_pad_only(table_cell):
    cell = table_cell
    leg = cell.data.xpos[cell.leg_body].copy()
    grasp_height = cell.spec.thread_length + cell.spec.leg_length - 0.018
    # The tool closes along world -y (pad 0 is on the -y side): put pad 0 against the leg's +y face.
    half_open = 0.035
    y = leg[1] + cell.spec.leg_width / 2 + half_open - 0.002
    cell.move([leg[0], y, leg[2] + grasp_height + 0.06], cell.tcp_quat, -1.0)
    cell.move([leg[0], y, leg[2] + grasp_height], cell.tcp_quat, -1.0)
    cell.move([leg[0], y - 0.002, leg[2] + grasp_height], cell.tcp_quat, -1.0)
    image = cell.tactile_image
    assert image[0, 0].max() > 0.05, "the pressing pad reads no depth"
    assert image[1, 0].max() == 0.0, "the free pad reads depth"
    assert cell.pad_force[0] > 0.1 and cell.pad_force[1] == 0.0


def test_pull_beyond_friction_raises_slip(table_cell):
    cell = table_cell
    engage(cell)
    cell.move(cell.tcp_pos, cell.tcp_quat, 0.04)  # a light grip: about 1.6 N per finger
    outcome = cell.move(cell.tcp_pos + [0, 0, 0.03], cell.tcp_quat, 0.04)
    assert outcome.reason == "safety" and outcome.safety == SafetyRule.SLIP, outcome


def test_excessive_squeeze_trips_the_safety_halt(table_cell):
    cell = table_cell
    grasp_leg(cell)
    outcome = cell.move(cell.tcp_pos, cell.tcp_quat, 1.0)  # 40 N per finger
    assert outcome.reason == "safety" and outcome.safety == SafetyRule.EXCESS_FORCE
    assert "normal force" in outcome.message


def test_divergence_truncates_with_a_flag():
    env = FurnitureEnv("square_table", seed=0)
    td = env.reset()
    env.task.cell.data.qvel[:] = 1e12
    td["action"] = torch.zeros(7)
    td["skill"] = torch.tensor(0)
    td = env.step(td)
    assert bool(td["next", "truncated"]) and bool(td["next", "diverged"])


def test_reach_is_done_above_the_hole_and_still_done_once_the_leg_is_in_it():
    # beta_reach: the held leg's tip on the hole axis (3 mm), aligned, at most 25 mm above the
    # face. A policy that goes straight in without stopping at the hover point has reached too.
    from torchrl_test.skills import Skill

    task = FurnitureEnv("square_table", seed=0).task
    task.reset(np.random.default_rng(0))
    cell = task.cell
    grasp_leg(cell)
    cell.move(*leg_above_hole(cell, lateral=(0.006, 0.0), height=0.01), 0.3)
    assert not task.skill_done(Skill.REACH)  # 6 mm off the axis
    cell.move(*leg_above_hole(cell, height=0.01), 0.3)
    assert task.skill_done(Skill.REACH)
    pos, quat = leg_above_hole(cell, height=-(cell.spec.entry_depth + 0.0025))
    cell.move(pos, quat, 0.3)
    assert cell.engaged and task.tip_in_hole()[2] < 0
    assert task.skill_done(Skill.REACH)


def test_adjust_is_done_with_the_bar_between_the_open_fingers():
    # beta_adjust asks for the open fingers around the bar, pads overlapping it by 5 mm, at least
    # 12 mm below its end, with room to twist: a regrasp off the bar's centre counts, an adjust's
    # back-off (10 mm) or a pad beside the bar does not.
    from torchrl_test.envs.scene import grasp_candidates
    from torchrl_test.skills import Skill

    task = FurnitureEnv("square_table", seed=0).task
    task.reset(np.random.default_rng(0))
    cell = task.cell
    grasp, candidates = grasp_candidates(cell.spec, cell.body_pose(cell.leg_body))
    quat = min(candidates, key=lambda q: abs(cell.driver.twist_of(q)))
    assert cell.move(grasp + [0, 0, 0.06], quat, -1.0).reason == "reached"

    def around_at(offset_in_tool, q=quat):
        assert cell.move(grasp + quat_rotate(q, offset_in_tool), q, -1.0).reason == "reached"
        return task.tool_around_bar()

    assert around_at([0.0, 0.0, 0.0]) and not task.skill_done(Skill.ADJUST)  # no room to twist
    assert around_at([0.012, 0.0, 0.0])
    assert not around_at([0.0, 0.0, -0.008])  # backed off along the tool
    assert not around_at([0.022, 0.0, 0.0])  # 3 mm of pad on the bar
    # Turned about the tool's axis to 90 degrees of twist (the bar fits the open fingers at any angle).
    turns = [quat_mul(quat, axis_angle_quat([0.0, 0.0, a])) for a in np.radians(np.arange(-180, 180, 5))]
    ready = min(turns, key=lambda q: abs(cell.driver.twist_of(q) - math.radians(90)))
    assert around_at([0.0, 0.0, 0.0], ready) and task.skill_done(Skill.ADJUST)
