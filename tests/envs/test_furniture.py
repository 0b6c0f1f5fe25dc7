import math
import re

import mujoco
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from tests.envs.conftest import grasp_leg
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv, furniture_names, get_furniture, register_furniture
from torchrl_test.envs.cell import AssemblyCell
from torchrl_test.envs.furniture import (
    GRIPPER_MAX_OPENING,
    LEG_PROFILES,
    Hole,
    corner_holes,
    grid_holes,
    ring_holes,
)


def test_builtins_are_registered():
    assert {"square_table", "stool"} <= set(furniture_names())
    stool = get_furniture("stool")
    assert len(stool.holes) == 3 and all(h.tilt > 0 for h in stool.holes) and stool.leg_slant > 0
    table = get_furniture("square_table")
    assert (table.thread_pitch, table.thread_travel) != (stool.thread_pitch, stool.thread_travel)


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(thread_pitch=0.0), "thread_pitch"),
        (dict(thread_pitch=-0.001), "thread_pitch"),
        (dict(leg_width=GRIPPER_MAX_OPENING + 0.01), "leg_width"),
        (dict(holes=(Hole(0.2, 0.0),)), "holes[0]"),
        (dict(thread_travel=0.03), "thread_travel"),
        (dict(holes=(Hole(0.0, 0.0, tilt=40.0),)), "holes[0].tilt"),
        (dict(target_hole=7), "target_hole"),
        (dict(top_size=(0.1, 0.1)), "top_size"),
        (dict(top_size=(0.1, float("nan"), 0.031)), "top_size"),
        (dict(top_size=(0.1, float("inf"), 0.031)), "top_size"),
        (dict(leg_width=float("nan")), "leg_width"),
        (dict(leg_length=float("inf")), "leg_length"),
        (dict(leg_length=0.02), "leg_length"),
        (dict(leg_mass=0.0), "leg_mass"),
        (dict(leg_mass=True), "leg_mass"),
        (dict(thread_radius=0.016), "thread_radius"),
        (dict(thread_radius=float("nan")), "thread_radius"),
        (dict(thread_length="long"), "thread_length"),
        (dict(thread_travel=-0.001), "thread_travel"),
        (dict(thread_pitch=0.001, thread_travel=0.008), "thread_travel"),  # 8 turns > MAX_THREAD_TURNS
        (dict(entry_depth=float("nan")), "entry_depth"),
        (dict(hole_clearance=0.0), "hole_clearance"),
        (dict(friction=-1.0), "friction"),
        (dict(leg_profile="hexagonal"), "leg_profile"),
        (dict(leg_slant=float("nan")), "leg_slant"),
        (dict(leg_slant=45.0), "leg_slant"),
        (dict(target_hole=True), "target_hole"),
        (dict(target_hole=-1), "target_hole"),
        (dict(holes=()), "holes"),
        (dict(holes=((0.05, 0.05),)), "holes[0]"),
        (dict(holes=(Hole(float("nan"), 0.0),)), "holes[0].x"),
        (dict(holes=(Hole(0.0, 0.0, tilt_direction=float("inf")),)), "holes[0].tilt_direction"),
        (dict(holes=(Hole(0.0, 0.0), Hole(0.01, 0.0))), "holes[1]"),  # overlapping openings
        (dict(top_rgba=(1.0, 0.0, 0.0)), "top_rgba"),
        (dict(leg_rgba=(1.0, 0.0, 0.0, 2.0)), "leg_rgba"),
        (dict(name=""), "name"),
        (dict(description=3), "description"),
    ],
)
def test_invalid_spec_names_the_field(changes, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        get_furniture("square_table").replace(**changes)


def test_hole_patterns():
    assert get_furniture("square_table").holes == corner_holes(0.05625)
    ring = ring_holes(5, 0.04, tilt=6.0, phase=10.0)
    assert len(ring) == 5 and all(h.tilt == 6.0 for h in ring)
    assert [round(math.hypot(h.x, h.y), 9) for h in ring] == [0.04] * 5
    assert [round(h.tilt_direction, 6) for h in ring] == [10.0, 82.0, 154.0, 226.0, 298.0]
    grid = grid_holes(2, 3, 0.05, 0.04)
    assert sorted((round(h.x, 6), round(h.y, 6)) for h in grid) == sorted(
        (x, y) for x in (-0.05, 0.0, 0.05) for y in (-0.02, 0.02))
    bench = get_furniture("square_table").replace(name="bench", top_size=(0.2, 0.12, 0.031), holes=grid, target_hole=4)
    assert bench.hole == grid[4]
    with pytest.raises(ValueError, match="count"):
        ring_holes(0, 0.04)
    with pytest.raises(ValueError, match="cols"):
        grid_holes(2, 1.5, 0.05, 0.04)


@pytest.mark.parametrize("profile", LEG_PROFILES)
def test_leg_profile_sets_the_collision_shape(profile):
    cell = AssemblyCell(get_furniture("square_table").replace(name=f"profile_{profile}", leg_profile=profile))
    geom = mujoco.mj_name2id(cell.model, mujoco.mjtObj.mjOBJ_GEOM, "leg_bar")
    expected = mujoco.mjtGeom.mjGEOM_CYLINDER if profile == "round" else mujoco.mjtGeom.mjGEOM_BOX
    assert cell.model.geom_type[geom] == expected
    assert cell.model.geom_size[geom][0] == pytest.approx(cell.spec.leg_width / 2)


def test_round_leg_touches_the_pads_along_a_line():
    # A square bar presses a pad with a face, a round one along the generatrix facing it: the
    # same grip shows depth on fewer taxel columns, deeper, and the same force.
    reads = {}
    for profile in LEG_PROFILES:
        cell = AssemblyCell(get_furniture("square_table").replace(name=f"grip_{profile}", leg_profile=profile))
        cell.reset(np.random.default_rng(0))
        grasp_leg(cell)
        depth = cell.tactile_image[:, 0]
        reads[profile] = (depth > 0.01, depth.max(), cell.pad_force.copy())
    (sq_touch, sq_peak, sq_force), (rd_touch, rd_peak, rd_force) = reads["square"], reads["round"]
    assert sq_touch.any(axis=1).sum(axis=1).min() >= 6  # columns touched on each pad
    assert rd_touch.any(axis=1).sum(axis=1).max() <= 3
    assert rd_touch.sum() < 0.6 * sq_touch.sum() and rd_peak > 1.2 * sq_peak
    np.testing.assert_allclose(rd_force, sq_force, rtol=0.05)


def test_round_leg_is_assembled_by_the_demonstrator():
    spec = get_furniture("square_table").replace(name="round_square_table", leg_profile="round")
    env = FurnitureEnv(spec, seed=0)
    td = env.rollout(env.task.config.max_steps, HeuristicPolicy(spec, seed=0), break_when_any_done=True)
    assert bool(td["next", "success"][-1])


def test_unknown_furniture_lists_known_ones():
    with pytest.raises(ValueError, match="square_table"):
        FurnitureEnv("bookshelf")


def test_registered_spec_gets_a_working_task():
    spec = get_furniture("square_table").replace(
        name="test_bench", top_size=(0.2, 0.12, 0.032), holes=(Hole(0.07, 0.03), Hole(-0.07, 0.03)),
        thread_pitch=0.007, thread_travel=0.007, leg_length=0.07,
    )
    register_furniture(spec, overwrite=True)
    env = FurnitureEnv("test_bench", seed=0)
    check_env_specs(env, seed=0)
    with pytest.raises(ValueError, match="already registered"):
        register_furniture(spec.replace(leg_length=0.08))
