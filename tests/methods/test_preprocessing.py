"""What a learned method's data goes through (frame, standardization, skill labels), and its deployment.

The statistics are those of :mod:`torchrl_test.transforms.normalization`, fitted by
:func:`~torchrl_test.methods.data_transform` and carried by the checkpoint into the policy's
``env_transform``.
"""

import pytest
import torch
from tensordict import TensorDict

from torchrl_test.envs.observations import PROPRIO, PROPRIO_DIM, VISION
from torchrl_test.methods import (
    PREPROCESS_FIELDS,
    data_transform,
    env_transform,
    load_policy,
    read_checkpoint,
    train_method,
)
from torchrl_test.transforms import (
    DEFAULT_IGNORE_FIELDS,
    DEFAULT_SQUASH_FIELDS,
    ConstantSkill,
    DatasetNorm,
    HoleFrame,
    action_stats,
    ignored_entries,
    observation_stats,
    squashed_entries,
)

TIP = VISION.slice("tip_offset")
DEFAULT_SQUASH = {"vision": [(TIP, 0.005)]}
DEFAULT_IGNORE = {"proprio": [PROPRIO.slice("tcp_pos")], "vision": [VISION.slice("hole_pos"), VISION.slice("hole_from_tool")]}
WORLD = {"frame": "world", "squash": dict(DEFAULT_SQUASH_FIELDS), "ignore": list(DEFAULT_IGNORE_FIELDS)}


def test_the_data_transform_of_each_method(steps):
    for method, frame, constant in (("test", "skill", False), ("test_wo_tepo", "skill", False),
                                    ("test_wo_stm", "hole", True), ("lstm_gmm", "hole", True), ("bc_gsa", "hole", True)):
        transform, record = data_transform(method, steps, {"frame": "skill"})
        parts = list(transform)
        assert [type(t) for t in parts] == [ConstantSkill] * constant + [HoleFrame, DatasetNorm], method
        assert record["frame"] == parts[-2].frame == frame
        modalities = ["proprio", "vision"] + ([] if method == "test_wo_tepo" else ["tactile"])
        assert sorted(record["observation_stats"]) == sorted(modalities), method
        out = transform(steps.clone(False))
        assert bool((out["skill"] == 0).all()) == constant and bool((out["next_skill"] == 0).all()) == constant
        # the statistics are those of the steps in the method's frame (and its skill labels)
        framed = HoleFrame(frame)(steps.clone(False))
        expected = observation_stats(framed, modalities)
        for m in modalities:
            torch.testing.assert_close(record["observation_stats"][m]["loc"], expected[m]["loc"])
        torch.testing.assert_close(record["action_stats"]["scale"], action_stats(framed)["scale"])
        torch.testing.assert_close(out["action"].std(0)[:6], torch.ones(6), atol=1e-4, rtol=0)
    assert sorted(PREPROCESS_FIELDS) == ["frame", "ignore", "modalities", "squash", "standardize_actions"]
    with pytest.raises(KeyError, match=r"unknown preprocess fields \['scale'\]"):
        data_transform("test", steps, {"scale": 2})
    with pytest.raises(ValueError, match="flat"):
        data_transform("test", steps[:180].reshape(2, 90), {})
    assert steps["skill"].max() > 0  # the fixture is left as it was


def test_the_env_transform_deploys_the_record(steps):
    _, record = data_transform("test", steps, WORLD | {"frame": "skill"})
    deployed = env_transform(record)
    frame, norm = list(deployed)
    assert isinstance(frame, HoleFrame) and frame.frame == "skill"
    for m, stats in record["observation_stats"].items():
        for k, v in stats.items():
            assert torch.equal(norm.stats[m][k], v), (m, k)
    assert torch.equal(norm.action_stats["loc"], record["action_stats"]["loc"])
    _, raw = data_transform("test", steps, {"standardize_actions": False})
    assert raw["action_stats"] is None and not list(env_transform(raw))[1].standardize_actions


def test_observations_are_standardized_with_the_dataset_statistics(steps, tiny_config, tmp_path):
    path = train_method("bc_gsa", steps, tmp_path / "gsa.pt", tiny_config(preprocess=WORLD))
    ckpt = read_checkpoint(path)
    stats = ckpt["preprocessing"]["observation_stats"]["proprio"]
    x = steps["observation", "proprio"]
    assert torch.allclose(stats["loc"], x.mean(0)) and torch.allclose(stats["scale"][3:], x.std(0)[3:])
    assert torch.isinf(stats["scale"][:3]).all()  # the tool's position in the cell: ignored
    policy = load_policy(path)
    norm = list(policy.env_transform)[-1]
    assert isinstance(norm, DatasetNorm) and torch.equal(norm.stats["proprio"]["scale"], stats["scale"])
    # the network sees standardized inputs: its GSA normalization was fitted on them
    net = policy.actor.module[0]
    assert net.input_mean[:PROPRIO_DIM].abs().max() < 1e-4


def test_standardized_actions_are_trained_on_and_turned_back_into_the_cells_units(steps, tiny_config, tmp_path):
    constant = steps.clone()
    constant["action"][:, 6] = 0.3  # a dimension the data never varies keeps scale 1
    stats = action_stats(constant)
    assert torch.allclose(stats["loc"], constant["action"].mean(0))
    assert torch.allclose(stats["scale"][:6], constant["action"].std(0)[:6]) and stats["scale"][6] == 1.0
    # the transform standardizes the data's actions and turns the policy's back into raw units
    norm = DatasetNorm({}, stats)
    seen = norm(TensorDict({"action": constant["action"].clone()}, constant.shape))["action"]
    assert torch.allclose(seen[:, :6].mean(0), torch.zeros(6), atol=1e-5)
    assert torch.allclose(seen[:, :6].std(0), torch.ones(6), atol=1e-4)
    assert torch.allclose(norm.inv(TensorDict({"action": seen}, constant.shape))["action"], constant["action"], atol=1e-5)
    path = train_method("test", steps, tmp_path / "std.pt", tiny_config())  # the default
    ckpt = read_checkpoint(path)
    # the statistics of the actions it trained on: each skill's frame (the default)
    turned = HoleFrame("skill")(steps.clone(False))
    assert torch.allclose(ckpt["preprocessing"]["action_stats"]["scale"], action_stats(turned)["scale"])
    assert list(load_policy(path).env_transform)[-1].standardize_actions
    plain = train_method("test", steps, tmp_path / "raw.pt",
                         tiny_config(preprocess={"standardize_actions": False, "frame": "world"}))
    assert read_checkpoint(plain)["preprocessing"]["action_stats"] is None
    assert not list(load_policy(plain).env_transform)[-1].standardize_actions


def test_squashed_entries_travel_in_the_checkpoint_and_are_deployed(steps, tiny_config, tmp_path):
    stats = observation_stats(steps, ["vision"], squash=squashed_entries(DEFAULT_SQUASH_FIELDS),
                              ignore=DEFAULT_IGNORE)["vision"]
    assert (stats["squash"][TIP] == 0.005).all() and stats["squash"].sum() == pytest.approx(0.015)
    # the policy's env transform applies the squash of its checkpoint
    path = train_method("bc_gsa", steps, tmp_path / "gsa.pt", tiny_config(preprocess=WORLD))  # the world frame's
    recorded = read_checkpoint(path)["preprocessing"]["observation_stats"]["vision"]
    for k in ("squash", "loc", "scale"):
        torch.testing.assert_close(recorded[k], stats[k])
    norm = list(load_policy(path).env_transform)[-1]
    td = steps[:3].select(("observation", "vision")).clone()
    squashed = torch.tanh(td["observation", "vision"][:, TIP] / 0.005)
    expected = (squashed - stats["loc"][TIP]) / stats["scale"][TIP]
    torch.testing.assert_close(norm(td)["observation", "vision"][:, TIP], expected)
    plain = train_method("bc_gsa", steps, tmp_path / "plain.pt", tiny_config(preprocess={**WORLD, "squash": None}))
    assert "squash" not in read_checkpoint(plain)["preprocessing"]["observation_stats"]["vision"]


def test_positions_in_the_cell_never_reach_the_deployed_network(steps, tiny_config, tmp_path):
    # Trained where the square table's holes stand, a policy that read the tool's or the hole's
    # position would head there on the stool: the checkpoint's statistics ignore them, so they
    # enter the deployed network as 0.
    tcp, hole = PROPRIO.slice("tcp_pos"), VISION.slice("hole_pos")
    assert ignored_entries(list(DEFAULT_IGNORE_FIELDS)) == DEFAULT_IGNORE
    path = train_method("bc_gsa", steps, tmp_path / "gsa.pt", tiny_config(preprocess=WORLD))
    recorded = read_checkpoint(path)["preprocessing"]["observation_stats"]
    assert torch.isinf(recorded["proprio"]["scale"][tcp]).all()
    for entries in DEFAULT_IGNORE["vision"]:
        assert torch.isinf(recorded["vision"]["scale"][entries]).all()
    td = steps[:3].select(("observation", "vision"), ("observation", "proprio")).clone()
    moved = td.clone()
    moved["observation", "vision"][:, hole] += 0.05
    moved["observation", "proprio"][:, tcp] += 0.05
    norm = list(load_policy(path).env_transform)[-1]
    for m in ("vision", "proprio"):
        torch.testing.assert_close(norm(moved.clone())["observation", m], norm(td.clone())["observation", m])
    # the same run without ignore reads them
    reads = train_method("bc_gsa", steps, tmp_path / "reads.pt", tiny_config(preprocess={**WORLD, "ignore": []}))
    norm = list(load_policy(reads).env_transform)[-1]
    assert not torch.allclose(norm(moved.clone())["observation", "vision"], norm(td.clone())["observation", "vision"])
