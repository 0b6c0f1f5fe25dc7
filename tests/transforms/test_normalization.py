"""DatasetNorm and its statistics: standardized observations and actions on data and on an env,
squashed fields, and features that enter as 0 (ignored or held constant by the data)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, RenameTransform
from torchrl.envs.utils import check_env_specs

from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.observations import PROPRIO, VISION
from torchrl_test.transforms import (
    DEFAULT_IGNORE_FIELDS,
    DEFAULT_SQUASH_FIELDS,
    DatasetNorm,
    action_stats,
    ignored_entries,
    observation_stats,
    squashed_entries,
)

MODALITIES = ["proprio", "vision", "tactile"]


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(6, seed=0)


def _norm(steps, **kwargs):
    return DatasetNorm(observation_stats(steps, MODALITIES, **kwargs), action_stats(steps))


def test_data_is_standardized_and_inv_gives_the_action_back(steps):
    norm = _norm(steps)
    out = norm(steps.clone())
    for m in ("proprio", "vision"):
        z = out["observation", m]
        finite = torch.isfinite(norm.stats[m]["scale"])
        assert finite.any()
        torch.testing.assert_close(z[:, finite].mean(0), torch.zeros(int(finite.sum())), atol=1e-4, rtol=0)
        torch.testing.assert_close(z[:, finite].std(0), torch.ones(int(finite.sum())), atol=1e-4, rtol=0)
    torch.testing.assert_close(out["action"].mean(0), torch.zeros(7), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["action"].std(0), torch.ones(7), atol=1e-4, rtol=0)
    assert torch.equal(out["skill"], steps["skill"])  # what is not an observation or the action stays
    torch.testing.assert_close(norm.inv(out.clone())["action"], steps["action"], atol=1e-5, rtol=0)
    # action_from_env is the map inv undoes: an action in the env's units, standardized
    torch.testing.assert_close(norm.action_from_env(steps.select("action").clone())["action"], out["action"])
    # [B, H] windows are standardized step by step alike
    windows = torch.stack([steps[:5], steps[5:10]], 0)
    torch.testing.assert_close(norm(windows.clone())["observation", "vision"][1], out["observation", "vision"][5:10])
    # without action statistics the action is left as it is, both ways
    plain = DatasetNorm(norm.stats)
    assert torch.equal(plain(steps.clone())["action"], steps["action"])
    assert torch.equal(plain.inv(steps.clone())["action"], steps["action"]) and plain.action_stats is None


def test_the_statistics_travel_in_the_state_dict(steps):
    norm = _norm(steps, squash=squashed_entries(DEFAULT_SQUASH_FIELDS))
    other = _norm(synthetic_trajectories(2, seed=5), squash=squashed_entries(DEFAULT_SQUASH_FIELDS))
    td = steps[:4].clone()
    assert not torch.allclose(other(td.clone())["observation", "vision"], norm(td.clone())["observation", "vision"])
    other.load_state_dict(norm.state_dict())
    for key in [("observation", m) for m in MODALITIES] + ["action"]:
        torch.testing.assert_close(other(td.clone())[key], norm(td.clone())[key])
    assert "_squash_vision" in norm.state_dict() and "_action_scale" in norm.state_dict()


def test_action_statistics_keep_a_constant_dimension_at_scale_one(steps):
    constant = steps.clone()
    constant["action"][:, 6] = 0.3  # a dimension the data never varies: a policy must still act on it
    stats = action_stats(constant)
    assert torch.allclose(stats["loc"], constant["action"].mean(0))
    assert torch.allclose(stats["scale"][:6], constant["action"].std(0)[:6]) and stats["scale"][6] == 1.0
    out = DatasetNorm({}, stats)(constant.select("action").clone())["action"]
    assert torch.allclose(out[:, 6], torch.zeros(len(constant)))


def test_taxel_grids_are_standardized_per_channel(steps):
    stats = observation_stats(steps, ["proprio", "tactile"])
    tactile = steps["observation", "tactile"]  # [N, pads, channels, rows, cols]
    assert stats["proprio"]["loc"].shape == (PROPRIO.dim,)
    assert stats["tactile"]["loc"].shape == (1, tactile.shape[2], 1, 1)
    depth = tactile[:, :, 0]
    torch.testing.assert_close(stats["tactile"]["loc"][0, 0, 0, 0], depth.mean())
    torch.testing.assert_close(stats["tactile"]["scale"][0, 0, 0, 0], depth.std())
    z = DatasetNorm(stats)(steps.select(("observation", "tactile")).clone())["observation", "tactile"]
    torch.testing.assert_close(z[:, :, 0], (depth - depth.mean()) / depth.std())
    with pytest.raises(KeyError, match="pixels"):
        observation_stats(steps, ["pixels"])


def test_features_the_data_holds_constant_enter_the_network_as_zero(steps):
    # The square table's holes are all upright: the x and y parts of their quaternions never move
    # in its data. Divided by a floor they would turn the stool's 8-degree tilt into dozens of
    # standard deviations; with an infinite scale they are 0 everywhere.
    steps = steps.clone()
    vision = steps["observation", "vision"]
    hole_quat = VISION.slice("hole_quat")
    vision[:, hole_quat] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    vision[:, hole_quat.start] = 1.0 + 1e-5 * torch.randn(len(steps))  # a spread under min_std: constant too
    stats = observation_stats(steps, ["vision"], min_std=1e-3)["vision"]
    constant = torch.zeros(VISION.dim, dtype=torch.bool)
    constant[hole_quat] = True
    assert torch.isinf(stats["scale"][constant]).all() and torch.isfinite(stats["scale"][~constant]).all()
    deployed = steps[:3].select(("observation", "vision")).clone()
    deployed["observation", "vision"][:, hole_quat] = torch.tensor([0.99, 0.07, -0.05, 0.0])  # a tilted hole
    z = DatasetNorm({"vision": stats})(deployed.clone())["observation", "vision"]
    assert torch.equal(z[:, constant], torch.zeros(3, 4))
    x = deployed["observation", "vision"]
    torch.testing.assert_close(z[:, ~constant], (x[:, ~constant] - stats["loc"][~constant]) / stats["scale"][~constant])


def test_ignored_fields_never_reach_the_network(steps):
    # Trained where the square table's holes stand, a policy that read the tool's or the hole's
    # position would head there on the stool; by default they enter as 0, the offsets between
    # the parts as they are (the hole's offset to the tool too: it depends on the furniture's grasp).
    assert DEFAULT_IGNORE_FIELDS == ("tcp_pos", "hole_pos", "hole_from_tool")
    ignore = ignored_entries(DEFAULT_IGNORE_FIELDS)
    assert ignore == {"proprio": [PROPRIO.slice("tcp_pos")],
                      "vision": [VISION.slice("hole_pos"), VISION.slice("hole_from_tool")]}
    with pytest.raises(KeyError, match="hole_xyz"):
        ignored_entries(["hole_xyz"])
    stats = observation_stats(steps, ["proprio", "vision"], ignore=ignore)
    assert torch.isinf(PROPRIO.get(stats["proprio"]["scale"], "tcp_pos")).all()
    kept = torch.ones(VISION.dim, dtype=torch.bool)
    for name in ("hole_pos", "hole_from_tool"):
        assert torch.isinf(VISION.get(stats["vision"]["scale"], name)).all()
        kept[VISION.slice(name)] = False
    plain = observation_stats(steps, ["vision"])["vision"]["scale"]
    assert torch.equal(stats["vision"]["scale"][kept], plain[kept])
    assert torch.isfinite(VISION.get(plain, "hole_pos")).all()
    norm = DatasetNorm(stats)
    td = steps[:3].select(("observation", "vision"), ("observation", "proprio")).clone()
    moved = td.clone()
    moved["observation", "vision"][:, VISION.slice("hole_pos")] += 0.05
    moved["observation", "proprio"][:, PROPRIO.slice("tcp_pos")] += 0.05
    for m in ("vision", "proprio"):
        torch.testing.assert_close(norm(moved.clone())["observation", m], norm(td.clone())["observation", m])
    moved["observation", "vision"][:, VISION.slice("tip_offset")] += 0.05  # a kept field still reads
    assert not torch.allclose(norm(moved.clone())["observation", "vision"], norm(td.clone())["observation", "vision"])
    # entries of modalities not asked for are skipped; ignoring a taxel grid is refused
    assert set(observation_stats(steps, ["proprio"], ignore=ignore)) == {"proprio"}
    with pytest.raises(ValueError, match="vector observations"):
        observation_stats(steps, ["tactile"], ignore={"tactile": [slice(0, 1)]})


def test_squashed_fields_are_resolved_near_zero_and_saturate_far_away(steps):
    squash = squashed_entries(DEFAULT_SQUASH_FIELDS)
    assert squash == {"vision": [(VISION.slice("tip_offset"), 0.005)]}
    stats = observation_stats(steps, ["vision"], squash=squash)["vision"]
    tip = VISION.slice("tip_offset")
    assert (stats["squash"][tip] == 0.005).all() and stats["squash"].sum() == pytest.approx(0.015)
    x = steps["observation", "vision"]
    squashed = torch.tanh(x[:, tip] / 0.005)
    torch.testing.assert_close(stats["loc"][tip], squashed.mean(0))
    torch.testing.assert_close(stats["scale"][tip], squashed.std(0))
    torch.testing.assert_close(stats["loc"][:3], x[:, :3].mean(0))  # the other entries: plain statistics
    norm = DatasetNorm({"vision": stats})
    td = steps[:3].select(("observation", "vision")).clone()
    z = norm(td.clone())["observation", "vision"]
    torch.testing.assert_close(z[:, tip], (squashed[:3] - stats["loc"][tip]) / stats["scale"][tip])
    torch.testing.assert_close(z[:, :3], (x[:3, :3] - stats["loc"][:3]) / stats["scale"][:3])

    def read(offset_x):
        probe = td[:1].clone()
        probe["observation", "vision"][:, tip] = torch.tensor([offset_x, 0.0, 0.0])
        return float(norm(probe)["observation", "vision"][0, tip.start] * stats["scale"][tip.start]
                     + stats["loc"][tip.start])

    # a millimetre apart near the hole reads as about a fifth of the squash's range; 5 cm apart far from it, as none
    assert read(0.002) - read(0.001) == pytest.approx(float(torch.tanh(torch.tensor(0.4)) - torch.tanh(torch.tensor(0.2))),
                                                      abs=1e-5)
    assert read(0.10) - read(0.05) < 1e-6 and read(0.10) == pytest.approx(1.0, abs=1e-6)
    assert "squash" not in observation_stats(steps, ["vision"])["vision"]
    assert set(observation_stats(steps, ["proprio"], squash=squash)) == {"proprio"}  # vision not asked: skipped


def test_squash_refuses_bad_specifications(steps):
    for scale in (0, -0.01, True, "5mm"):
        with pytest.raises(ValueError, match="tip_offset"):
            squashed_entries({"tip_offset": scale})
    with pytest.raises(KeyError, match="tip_xyz"):
        squashed_entries({"tip_xyz": 0.005})
    with pytest.raises(ValueError, match="vector observations"):
        observation_stats(steps, ["tactile"], squash={"tactile": [(slice(0, 1), 0.1)]})


def test_an_env_standardizes_its_observations_and_the_cell_gets_the_action_back(steps):
    modalities = ["proprio", "vision", "tactile"]
    norm = _norm(steps, squash=squashed_entries(DEFAULT_SQUASH_FIELDS), ignore=ignored_entries(DEFAULT_IGNORE_FIELDS))
    env = TransformedEnv(FurnitureEnv("square_table", seed=0), Compose(
        RenameTransform([("observation", m) for m in modalities], [("raw", m) for m in modalities], create_copy=True),
        norm))
    check_env_specs(env, seed=0)
    # the heuristic reads the cell's own observations and acts in its units: its action standardized
    heuristic = HeuristicPolicy("square_table", seed=0, observation_key="raw")

    def policy(td):
        td = heuristic(td)
        return norm.action_from_env(td.set("world_action", td["action"].clone()))

    env.set_seed(0)
    rollout = env.rollout(12, policy)
    reference = norm(TensorDict({"observation": rollout["raw"].clone(), "action": rollout["world_action"].clone()},
                                rollout.shape))
    following = norm(TensorDict({"observation": rollout["next", "raw"].clone()}, rollout.shape))
    for m in modalities:
        torch.testing.assert_close(rollout["observation", m], reference["observation", m])
        torch.testing.assert_close(rollout["next", "observation", m], following["observation", m])
        assert not torch.allclose(rollout["observation", m], rollout["raw", m])
    torch.testing.assert_close(rollout["action"], reference["action"])
    plain = FurnitureEnv("square_table", seed=0).rollout(12, HeuristicPolicy("square_table", seed=0))
    torch.testing.assert_close(plain["next", "observation", "vision"], rollout["next", "raw", "vision"], rtol=0, atol=1e-5)
    env.close()
