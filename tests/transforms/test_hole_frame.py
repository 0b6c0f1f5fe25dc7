"""Observations and actions read in the hole's frame (:class:`HoleFrame`): a tilted hole looks
upright, nothing is lost, and the transform does the same on data and on an env."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, RenameTransform
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.observations import PROPRIO, PROPRIO_DIM, VISION, VISION_DIM
from torchrl_test.evaluation import RAW_OBSERVATION_KEY, make_eval_env
from torchrl_test.methods import get_method, load_policy, read_checkpoint, train_method
from torchrl_test.skills import Skill
from torchrl_test.transforms import (
    DEFAULT_IGNORE_FIELDS,
    DEFAULT_SQUASH_FIELDS,
    WORLD_FRAME_SKILLS,
    DatasetNorm,
    HoleFrame,
    action_stats,
    ignored_entries,
    observation_stats,
    squashed_entries,
)
from torchrl_test.transforms.hole_frame import hole_tilt

MODALITIES = ("proprio", "vision", "tactile")
IDENTITY = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)


def _axis(q: torch.Tensor) -> torch.Tensor:
    """The z axis of unit quaternions ``[..., 4]`` (w first)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)


def _random_quats(n: int, generator: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def _steps(n: int = 6, tilt_deg: float = 8.0, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    half = math.radians(tilt_deg) / 2
    hole = torch.tensor([math.cos(half), math.sin(half), 0.0, 0.0]).expand(n, 4)  # tilted about x
    vision = torch.randn(n, VISION_DIM, generator=g)
    vision[:, VISION.slice("hole_quat")] = hole
    vision[:, VISION.slice("leg_quat")] = _random_quats(n, g).float()
    proprio = torch.randn(n, PROPRIO_DIM, generator=g)
    proprio[:, PROPRIO.slice("tcp_quat")] = _random_quats(n, g).float()
    action = torch.rand(n, 7, generator=g) - 0.5
    return TensorDict({("observation", "vision"): vision, ("observation", "proprio"): proprio,
                       ("observation", "tactile"): torch.randn(n, 2, 4, 9, 7, generator=g), "action": action},
                      [n])


def _hole_quat(td, prefix=("observation",)) -> torch.Tensor:
    return VISION.get(td[(*prefix, "vision")], "hole_quat").double()


def test_the_tilt_carries_z_onto_the_hole_axis_and_only_that():
    g = torch.Generator().manual_seed(0)
    holes = _random_quats(32, g)
    tilt = hole_tilt(holes)
    assert torch.allclose(_axis(tilt), _axis(holes), atol=1e-9)
    # the shortest such rotation: its axis lies in the horizontal plane (no turn about z)
    assert torch.allclose(tilt[:, 3], torch.zeros(32, dtype=tilt.dtype), atol=1e-9)
    assert torch.equal(hole_tilt(torch.zeros(2, 4)), torch.tensor([[1.0, 0, 0, 0]] * 2))
    upside_down = torch.tensor([[0.0, 1.0, 0.0, 0.0]])  # the axis along -z: no single shortest turn
    assert torch.equal(hole_tilt(upside_down), torch.tensor([[1.0, 0, 0, 0]]))


def test_an_upright_hole_leaves_everything_as_it_was():
    td = _steps(tilt_deg=0.0)
    out = HoleFrame("hole")(td.clone())
    for key in [("observation", "vision"), ("observation", "proprio"), ("observation", "tactile"), "action"]:
        assert torch.allclose(out[key], td[key], atol=1e-6), key
    assert torch.allclose(out["frame_rotation"], IDENTITY.expand(6, 4), atol=1e-7)


def test_a_tilted_hole_reads_upright_and_the_action_goes_back_to_the_world():
    td = _steps(tilt_deg=8.0)
    before = td.clone()
    frame = HoleFrame("hole")
    out = frame(td.clone(False))  # a shallow copy: the input's tensors are shared with it
    assert (td == before).all()  # the input's tensors are not written in place
    hole = _hole_quat(out)
    assert torch.allclose(_axis(hole), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(6, 3), atol=1e-6)
    # the rotation it read the step in: from the hole frame to the world's, the hole's own tilt
    assert out["frame_rotation"].dtype == torch.float64
    assert torch.allclose(out["frame_rotation"], hole_tilt(_hole_quat(td)), atol=1e-12)
    # lengths, the tip in the hole's frame (already hole-relative) and the tactile images are kept
    for name in ("tip_offset", "axis_turn"):
        assert torch.allclose(VISION.get(out["observation", "vision"], name).norm(dim=-1),
                              VISION.get(td["observation", "vision"], name).norm(dim=-1), atol=1e-5)
    assert torch.equal(VISION.get(out["observation", "vision"], "tip_in_hole"),
                       VISION.get(td["observation", "vision"], "tip_in_hole"))
    assert torch.equal(out["observation", "tactile"], td["observation", "tactile"])
    # the angle between the tool's and the leg's orientation does not depend on the frame
    def rel(x):
        return (PROPRIO.get(x["observation", "proprio"], "tcp_quat")
                * VISION.get(x["observation", "vision"], "leg_quat")).sum(-1).abs()
    assert torch.allclose(rel(out), rel(td), atol=1e-5)
    assert not torch.allclose(out["action"][:, :6], td["action"][:, :6], atol=1e-3)
    assert torch.allclose(frame.inv(out.clone())["action"], td["action"], atol=1e-5)
    assert torch.equal(out["action"][:, 6], td["action"][:, 6])  # the gripper command has no frame


def test_a_move_down_a_tilted_axis_is_minus_z_in_the_hole_frame_and_back():
    td = _steps(n=3, tilt_deg=8.0)
    hole_axis = _axis(_hole_quat(td)).float()
    frame = HoleFrame("hole")
    # on data: a world action down the hole's axis and turning about it reads as -z and a turn about z
    world = torch.cat([-0.5 * hole_axis, 0.3 * hole_axis, torch.ones(3, 1)], -1)
    out = frame(td.clone().set("action", world))
    assert torch.allclose(out["action"], torch.tensor([0.0, 0.0, -0.5, 0.0, 0.0, 0.3, 1.0]).expand(3, 7), atol=1e-5)
    # back to the world: a policy acting along z in the hole frame acts down the hole's axis
    out.set("action", torch.tensor([0.0, 0.0, -0.5, 0.0, 0.0, 0.3, 1.0]).expand(3, 7).clone())
    back = frame.inv(out)["action"]
    assert torch.allclose(back[:, :3], -0.5 * hole_axis, atol=1e-5)  # down the hole's axis
    assert torch.allclose(back[:, 3:6], 0.3 * hole_axis, atol=1e-5)  # a turn about it


@pytest.mark.parametrize("frame", ["world", "hole", "skill"])
def test_inv_recovers_the_action_of_every_step_on_data(frame):
    td = _steps(n=8, tilt_deg=8.0)
    g = torch.Generator().manual_seed(3)
    td["observation", "vision"][:, VISION.slice("hole_quat")] = _random_quats(8, g).float()  # any tilt
    td.set("skill", torch.tensor([0, 1, 2, 3, 4, 0, 1, 2]))
    transform = HoleFrame(frame)
    for data in (td, torch.stack([td, _steps(n=8, seed=1).set("skill", td["skill"])], 0)):  # [N] steps, [B, H] windows
        out = transform(data.clone())
        assert out["frame_rotation"].shape == (*data.shape, 4)
        assert torch.allclose(transform.inv(out)["action"], data["action"], atol=1e-5)
        # action_from_env is the map that inv undoes
        again = transform.action_from_env(out.clone().set("action", data["action"].clone()))
        assert torch.allclose(again["action"].clamp(-1, 1), transform(data.clone())["action"], atol=1e-6)
    turned = transform(td.clone())
    if frame == "world":
        assert torch.equal(turned["action"], td["action"]) and torch.equal(turned["observation", "vision"],
                                                                             td["observation", "vision"])
    else:
        assert not torch.allclose(turned["action"], td["action"], atol=1e-3)
    with pytest.raises(KeyError, match="frame_rotation"):
        transform.inv(td.clone())


def test_each_step_and_its_next_observation_are_read_in_their_own_frame():
    td = _steps(n=4, tilt_deg=8.0)
    nxt = _steps(n=4, tilt_deg=0.0, seed=1)
    td.set(("next", "observation"), nxt["observation"])
    out = HoleFrame("hole")(td.clone())
    assert torch.allclose(out["next", "observation", "vision"], nxt["observation", "vision"], atol=1e-6)
    assert not torch.allclose(out["observation", "vision"], td["observation", "vision"], atol=1e-3)
    windows = torch.stack([td, td], 0)  # [2, 4]: windows are turned step by step alike
    assert torch.allclose(HoleFrame("hole")(windows.clone())["action"][1], out["action"], atol=1e-6)
    with pytest.raises(KeyError, match="vision"):
        HoleFrame("hole")(TensorDict({("observation", "proprio"): torch.zeros(2, PROPRIO_DIM)}, [2]))
    with pytest.raises(ValueError, match="frame must be one of"):
        HoleFrame("tool")


def test_the_hole_frame_matches_the_cells_tilted_holes():
    """On a stool the estimated hole axis reads as z; the tip's offset keeps its length."""
    raw = FurnitureEnv("stool", seed=0).reset()
    env = TransformedEnv(FurnitureEnv("stool", seed=0), HoleFrame("hole"))
    td = env.reset()
    world_axis = _axis(_hole_quat(raw))
    assert math.degrees(math.acos(float(world_axis[2]))) == pytest.approx(8.0, abs=1.5)  # the stool's holes lean
    assert np.allclose(_axis(_hole_quat(td)).numpy(), [0.0, 0.0, 1.0], atol=1e-5)
    assert VISION.get(td["observation", "vision"], "tip_offset").norm() == pytest.approx(
        float(VISION.get(raw["observation", "vision"], "tip_offset").norm()), abs=1e-6)
    # the env's frame at reset is the one forward gives the same observation
    data = HoleFrame("hole")(raw.select("observation").clone()[None])
    for m in MODALITIES:
        assert torch.allclose(td["observation", m], data["observation", m][0], atol=1e-6), m
    assert torch.allclose(td["frame_rotation"], hole_tilt(_hole_quat(raw)))
    # under "skill" the reset's observation is the pick's: the world's frame
    skill = TransformedEnv(FurnitureEnv("stool", seed=0), HoleFrame("skill")).reset()
    assert torch.equal(skill["observation", "vision"], raw["observation", "vision"])
    assert torch.equal(skill["frame_rotation"], IDENTITY)
    env.close()


def test_the_skill_frame_keeps_the_pick_in_the_world_and_turns_the_other_skills():
    td = _steps(n=6, tilt_deg=8.0)
    td.set("skill", torch.tensor([0, 1, 2, 3, 4, 0]))
    nxt = _steps(n=6, tilt_deg=8.0, seed=1)
    td.set(("next", "observation"), nxt["observation"])
    skill_frame = HoleFrame("skill")
    assert skill_frame.world_skills == WORLD_FRAME_SKILLS == (int(Skill.PICK),) and HoleFrame("hole").world_skills == ()
    out = skill_frame(td.clone())
    hole = HoleFrame("hole")(td.clone())
    pick = td["skill"] == int(Skill.PICK)
    for key in [("observation", "vision"), ("observation", "proprio"), ("next", "observation", "vision"), "action"]:
        assert torch.equal(out[key][pick], td[key][pick]), key  # the pick: the world's frame
        assert torch.allclose(out[key][~pick], hole[key][~pick]), key  # the others: the hole's
    assert not torch.allclose(hole["action"][pick], td["action"][pick], atol=1e-3)
    assert torch.allclose(skill_frame.inv(out.clone())["action"], td["action"], atol=1e-5)
    windows = torch.stack([td, td], 0)  # [2, 6]: each step of a window by its own skill
    assert torch.allclose(skill_frame(windows.clone())["action"][1], out["action"])
    with pytest.raises(KeyError, match="skill label"):
        skill_frame(td.exclude("skill"))
    HoleFrame("hole")(td.exclude("skill"))  # the hole's frame needs no label


def test_the_skill_frame_picks_upright_and_reaches_along_the_hole_axis():
    td = _steps(n=2, tilt_deg=8.0).exclude("action")
    td.set("skill", torch.tensor([int(Skill.PICK), int(Skill.REACH)]))
    frame = HoleFrame("skill")
    out = frame(td.clone())
    out.set("action", torch.tensor([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0]).expand(2, 7).clone())  # down, in the frame
    action = frame.inv(out)["action"]
    hole_axis = _axis(_hole_quat(td)[1]).float()
    assert torch.allclose(action[0, :3], torch.tensor([0.0, 0.0, -0.5]), atol=1e-6)  # straight down
    assert torch.allclose(action[1, :3], -0.5 * hole_axis, atol=1e-5)  # down the hole's axis


def _norm_of(frame: HoleFrame) -> DatasetNorm:
    steps = frame(synthetic_trajectories(2, seed=0))
    stats = observation_stats(steps, MODALITIES, squash=squashed_entries(DEFAULT_SQUASH_FIELDS),
                              ignore=ignored_entries(DEFAULT_IGNORE_FIELDS))
    return DatasetNorm(stats, action_stats(steps))


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_the_transformed_env_passes_the_spec_check(furniture):
    env = TransformedEnv(FurnitureEnv(furniture, seed=0), Compose(HoleFrame("skill"), _norm_of(HoleFrame("skill"))))
    check_env_specs(env, seed=0)
    assert env.observation_spec["frame_rotation"].shape == (4,)
    env.close()


def test_the_env_frames_each_observation_by_the_skill_that_was_executing():
    """A heuristic stool rollout through the env transform: where a step's skill is the previous
    step's, the observation the env framed equals the one ``forward`` frames from the raw step's
    own label; at a switch the env read it in the frame of the skill that ended (the pick's: the
    world's), data in the new skill's. The next observation is the executed skill's on both."""
    frame = HoleFrame("skill")
    env = TransformedEnv(FurnitureEnv("stool", seed=0), Compose(
        RenameTransform([("observation", m) for m in MODALITIES], [("raw", m) for m in MODALITIES], create_copy=True),
        frame))
    heuristic = HeuristicPolicy("stool", seed=0, observation_key="raw")  # reads the cell's own observations
    td, steps = env.reset(), []
    for _ in range(40):
        world = heuristic(td.clone())
        td.set("skill", world["skill"])
        td = frame.action_from_env(td.set("action", world["action"].clone()))  # the expert's action in the frame
        td = env.step(td)
        steps.append(td.clone().set("world_action", world["action"]))
        td = step_mdp(td)
    rollout = torch.stack(steps)
    skill = rollout["skill"]
    previous = torch.cat([torch.tensor([int(Skill.PICK)]), skill[:-1]])  # at the reset: the initial skill
    same = skill == previous
    assert {int(Skill.PICK), int(Skill.REACH)} <= set(skill.tolist()) and (~same).any()
    data = TensorDict({"observation": rollout["raw"].clone(), ("next", "observation"): rollout["next", "raw"].clone(),
                       "skill": skill, "action": rollout["world_action"]}, rollout.shape)
    framed = frame(data)
    for m in MODALITIES:
        assert torch.equal(rollout["observation", m][same], framed["observation", m][same]), m
        assert torch.equal(rollout["next", "observation", m], framed["next", "observation", m]), m
    assert torch.equal(rollout["action"][same].clamp(-1.0, 1.0), framed["action"][same])
    # the first reach step: framed as the pick's (the world's) by the env, as the reach's by data
    switch = torch.nonzero((skill == int(Skill.REACH)) & (previous == int(Skill.PICK))).squeeze(-1)
    assert switch.numel() == 1
    assert torch.equal(rollout["observation", "vision"][switch], rollout["raw", "vision"][switch])
    assert not torch.allclose(framed["observation", "vision"][switch], rollout["raw", "vision"][switch], atol=1e-3)
    # the reach is read upright; the cell received the expert's world actions (inv undid action_from_env)
    reach = skill == int(Skill.REACH)
    assert not torch.allclose(rollout["observation", "vision"][reach & same], rollout["raw", "vision"][reach & same])
    plain = FurnitureEnv("stool", seed=0).rollout(40, HeuristicPolicy("stool", seed=0))
    assert torch.equal(plain["skill"], skill)
    torch.testing.assert_close(plain["next", "observation", "vision"], rollout["next", "raw", "vision"],
                               rtol=0, atol=1e-5)
    env.close()


TINY = {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}


def _config(method="test", frame=None, model=None):
    return {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2},
            "models": {method: model or TINY}, "preprocess": {} if frame is None else {"frame": frame}}


def _frame_of(policy) -> HoleFrame:
    frames = [t for t in policy.env_transform if isinstance(t, HoleFrame)]
    assert len(frames) == 1
    return frames[0]


def test_a_hole_frame_checkpoint_is_deployed_in_the_hole_frame(tmp_path):
    steps = synthetic_trajectories(4, seed=0)
    path = train_method("test", steps, tmp_path / "hole.pt", _config(frame="hole"))
    assert read_checkpoint(path)["preprocessing"]["frame"] == "hole"
    policy = load_policy(path)
    assert _frame_of(policy).frame == "hole"
    env = make_eval_env("stool", seed=0, transform=policy.env_transform)
    rollout = env.rollout(3, policy)
    # the policy read every step in the stool's tilted hole frame
    raw = rollout[RAW_OBSERVATION_KEY, "vision"]
    assert torch.allclose(rollout["frame_rotation"], hole_tilt(VISION.get(raw, "hole_quat").double()))
    assert not torch.allclose(rollout["frame_rotation"], IDENTITY.expand(3, 4), atol=1e-3)
    world = train_method("test", steps, tmp_path / "world.pt", _config(frame="world"))
    assert _frame_of(load_policy(world)).frame == "world"
    with pytest.raises(ValueError, match="frame must be one of"):
        train_method("test", steps, tmp_path / "bad.pt", _config(frame="tool"))


def test_a_skill_frame_is_the_hole_frame_for_a_method_without_skills(tmp_path):
    assert [get_method(m).frame("skill") for m in ("test", "test_wo_tepo", "test_wo_stm", "lstm_gmm", "bc_gsa")] == [
        "skill", "skill", "hole", "hole", "hole"]
    assert get_method("lstm_gmm").frame("world") == "world"
    steps = synthetic_trajectories(4, seed=0)
    path = train_method("test", steps, tmp_path / "skill.pt", _config())  # the default
    assert read_checkpoint(path)["preprocessing"]["frame"] == "skill"
    policy = load_policy(path)
    assert _frame_of(policy).world_skills == WORLD_FRAME_SKILLS
    rollout = make_eval_env("stool", seed=0, transform=policy.env_transform).rollout(3, policy)
    assert torch.equal(rollout["frame_rotation"][0], IDENTITY)  # the reset's pick: the world's frame
    lstm = train_method("lstm_gmm", steps, tmp_path / "lstm.pt", _config("lstm_gmm", "skill", {"hidden_size": 8}))
    assert read_checkpoint(lstm)["preprocessing"]["frame"] == "hole"
    assert _frame_of(load_policy(lstm)).world_skills == ()
