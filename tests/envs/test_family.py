import dataclasses
import math
import pickle

import pytest
from torchrl.envs.utils import check_env_specs

from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.family import (
    DEVELOPMENT_SEEDS,
    HOLE_LAYOUTS,
    REPORT_SEEDS,
    FurnitureRanges,
    furniture_family,
    register_family,
    sample_furniture,
)
from torchrl_test.envs.furniture import FurnitureSpec, get_furniture


def test_same_seed_same_piece_and_seeds_differ():
    a, b = sample_furniture(123), sample_furniture(123)
    assert a == b and pickle.loads(pickle.dumps(a)) == a
    assert len({dataclasses.astuple(sample_furniture(s))[1:] for s in range(50)}) == 50
    assert sample_furniture(7, name="mine").name == "mine"


def test_generated_pieces_are_valid_and_inside_the_ranges():
    r = FurnitureRanges()
    specs = [sample_furniture(s) for s in range(0, 3000, 3)]
    layouts = set()
    for spec in specs:
        spec.validate()  # a FurnitureSpec validates on construction; again for the record
        assert r.leg_width[0] <= spec.leg_width <= r.leg_width[1]
        assert r.leg_length[0] <= spec.leg_length <= r.leg_length[1]
        assert r.leg_slant[0] <= spec.leg_slant <= r.leg_slant[1]
        assert r.friction[0] <= spec.friction <= r.friction[1]
        assert r.thread_pitch[0] <= spec.thread_pitch <= r.thread_pitch[1]
        assert r.thread_turns[0] - 1e-9 <= spec.thread_turns <= r.thread_turns[1] + 1e-9
        assert r.thread_radius[0] <= spec.thread_radius <= min(r.thread_radius[1], 0.45 * spec.leg_width) + 1e-12
        assert all(r.hole_tilt[0] <= h.tilt <= r.hole_tilt[1] for h in spec.holes)
        assert min(spec.top_size[:2]) >= 0.1
        # clear of the rack at the task's largest initial yaw
        yaw = math.radians(15)
        assert spec.top_size[1] / 2 * math.cos(yaw) + spec.top_size[0] / 2 * math.sin(yaw) <= 0.1 + 1e-12
        # the thread locks under the cell's default friction (0.3)
        assert 0.3 * spec.thread_radius > spec.thread_pitch / (2 * math.pi)
        layouts.add(spec.description.split(": ")[1].split(" of")[0])
    assert layouts == set(HOLE_LAYOUTS)
    assert {s.leg_profile for s in specs} == {"square", "round"}
    assert max(s.thread_turns for s in specs) > 2.5 and min(s.thread_turns for s in specs) < 1.0


def test_seed_ranges_are_disjoint_and_family_counts_from_the_report_range():
    assert set(DEVELOPMENT_SEEDS).isdisjoint(REPORT_SEEDS)
    family = furniture_family(3)
    assert [s.name for s in family] == [f"family_{REPORT_SEEDS.start + k}" for k in range(3)]
    assert furniture_family([5, 6]) == [sample_furniture(5), sample_furniture(6)]
    names = register_family(family)
    assert get_furniture(names[0]) == family[0]
    register_family(family)  # identical re-registration is a no-op


def test_narrowed_ranges_are_honoured():
    r = FurnitureRanges(round_leg_prob=1.0, layouts=("ring",), thread_turns=(3.0, 3.0), hole_tilt=(0.0, 0.0))
    for s in range(20):
        spec = sample_furniture(s, r)
        assert spec.leg_profile == "round" and spec.thread_turns == pytest.approx(3.0)
        assert all(h.tilt == 0 for h in spec.holes) and "ring" in spec.description


@pytest.mark.parametrize("changes, field", [
    (dict(leg_width=(0.03, 0.02)), "leg_width"),
    (dict(friction=(float("nan"), 1.0)), "friction"),
    (dict(thread_turns=(1.0, 9.0)), "thread_turns"),
    (dict(round_leg_prob=1.5), "round_leg_prob"),
    (dict(layouts=("hexagon",)), "layouts"),
    (dict(layouts=()), "layouts"),
    (dict(hole_tilt=(0.0, 30.0)), "hole_tilt"),
    (dict(ring_count=(0, 3)), "ring_count"),
    (dict(top_border=3), "top_border"),
])
def test_bad_ranges_name_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        FurnitureRanges(**changes)


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
def test_bad_seed(seed):
    with pytest.raises(ValueError, match="seed"):
        sample_furniture(seed)


def test_impossible_ranges_say_so():
    with pytest.raises(ValueError, match="no valid piece"):
        sample_furniture(0, FurnitureRanges(top_border=(0.2, 0.3)), max_draws=5)


@pytest.mark.parametrize("seed", [DEVELOPMENT_SEEDS[1], REPORT_SEEDS[2]])
def test_a_generated_piece_is_a_working_env(seed):
    spec = sample_furniture(seed)
    assert isinstance(spec, FurnitureSpec)
    check_env_specs(FurnitureEnv(spec, seed=0), seed=0)
