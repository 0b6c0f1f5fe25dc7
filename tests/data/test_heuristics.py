"""The heuristic skill policies and their state machine on a small fixed seed set."""

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from torchrl_test.data.collect import EpisodeRunner
from torchrl_test.data.heuristics import (
    PACE_FIELDS,
    PLANNED_ACTION_KEY,
    HeuristicConfig,
    HeuristicPolicy,
    SkillFSM,
)
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.cell import TOOL_DOWN, CellConfig
from torchrl_test.envs.geometry import axis_angle_quat, quat_mul
from torchrl_test.envs.task import TaskConfig, step_cap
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
        assert len(rows) <= step_cap(furniture) and rows["skill"][0] == Skill.PICK
        skills = rows["skill"]
        changes = torch.nonzero(skills[1:] != skills[:-1]).squeeze(-1)
        for i in changes.tolist():
            assert (int(skills[i]), int(skills[i + 1])) in ALLOWED
        # Within the bounds: 1 cm per step times the segment's pace factor (at most 6).
        assert rows["action"][:, :3].norm(dim=-1).max() <= 1 + 1e-5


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


def test_grasp_tilt_holds_the_bar_at_a_slant_in_the_pads_and_still_assembles():
    # The stool's slanted bars sit in the pads at an angle to the tool; a tilted grasp of the
    # square table's upright bar puts that into the data (the leg's axis, not the tool's, is
    # what a reach aligns). The default draws nothing: the data stays as it was.
    from torchrl_test.envs.geometry import angle_between, quat_rotate

    def tool_to_leg_angles(heuristic):
        env = FurnitureEnv("square_table", seed=4)
        policy = HeuristicPolicy("square_table", seed=4, config=HeuristicConfig(**heuristic))
        td, angles = env.reset(), []
        for _ in range(env.task.config.max_steps):
            td = env.step(policy(td))
            cell = env.task.cell
            if int(td["skill"]) in (Skill.REACH, Skill.INSERT):
                tool_axis = quat_rotate(cell.tcp_quat, [0.0, 0.0, 1.0])
                angles.append(math.degrees(angle_between(tool_axis, -cell.leg_axis())))
            if bool(td["next", "done"]):
                break
            td = step_mdp(td)
        return angles, bool(td["next", "success"])

    tilted, success = tool_to_leg_angles({"grasp_tilt": 0.12})
    assert success and 2.0 < min(tilted) and max(tilted) < 7.5
    plain, _ = tool_to_leg_angles({})
    assert max(plain) < 1.5
    again, _ = tool_to_leg_angles({"grasp_tilt": 0.0})
    assert again == plain


def _skill_axis_turns(heuristic, skill, episodes=3):
    """Per square-table episode (seed 11): its rows, its ``skill`` rows, and the leg's turn off the
    hole's axis (degrees) before the skill's first step and after its last."""
    from torchrl_test.envs.observations import VISION

    out = []
    for k in range(episodes):
        rows = EpisodeRunner("square_table", seed=11, heuristic=heuristic)(k)
        segment = rows[rows["skill"] == skill]
        before = VISION.get(segment["observation", "vision"][0], "axis_turn").norm()
        after = VISION.get(segment["next", "observation", "vision"][-1], "axis_turn").norm()
        out.append((rows, segment, math.degrees(float(before)), math.degrees(float(after))))
    return out


def test_lift_tilt_starts_the_reach_off_the_hole_axis_and_its_first_step_turns_back():
    # The stool's reach starts about 8 degrees off its hole's axis (slanted bars, tilted holes);
    # the square table's starts aligned unless the pick lifts the leg tilted.
    def reach_turns(heuristic):
        episodes = _skill_axis_turns(heuristic, Skill.REACH)
        turns = [(before, after, bool(rows["next", "success"][-1])) for rows, _, before, after in episodes]
        return turns, episodes[0][0]

    plain, plain_first = reach_turns({})
    tilted, _ = reach_turns({"lift_tilt": 0.25})
    assert max(t[0] for t in tilted) > 4.0 and max(t[0] for t in tilted) > 2 * max(t[0] for t in plain)
    assert all(t[1] < 5.0 for t in tilted) and sum(t[2] for t in tilted) >= 2
    again = EpisodeRunner("square_table", seed=11, heuristic={"lift_tilt": 0.0})(0)
    assert torch.equal(again["action"], plain_first["action"])


def test_hover_tilt_starts_the_insert_off_the_hole_axis_and_the_insert_turns_it_back():
    # A learner's fast descent onto the stool's hole arrives 3-5 degrees off its axis, where the
    # default data's inserts (aligned at the hover) never are, and it jams pressing on. The tilt is
    # executed by the reach, labelled (perturb_label="planned") as the aligned plan.
    def insert_tilts(heuristic):
        tilts, episodes = [], _skill_axis_turns(heuristic, Skill.INSERT)
        for rows, insert, start, end in episodes:
            reach = rows[rows["skill"] == Skill.REACH]
            turned = float(insert["action"][:, 3:6].abs().max())
            relabeled = (float((reach["executed_action"] - reach["action"])[:, 3:6].abs().max())
                         if "executed_action" in rows.keys() else 0.0)
            tilts.append((start, end, turned, relabeled, bool(rows["next", "success"][-1])))
        return tilts, episodes[0][0]

    plain, plain_first = insert_tilts({})
    tilted, _ = insert_tilts({"hover_tilt": 0.1, "perturb_label": "planned"})
    assert max(t[0] for t in tilted) > 2.5 and max(t[0] for t in plain) < 0.5
    assert all(t[1] < 1.5 for t in tilted) and all(t[4] for t in tilted)
    # the insert's strokes turn the leg back (a normalized 0.03: 2.7 degrees; the plain ones do not
    # turn), and the reach's labels are the aligned plan, not the turn it executed
    assert max(t[2] for t in tilted) > 0.03 and max(t[2] for t in plain) < 0.01
    assert max(t[3] for t in tilted) > 0.03
    again = EpisodeRunner("square_table", seed=11, heuristic={"hover_tilt": 0.0})(0)
    assert torch.equal(again["action"], plain_first["action"])


def test_approach_height_spread_varies_where_the_reach_turns_downwards():
    # With one approach height, the height the leg has risen to tells a learner when to descend,
    # as well as the offset to the hole does; on a furniture whose holes lie farther away the
    # height comes first. A spread leaves only the offset.
    from torchrl_test.envs.observations import VISION

    def approach_heights(heuristic, episodes=4):
        heights = []
        for k in range(episodes):
            rows = EpisodeRunner("square_table", seed=8, heuristic=heuristic)(k)
            reach = rows[rows["skill"] == Skill.REACH]
            tip_above_hole = -VISION.get(reach["next", "observation", "vision"], "tip_offset")[:, 2]  # hole minus tip, z
            heights.append(float(tip_above_hole.max()))
        return heights

    fixed = approach_heights({})
    assert max(fixed) - min(fixed) < 0.01 and all(0.04 < h < 0.065 for h in fixed)
    spread = approach_heights({"approach_height": 0.035, "approach_height_spread": 0.055})
    assert max(spread) - min(spread) > 0.015 and all(0.025 < h < 0.1 for h in spread)


def test_reach_miss_sets_the_leg_on_the_face_beside_the_hole_and_still_assembles():
    # A learner that descends before the offset is closed ends with the leg against the top's
    # face; reach_miss_prob puts that state, and the way back from it, into the data.
    from torchrl_test.envs.furniture import get_furniture
    from torchrl_test.envs.geometry import quat_conj, quat_rotate
    from torchrl_test.envs.scene import hole_pose_world

    spec = get_furniture("square_table")

    def tip_in_hole(rows):  # true tip of the reach steps in the hole frame: (off-axis, height), metres
        out = []
        for top, leg in zip(rows["next", "state", "top_pose"].double().numpy(),
                            rows["next", "state", "leg_pose"].double().numpy(), strict=True):
            hole_pos, hole_quat = hole_pose_world(spec, top)
            tip = quat_rotate(quat_conj(hole_quat), leg[:3] - hole_pos)
            out.append((math.hypot(tip[0], tip[1]), tip[2]))
        return out

    missed = [EpisodeRunner("square_table", seed=3, heuristic={"reach_miss_prob": 1.0})(k) for k in range(3)]
    for rows in missed:
        assert bool(rows["next", "success"][-1])

    def beside(rows, height):  # a reach step with the tip 4-20 mm off the axis, lower than ``height`` above the face
        return any(0.004 <= off < 0.02 and abs(h) < height for off, h in tip_in_hole(rows[rows["skill"] == Skill.REACH]))

    touched = [beside(r, 0.002) for r in missed]
    assert sum(touched) >= 2, touched
    # With DART's label the miss is executed but not taught: the label heads above the hole.
    planned = EpisodeRunner("square_table", seed=3, heuristic={"reach_miss_prob": 1.0, "perturb_label": "planned"})(0)
    assert torch.equal(planned["executed_action"], missed[0]["action"])
    reach = planned[planned["skill"] == Skill.REACH]
    steered = (reach["action"] != reach["executed_action"]).any(-1)
    assert 1 <= int(steered.sum()) <= 8
    assert bool((reach["action"][steered, 2] > reach["executed_action"][steered, 2]).all())  # the miss goes down
    plain = EpisodeRunner("square_table", seed=3)(0)
    assert not beside(plain, 0.008)
    again = EpisodeRunner("square_table", seed=3, heuristic={"reach_miss_prob": 0.0})(0)
    assert torch.equal(again["action"], plain["action"])
    with pytest.raises(ValueError, match="reach_miss_radius"):
        HeuristicConfig(reach_miss_radius=0.003)


def test_perturbations_kick_the_free_space_skills_and_spare_the_leg_in_the_hole():
    # DART-style data: on a perturb_prob share of the pick, reach and adjust steps the executed
    # (and recorded) action is kicked off the plan, never the gripper command; with the leg in the
    # hole (insert, screw) only when perturb_in_hole is set, scaled by perturb_in_hole_scale.
    # Along a plain assembly, the same state machine acts once more from a copy with
    # perturbations switched on.
    env, policy = FurnitureEnv("square_table", seed=0), HeuristicPolicy("square_table", seed=1)
    td, seen = env.reset(), set()
    while len(seen) < len(Skill):
        before = copy.deepcopy(policy)
        td = policy(td)
        skill = Skill(int(td["skill"]))
        if skill not in seen and bool(td["action"][:6].any()):  # (a pause returns before any kick)
            seen.add(skill)
            kicked = {}
            for in_hole, scale in ((False, 1.0), (True, 1.0), (True, 0.25)):
                other = copy.deepcopy(before)
                other.fsm.config = dataclasses.replace(other.fsm.config, perturb_prob=1.0, perturb_in_hole=in_hole,
                                                       perturb_in_hole_scale=scale)
                kicked[in_hole, scale] = other(td.clone())["action"]
            spared = skill in (Skill.INSERT, Skill.SCREW)
            assert torch.equal(kicked[False, 1.0], td["action"]) == spared, skill
            full = kicked[True, 1.0] - td["action"]
            assert 0.0 < float(full[:6].abs().max()) < 0.5, skill
            assert kicked[True, 1.0][6] == td["action"][6]
            # perturb_in_hole_scale shrinks the kicks of the leg in the hole only
            torch.testing.assert_close(kicked[True, 0.25] - td["action"], full * (0.25 if spared else 1.0),
                                       atol=1e-6, rtol=0.0)
        td = env.step(td)
        assert not td["next", "done"], f"the plain assembly ended before {set(Skill) - seen}"
        td = step_mdp(td)


def test_perturbed_collection_still_assembles_and_zero_probability_changes_nothing():
    kicked = [EpisodeRunner("square_table", seed=3, heuristic={"perturb_prob": 0.3, "perturb_noise": 0.004})(k)
              for k in range(3)]
    assert sum(bool(r["next", "success"][-1]) for r in kicked) >= 2
    plain = EpisodeRunner("square_table", seed=3)(0)
    again = EpisodeRunner("square_table", seed=3, heuristic={"perturb_prob": 0.0, "perturb_noise": 0.004})(0)
    assert torch.equal(again["action"], plain["action"])
    assert kicked[0].shape != plain.shape or not torch.equal(kicked[0]["action"], plain["action"])


def _pace_factors(seed=0, n=4000, **config):
    fsm = SkillFSM("square_table", HeuristicConfig(**config), rng=np.random.default_rng(seed))
    return np.array([fsm._draw_step_scale() for _ in range(n)])


def test_the_pace_factor_is_log_uniform_in_pace_range_and_seeded():
    # One factor per skill segment, exp(U(log lo, log hi)): as many segments below the nominal
    # pace as between it and sqrt(3) ~ 1.73 (the geometric mean of [0.5, 6]), and up to the bounds.
    f = _pace_factors(seed=7)
    np.testing.assert_array_equal(f, _pace_factors(seed=7))
    assert not np.array_equal(f, _pace_factors(seed=8))
    assert f.min() >= 0.5 and f.max() <= 6.0 and f.min() < 0.52 and f.max() > 5.7
    lo, hi = math.log(0.5), math.log(6.0)
    logs = np.sort(np.log(f))
    assert abs(logs.mean() - (lo + hi) / 2) < 0.03  # its sd over 4000 draws: 0.011
    cdf = (logs - lo) / (hi - lo)
    k = np.arange(1, len(logs) + 1) / len(logs)
    ks = max(np.max(k - cdf), np.max(cdf - (k - 1 / len(logs))))
    assert ks < 1.36 / math.sqrt(len(logs))  # Kolmogorov-Smirnov at 5%
    assert abs(np.exp(logs.mean()) - math.sqrt(3)) < 0.05
    # a fixed range draws its one value (and one number of the generator per segment, as any range)
    fsm = SkillFSM("square_table", HeuristicConfig(pace_range=[1.0, 1.0]), rng=np.random.default_rng(3))
    assert fsm.config.pace_range == (1.0, 1.0) and fsm._draw_step_scale() == 1.0
    rng = np.random.default_rng(3)
    rng.random(), rng.random()  # reset's draw and this one
    assert fsm.rng.random() == rng.random()


@pytest.mark.parametrize("value", [(0.0, 1.0), (-1.0, 2.0), (2.0, 1.0), (1.0, math.inf), (math.nan, 1.0),
                                   (1.0,), (1.0, 2.0, 3.0), "fast", 2.0])
def test_pace_range_outside_0_lo_hi_is_a_clear_error(value):
    with pytest.raises(ValueError, match=r"HeuristicConfig\.pace_range"):
        HeuristicConfig(pace_range=value)


def test_pace_range_takes_a_list_and_stores_a_tuple():
    assert HeuristicConfig().pace_range == (0.5, 6.0) and HeuristicConfig(pace_range=[0.8, 2]).pace_range == (0.8, 2.0)
    assert set(PACE_FIELDS) == {"max_step", "max_turn", "max_turn_open", "pace_range"}


@pytest.mark.parametrize("factor", [0.5, 1.0, 3.0, 6.0, 9.0])
def test_a_far_target_takes_a_step_of_the_nominal_pace_times_the_factor_within_the_bounds(factor):
    # 1 cm and 15 degrees per step at factor 1, a sixth of the action's bounds (6 cm, 90 degrees).
    task = TaskConfig()
    fsm = SkillFSM("square_table", HeuristicConfig(), task)
    fsm.step_scale = factor
    tcp, quat = np.array([0.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0])
    obs = {"tcp_pos": tcp, "tcp_quat": quat}
    move = fsm._encode(obs, tcp + [0.3, 0.2, -0.1], quat, -1.0, 1.0)
    assert float(np.linalg.norm(move[:3])) * task.max_translation == pytest.approx(min(0.01 * factor, 0.06))
    assert move[6] == -1.0
    for grip in (-1.0, 0.3):  # a far turn, the gripper open and closed
        turn = fsm._encode(obs, tcp, axis_angle_quat([0.0, 0.0, 3.0]), grip, 1.0)
        assert float(np.linalg.norm(turn[3:6])) * task.max_rotation == pytest.approx(
            min(math.radians(15) * factor, math.pi / 2))
        assert float(np.linalg.norm(turn[:3])) == pytest.approx(0.0, abs=1e-9)


def test_episodes_mix_paces_within_the_action_bounds_and_still_assemble():
    # The default pace_range: some segments creep at half the nominal pace, some move at up to
    # the bounds (norm <= 1 in each part); the nominal pace alone takes longer episodes.
    mixed = [EpisodeRunner("square_table", seed=3)(k) for k in range(3)]
    nominal = [EpisodeRunner("square_table", seed=3, heuristic={"pace_range": (1.0, 1.0)})(k) for k in range(3)]
    assert sum(bool(r["next", "success"][-1]) for r in mixed) >= 2
    assert sum(len(r) for r in mixed) < sum(len(r) for r in nominal)
    moves = torch.cat([r["action"][:, :3].norm(dim=-1) for r in mixed])
    turns = torch.cat([r["action"][:, 3:6].norm(dim=-1) for r in mixed])
    assert moves.max() > 3 * 0.01 / 0.06 and moves.max() <= 1 + 1e-5 and turns.max() <= 1 + 1e-5


def _socket_retreats(rows) -> int:
    """Insert steps that back off upwards with the tip in the socket (over 6.5 mm below the face)."""
    from torchrl_test.envs.observations import VISION

    insert = rows[rows["skill"] == Skill.INSERT]
    depth = VISION.get(insert["observation", "vision"], "tip_in_hole")[:, 2]
    return int(((depth < -0.0065) & (insert["action"][:, 2] > 0)).sum())


def test_insert_presses_on_to_the_entry_depth_and_backs_off_only_after_its_patience():
    # The last insert waypoint once counted as reached 2 mm short of its target: a tip 7 mm deep,
    # a millimetre above engagement, backed off and retried (episodes 0 and 4 of this seed did),
    # and learners taught by that data stalled there. Now it presses on until the thread engages.
    episodes = [EpisodeRunner("stool", seed=0)(k) for k in range(5)]
    assert [_socket_retreats(r) for r in episodes] == [0] * 5
    assert all(bool(r["next", "success"][-1]) for r in episodes)
    # Pressing one step only: an insert that has not engaged after it backs off and tries again
    # (at the nominal pace: a fast segment's stroke engages within the one step more often).
    hasty = [EpisodeRunner("stool", seed=0, heuristic={"insert_patience": 1, "pace_range": (1.0, 1.0)})(k)
             for k in range(5)]
    assert sum(_socket_retreats(r) for r in hasty) >= 1
    with pytest.raises(ValueError, match="insert_patience"):
        HeuristicConfig(insert_patience=0)


def test_planned_labels_record_the_plan_and_keep_the_executed_episode():
    # DART's label: the same seeded episode as with executed labels (the env ran the same kicked
    # actions), but "action" is what the plan asked for and the kick stays in "executed_action".
    kick = {"perturb_prob": 0.3, "perturb_noise": 0.004}
    executed = EpisodeRunner("square_table", seed=3, heuristic=kick)(0)
    planned = EpisodeRunner("square_table", seed=3, heuristic={**kick, "perturb_label": "planned"})(0)
    assert "executed_action" not in executed.keys() and "planned_action" not in planned.keys()
    assert torch.equal(planned["executed_action"], executed["action"])
    assert torch.equal(planned["next", "observation", "proprio"], executed["next", "observation", "proprio"])
    moved = (planned["action"] != planned["executed_action"]).any(-1)
    assert 0.1 < float(moved.float().mean()) < 0.5  # the kicked share of the pick, reach and adjust steps
    diff = planned["action"][moved] - planned["executed_action"][moved]
    assert torch.equal(diff[:, 6], torch.zeros_like(diff[:, 6])) and float(diff[:, :6].abs().max()) < 0.5
    assert not bool(moved[planned["skill"] == Skill.INSERT].any())
    with pytest.raises(ValueError, match="perturb_label"):
        HeuristicConfig(perturb_label="kicked")
    # the policy's out_keys follow the config it acts with, also one set after construction
    policy = HeuristicPolicy("square_table")
    assert PLANNED_ACTION_KEY not in policy.out_keys
    policy.fsm.config = HeuristicConfig(perturb_label="planned")
    assert policy.out_keys == ["action", "skill", PLANNED_ACTION_KEY]
    with pytest.raises(ValueError, match="perturb_in_hole_scale"):
        HeuristicConfig(perturb_in_hole_scale=-0.5)


@pytest.mark.parametrize("fraction", [0.85, 1.0])
def test_adjust_turns_the_wrist_back_to_the_configured_share_of_its_range(fraction):
    # The regrasp's twist is drawn from [adjust_twist, adjust_twist + spread] of the wrist's range
    # (proprio's last entry); 1.0 takes it to the joint's stop, where a learner that overturns lands.
    limit = CellConfig().wrist_limit
    rows = EpisodeRunner("square_table", seed=3, heuristic={"adjust_twist": fraction, "adjust_twist_spread": 0.0})(0)
    adjusted = (rows["skill"] == Skill.ADJUST) & rows["next", "skill_done"].reshape(-1)
    twist = rows["next", "observation", "proprio"][adjusted][:, -1]
    assert len(twist) >= 1
    torch.testing.assert_close(twist, torch.full_like(twist, fraction * limit), atol=0.06, rtol=0.0)


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_adjust_ends_with_open_fingers_around_the_bar_and_screw_closes_them(furniture):
    # The regrasp's close is screw's first step, where every step closes the gripper, rather
    # than one closing step at the end of an adjust that opens on all the others.
    from torchrl_test.envs.furniture import get_furniture
    from torchrl_test.envs.observations import PROPRIO

    rows = EpisodeRunner(furniture, seed=3)(0)
    width = PROPRIO.get(rows["next", "observation", "proprio"], "gripper_width")[:, 0]
    ends = torch.nonzero((rows["skill"] == Skill.ADJUST) & rows["next", "skill_done"].reshape(-1)).squeeze(-1)
    assert len(ends) >= 1 and bool(rows["next", "success"][-1])
    assert (width[ends] > get_furniture(furniture).leg_width + 0.005).all()
    assert (rows["skill"][ends + 1] == Skill.SCREW).all()
    adjust = rows["action"][rows["skill"] == Skill.ADJUST]
    assert (adjust[adjust[:, 6] > 0, :6] == 0).all()  # closed only in a pause, keeping screw's grip
    assert (rows["action"][rows["skill"] == Skill.SCREW][:, 6] > 0).all()


def test_the_regrasp_comes_down_to_the_legs_grasp_point_wherever_the_tool_released():
    # Released 4 mm up the bar and 1 mm beside it (a regrasp that landed short, a kick): the
    # adjust's come-down aims at the grasp point of the leg as it stands, so the grasps do not
    # creep along the bar.
    from torchrl_test.envs.furniture import get_furniture
    from torchrl_test.envs.geometry import quat_rotate
    from torchrl_test.envs.scene import grasp_candidates, leg_geometry

    spec = get_furniture("stool")
    fsm = SkillFSM(spec, HeuristicConfig())
    fsm.skill = Skill.ADJUST
    leg = np.concatenate([[0.02, -0.07, 0.01], axis_angle_quat([0.0, 0.0, 0.3])])
    grasp, candidates = grasp_candidates(spec, leg)
    bar_axis = quat_rotate(leg[3:], leg_geometry(spec)["bar_axis"])
    released = grasp + 0.004 * bar_axis + [0.001, 0.0, 0.0]
    obs = {"tcp_pos": released, "tcp_quat": candidates[3], "leg_pose": leg, "top_pose": np.array([0, -0.07, 0, 1, 0, 0, 0.0]),
           "gripper_width": 0.06, "thread_depth": 0.002, "skill_done": False, "safety": 0, "closing": False}
    down = fsm._plan(obs)[-1]
    np.testing.assert_allclose(down.pos, grasp, atol=1e-12)
    assert np.linalg.norm(down.pos - released) > 0.003
    assert down.grip < 0


def test_a_screw_with_the_wrist_out_of_room_holds_instead_of_planning_nothing():
    # Closed on the bar with the wrist already at its limit (an adjust that ended short of
    # turning back): screw has no turn to make, so it holds, and its end switches to adjust.
    from torchrl_test.envs.furniture import get_furniture
    from torchrl_test.envs.scene import grasp_candidates

    spec = get_furniture("square_table")
    fsm = SkillFSM(spec, HeuristicConfig())
    fsm.skill = Skill.SCREW
    leg = np.concatenate([[0.0, -0.07, 0.02], [1.0, 0.0, 0.0, 0.0]])
    grasp, candidates = grasp_candidates(spec, leg)
    limit = fsm.cell_config.wrist_limit
    quat = quat_mul(axis_angle_quat([0.0, 0.0, -limit]), TOOL_DOWN)  # twisted to the limit the screw turns towards
    obs = {"tcp_pos": grasp, "tcp_quat": quat, "leg_pose": leg, "top_pose": np.array([0, -0.07, 0, 1, 0, 0, 0.0]),
           "gripper_width": 0.03, "thread_depth": 0.002, "skill_done": False, "safety": 0, "closing": True}
    plan = fsm._plan(obs)
    assert len(plan) == 1 and plan[0].grip > 0
    np.testing.assert_allclose(plan[0].pos, grasp)
