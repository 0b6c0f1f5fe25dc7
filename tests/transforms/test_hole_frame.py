"""Observations and actions read in the hole's frame: a tilted hole looks upright, nothing is lost."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.task import (
    PROPRIO_DIM,
    PROPRIO_TCP_QUAT,
    VISION_AXIS_TURN,
    VISION_DIM,
    VISION_HOLE_QUAT,
    VISION_LEG_QUAT,
    VISION_TIP_IN_HOLE,
    VISION_TIP_OFFSET,
)
from torchrl_test.evaluation import load_policy, make_eval_env, read_checkpoint, train_method
from torchrl_test.evaluation.methods import frame_of
from torchrl_test.skills import Skill
from torchrl_test.transforms.hole_frame import (
    WORLD_FRAME_SKILLS,
    HoleFrameActor,
    action_to_world,
    hole_tilt,
    to_hole_frame,
    world_skills_of,
)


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
    vision[:, VISION_HOLE_QUAT] = hole
    vision[:, VISION_LEG_QUAT] = _random_quats(n, g).float()
    proprio = torch.randn(n, PROPRIO_DIM, generator=g)
    proprio[:, PROPRIO_TCP_QUAT] = _random_quats(n, g).float()
    action = torch.rand(n, 7, generator=g) - 0.5
    return TensorDict({("observation", "vision"): vision, ("observation", "proprio"): proprio,
                       ("observation", "tactile"): torch.randn(n, 2, 4, 9, 7, generator=g), "action": action},
                      [n])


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
    out = to_hole_frame(td)
    for key in [("observation", "vision"), ("observation", "proprio"), ("observation", "tactile"), "action"]:
        assert torch.allclose(out[key], td[key], atol=1e-6), key


def test_a_tilted_hole_reads_upright_and_the_action_goes_back_to_the_world():
    td = _steps(tilt_deg=8.0)
    before = td.clone()
    out = to_hole_frame(td)
    assert (td == before).all()  # the input is not modified
    hole = out["observation", "vision"][:, VISION_HOLE_QUAT].double()
    assert torch.allclose(_axis(hole), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(6, 3), atol=1e-6)
    # lengths, the tip in the hole's frame (already hole-relative) and the tactile images are kept
    for s in (VISION_TIP_OFFSET, VISION_AXIS_TURN):
        assert torch.allclose(out["observation", "vision"][:, s].norm(dim=-1), td["observation", "vision"][:, s].norm(dim=-1), atol=1e-5)
    assert torch.equal(out["observation", "vision"][:, VISION_TIP_IN_HOLE], td["observation", "vision"][:, VISION_TIP_IN_HOLE])
    assert torch.equal(out["observation", "tactile"], td["observation", "tactile"])
    # the angle between the tool's and the leg's orientation does not depend on the frame
    def rel(x):
        return (x["observation", "proprio"][:, PROPRIO_TCP_QUAT] * x["observation", "vision"][:, VISION_LEG_QUAT]).sum(-1).abs()
    assert torch.allclose(rel(out), rel(td), atol=1e-5)
    assert not torch.allclose(out["action"][:, :6], td["action"][:, :6], atol=1e-3)
    assert torch.allclose(action_to_world(out["action"], td["observation", "vision"]), td["action"], atol=1e-5)
    assert torch.equal(out["action"][:, 6], td["action"][:, 6])  # the gripper command has no frame


def test_each_step_and_its_next_observation_are_read_in_their_own_frame():
    td = _steps(n=4, tilt_deg=8.0)
    nxt = _steps(n=4, tilt_deg=0.0, seed=1)
    td.set(("next", "observation"), nxt["observation"])
    out = to_hole_frame(td)
    assert torch.allclose(out["next", "observation", "vision"], nxt["observation", "vision"], atol=1e-6)
    windows = torch.stack([td, td], 0)  # [2, 4]: windows are turned step by step alike
    assert torch.allclose(to_hole_frame(windows)["action"][1], out["action"], atol=1e-6)
    with pytest.raises(KeyError, match="vision"):
        to_hole_frame(TensorDict({("observation", "proprio"): torch.zeros(2, PROPRIO_DIM)}, [2]))


def test_the_hole_frame_matches_the_cells_tilted_holes():
    """On a stool the estimated hole axis reads as z; the tip's offset keeps its length."""
    env = FurnitureEnv("stool", seed=0)
    td = env.reset()
    vision = td["observation", "vision"][None]
    out = to_hole_frame(TensorDict({("observation", "vision"): vision}, [1]))
    axis = _axis(out["observation", "vision"][0, VISION_HOLE_QUAT].double())
    world_axis = _axis(vision[0, VISION_HOLE_QUAT].double())
    assert math.degrees(math.acos(float(world_axis[2]))) == pytest.approx(8.0, abs=1.5)  # the stool's holes lean
    assert np.allclose(axis.numpy(), [0.0, 0.0, 1.0], atol=1e-5)
    env.close()


def test_the_actor_wrapper_acts_along_the_hole_axis():
    down = TensorDictModule(lambda v: torch.tensor([0.0, 0.0, -0.5, 0.0, 0.0, 0.3, 1.0]).expand(v.shape[0], 7),
                            in_keys=[("observation", "vision")], out_keys=["action"])
    td = _steps(n=3, tilt_deg=8.0)
    world = td["observation", "vision"].clone()
    out = HoleFrameActor(down)(td.exclude("action"))
    assert torch.equal(out["observation", "vision"], world)  # the input's observations stay in the world frame
    hole_axis = _axis(td["observation", "vision"][:, VISION_HOLE_QUAT].double()).float()
    assert torch.allclose(out["action"][:, :3], -0.5 * hole_axis, atol=1e-5)  # down the hole's axis
    assert torch.allclose(out["action"][:, 3:6], 0.3 * hole_axis, atol=1e-5)  # a turn about it


def test_a_hole_frame_checkpoint_is_deployed_in_the_hole_frame(tmp_path):
    steps = synthetic_trajectories(4, seed=0)
    model = {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}
    path = train_method("test", steps, tmp_path / "hole.pt", num_batches=2, batch_size=4, context_length=4,
                        model=model, frame="hole")
    assert read_checkpoint(path)["frame"] == "hole"
    policy = load_policy(path)
    assert isinstance(policy.actor, HoleFrameActor)
    env = make_eval_env("stool", seed=0)
    assert env.rollout(3, policy)["action"].abs().max() <= 1.0
    world = train_method("test", steps, tmp_path / "world.pt", num_batches=2, batch_size=4, context_length=4,
                         model=model, frame="world")
    assert not isinstance(load_policy(world).actor, HoleFrameActor)
    with pytest.raises(ValueError, match="frame must be one of"):
        train_method("test", steps, tmp_path / "bad.pt", num_batches=1, model=model, frame="tool")


def test_the_skill_frame_keeps_the_pick_in_the_world_and_turns_the_other_skills():
    td = _steps(n=6, tilt_deg=8.0)
    td.set("skill", torch.tensor([0, 1, 2, 3, 4, 0]))
    nxt = _steps(n=6, tilt_deg=8.0, seed=1)
    td.set(("next", "observation"), nxt["observation"])
    out = to_hole_frame(td, world_skills=world_skills_of("skill"))
    hole = to_hole_frame(td)
    pick = td["skill"] == int(Skill.PICK)
    for key in [("observation", "vision"), ("observation", "proprio"), ("next", "observation", "vision"), "action"]:
        assert torch.equal(out[key][pick], td[key][pick]), key  # the pick: the world's frame
        assert torch.allclose(out[key][~pick], hole[key][~pick]), key  # the others: the hole's
    assert not torch.allclose(hole["action"][pick], td["action"][pick], atol=1e-3)
    back = action_to_world(out["action"], td["observation", "vision"], td["skill"], WORLD_FRAME_SKILLS)
    assert torch.allclose(back, td["action"], atol=1e-5)
    windows = torch.stack([td, td], 0)  # [2, 6]: each step of a window by its own skill
    assert torch.allclose(to_hole_frame(windows, world_skills=WORLD_FRAME_SKILLS)["action"][1], out["action"])
    with pytest.raises(KeyError, match="skill label"):
        to_hole_frame(td.exclude("skill"), world_skills=WORLD_FRAME_SKILLS)
    assert world_skills_of("hole") == () and world_skills_of("skill") == (int(Skill.PICK),)


def test_the_skill_frame_actor_picks_upright_and_reaches_along_the_hole_axis():
    down = TensorDictModule(lambda v: torch.tensor([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0]).expand(v.shape[0], 7),
                            in_keys=[("observation", "vision")], out_keys=["action"])
    td = _steps(n=2, tilt_deg=8.0).exclude("action")
    td.set("skill", torch.tensor([int(Skill.PICK), int(Skill.REACH)]))
    actor = HoleFrameActor(down, world_skills=WORLD_FRAME_SKILLS)
    assert "skill" in actor.in_keys
    out = actor(td)
    hole_axis = _axis(td["observation", "vision"][1, VISION_HOLE_QUAT].double()).float()
    assert torch.allclose(out["action"][0, :3], torch.tensor([0.0, 0.0, -0.5]), atol=1e-6)  # straight down
    assert torch.allclose(out["action"][1, :3], -0.5 * hole_axis, atol=1e-5)  # down the hole's axis


def test_a_skill_frame_is_the_hole_frame_for_a_method_without_skills(tmp_path):
    assert [frame_of(m, "skill") for m in ("test", "test_wo_tepo", "test_wo_stm", "lstm_gmm", "bc_gsa")] == [
        "skill", "skill", "hole", "hole", "hole"]
    assert frame_of("lstm_gmm", "world") == "world"
    steps = synthetic_trajectories(4, seed=0)
    model = {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}
    path = train_method("test", steps, tmp_path / "skill.pt", num_batches=2, batch_size=4, context_length=4,
                        model=model)  # the default
    assert read_checkpoint(path)["frame"] == "skill"
    policy = load_policy(path)
    assert isinstance(policy.actor, HoleFrameActor) and policy.actor.world_skills == WORLD_FRAME_SKILLS
    assert make_eval_env("stool", seed=0).rollout(3, policy)["action"].abs().max() <= 1.0
    lstm = train_method("lstm_gmm", steps, tmp_path / "lstm.pt", num_batches=2, batch_size=4, context_length=4,
                        model={"hidden_size": 8}, frame="skill")
    assert read_checkpoint(lstm)["frame"] == "hole"
    assert load_policy(lstm).actor.world_skills == ()
