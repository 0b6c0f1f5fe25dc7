import re

import pytest
from torchrl.envs.utils import check_env_specs

from torchrl_test.envs import FurnitureEnv, furniture_names, get_furniture, register_furniture
from torchrl_test.envs.furniture import GRIPPER_MAX_OPENING, Hole


def test_builtins_are_registered():
    assert {"square_table", "stool"} <= set(furniture_names())
    stool = get_furniture("stool")
    assert len(stool.holes) == 3 and all(h.tilt > 0 for h in stool.holes) and stool.leg_slant > 0
    table = get_furniture("square_table")
    assert (table.thread_pitch, table.thread_travel) != (stool.thread_pitch, stool.thread_travel)
    assert table.thread_start_angle != stool.thread_start_angle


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
    ],
)
def test_invalid_spec_names_the_field(changes, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        get_furniture("square_table").replace(**changes)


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
