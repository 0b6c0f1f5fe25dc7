import math

import numpy as np
import pytest

from torchrl_test.data.heuristics import HeuristicConfig
from torchrl_test.envs.cell import TOOL_DOWN, AssemblyCell
from torchrl_test.envs.geometry import quat_rotate


def noise_free_heuristic() -> HeuristicConfig:
    """The heuristic skill policies without noise or randomized sub-skills: a plain script."""
    return HeuristicConfig(target_noise=0, angle_noise=0, insert_noise_prob=0, align_noise=0, detour_prob=0,
                           pause_prob=0, partial_prob=0, pace_range=(1.0, 1.0))


def grasp_leg(cell: AssemblyCell, grip: float = 0.3):
    """Pick the leg from the rack with a straight-down grasp and lift it 6 cm."""
    from torchrl_test.envs.scene import grasp_candidates

    grasp, candidates = grasp_candidates(cell.spec, cell.body_pose(cell.leg_body))
    quat = min(candidates, key=lambda q: abs(cell.driver.twist_of(q)))
    assert cell.move(grasp + [0, 0, 0.06], quat, -1.0).reason == "reached"
    assert cell.move(grasp, quat, -1.0).reason == "reached"
    cell.move(grasp, quat, grip)
    cell.move(grasp + [0, 0, 0.06], quat, grip)
    assert cell.grasped
    return quat


def leg_above_hole(cell: AssemblyCell, lateral=(0.0, 0.0), height=0.01):
    """Tool target that puts the held (vertical) leg's tip ``height`` above the hole, offset ``lateral``."""
    hole_pos, hole_quat = cell.hole_pose
    tip = cell.data.xpos[cell.leg_body].copy()
    offset = cell.tcp_pos - tip
    target_tip = hole_pos + quat_rotate(hole_quat, [lateral[0], lateral[1], height])
    return target_tip + offset, cell.tcp_quat


@pytest.fixture
def table_cell():
    cell = AssemblyCell("square_table")
    cell.reset(np.random.default_rng(0))
    return cell


__all__ = ["noise_free_heuristic", "grasp_leg", "leg_above_hole", "TOOL_DOWN", "math"]
