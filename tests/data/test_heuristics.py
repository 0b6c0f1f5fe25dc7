"""The heuristic skill policies and their state machine on a small fixed seed set."""

import pytest
import torch

from torchrl_test.data.collect import EpisodeRunner
from torchrl_test.skills import Skill

# The FSM's chain: pick -> reach -> insert -> screw -> (adjust -> screw)*, plus recoveries.
ALLOWED = {(Skill.PICK, Skill.REACH), (Skill.REACH, Skill.INSERT), (Skill.INSERT, Skill.SCREW),
           (Skill.SCREW, Skill.ADJUST), (Skill.ADJUST, Skill.SCREW), (Skill.REACH, Skill.PICK),
           (Skill.INSERT, Skill.PICK)}


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_heuristic_assembles_most_episodes_of_a_fixed_seed_set(furniture):
    runner = EpisodeRunner(furniture, seed=2024)
    episodes = [runner(k) for k in range(6)]
    success = [bool(e["next", "success"][-1]) for e in episodes]
    assert sum(success) >= 5, success
    for rows in episodes:
        assert len(rows) <= 80 and rows["skill"][0] == Skill.PICK
        skills = rows["skill"]
        changes = torch.nonzero(skills[1:] != skills[:-1]).squeeze(-1)
        for i in changes.tolist():
            assert (int(skills[i]), int(skills[i + 1])) in ALLOWED
        # Conservative: no action uses the full range in translation.
        assert rows["action"][:, :3].abs().max() < 0.5


def test_the_same_seed_replays_the_same_actions_and_another_does_not():
    a = EpisodeRunner("square_table", seed=5)(0)
    b = EpisodeRunner("square_table", seed=5)(0)
    c = EpisodeRunner("square_table", seed=6)(0)
    assert torch.equal(a["action"], b["action"])
    assert a.shape != c.shape or not torch.equal(a["action"], c["action"])


def test_approach_noise_puts_corrections_into_the_reach_and_still_assembles():
    # Off-axis, tilted approach waypoints give the reach steps corrective moves (a learner that
    # drifts off the nominal path has seen the way back); the default leaves the data unchanged.
    noisy = {"approach_noise": 0.01, "approach_angle_noise": 0.1}
    plain = [EpisodeRunner("square_table", seed=3)(k) for k in range(3)]
    tilted = [EpisodeRunner("square_table", seed=3, heuristic=noisy)(k) for k in range(3)]

    def reach_turn(rows):  # largest commanded rotation in the reach steps, normalized units
        return float(rows["action"][rows["skill"] == Skill.REACH][:, 3:6].abs().max())

    assert min(reach_turn(r) for r in tilted) > 2 * max(reach_turn(r) for r in plain)
    assert sum(bool(r["next", "success"][-1]) for r in tilted) >= 2
    again = EpisodeRunner("square_table", seed=3, heuristic={"approach_noise": 0.0, "approach_angle_noise": 0.0})(0)
    assert torch.equal(again["action"], plain[0]["action"])
