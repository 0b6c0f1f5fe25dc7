"""train_method, the one training path: seeds, its configuration, its windows, its evaluation hook."""

import dataclasses

import pytest
import torch
from torchrl.envs.transforms import Compose

from torchrl_test.data import window_replay_buffer
from torchrl_test.methods import (
    CONFIG_SECTIONS,
    METHODS,
    check_config,
    data_transform,
    get_method,
    load_policy,
    read_checkpoint,
    target_return_of,
    train_method,
    window_buffer,
)
from torchrl_test.modules import HierarchicalPolicy
from torchrl_test.trainers import make_logger
from torchrl_test.trainers.distributed import DistributedContext
from torchrl_test.transforms import DatasetNorm, HoleFrame

H, B = 5, 4


def state_bytes(path) -> dict:
    """The checkpoint's weights as raw bytes, with their dtypes and shapes."""
    return {k: (v.dtype, tuple(v.shape), v.numpy().tobytes()) for k, v in read_checkpoint(path)["state_dict"].items()}


@pytest.mark.parametrize("method", ["lstm_gmm", "test"])
def test_same_seed_same_weights_another_seed_other_weights(method, steps, tiny_config, tmp_path):
    config = tiny_config(num_batches=3)  # the TEST variants train with dropout and modality dropout
    a, b, other = (train_method(method, steps, tmp_path / f"{name}.pt", config, seed=seed)
                   for name, seed in (("a", 1), ("b", 1), ("other", 2)))
    assert state_bytes(a) == state_bytes(b)
    assert read_checkpoint(a)["train"]["final"] == read_checkpoint(b)["train"]["final"]  # same batches
    first, second = state_bytes(a), state_bytes(other)
    assert first.keys() == second.keys()
    assert any(first[k] != second[k] for k in first)


def test_a_replay_buffer_trains_as_its_steps(steps, tiny_config, tmp_path):
    config = tiny_config(num_batches=2)
    flat = train_method("lstm_gmm", steps, tmp_path / "flat.pt", config)
    buffered = train_method("lstm_gmm", window_replay_buffer(steps, 3, 2), tmp_path / "rb.pt", config)
    assert state_bytes(flat) == state_bytes(buffered)
    with pytest.raises(ValueError, match=r"flat \[N\] steps"):
        train_method("lstm_gmm", steps[:180].reshape(2, 90), tmp_path / "x.pt", config)


def _merged(config: dict, override: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    for section, fields in override.items():
        out[section] = {**out.get(section, {}), **fields}
    return out


@pytest.mark.parametrize("override, error, match", [
    ({"data": {"batch_size": 0}}, ValueError, r"data\.batch_size must be a positive integer, got 0"),
    ({"data": {"batch_size": True}}, ValueError, r"data\.batch_size must be a positive integer, got True"),
    ({"data": {"context_length": 0}}, ValueError, r"data\.context_length must be a positive integer"),
    ({"train": {"num_batches": 0}}, ValueError, r"train\.num_batches must be a positive integer, got 0"),
    ({"training": {"num_batches": 2}}, KeyError, r"unknown training config sections \['training'\]"),
    ({"optim": {"learning_rate": 1e-3}}, KeyError, r"unknown optim fields \['learning_rate'\]"),
    ({"preprocess": {"frames": "hole"}}, KeyError, r"unknown preprocess fields \['frames'\]"),
    ({"preprocess": {"frame": "tool"}}, ValueError, "frame must be one of"),
    ({"preprocess": {"ignore": ["tcp_pos", "hole_xyz"]}}, KeyError, "unknown observation field 'hole_xyz'"),
    ({"preprocess": {"squash": {"tip_xyz": 0.01}}}, KeyError, "unknown observation field 'tip_xyz'"),
    ({"preprocess": {"squash": {"tip_offset": 0}}}, ValueError, "squash scale of 'tip_offset' must be a number > 0"),
])
def test_bad_configuration_names_the_field_before_any_training(override, error, match, steps, tiny_config, tmp_path):
    def never(*args):
        raise AssertionError("the network was built")

    spec = dataclasses.replace(METHODS["lstm_gmm"], build=never)
    config = _merged(tiny_config(), override)
    with pytest.raises(error, match=match):
        train_method(spec, steps, tmp_path / "x.pt", config)
    assert not (tmp_path / "x.pt").exists()
    with pytest.raises(AssertionError, match="was built"):  # the configuration it overrides gets that far
        train_method(spec, steps, tmp_path / "x.pt", tiny_config())


def test_check_config_gives_every_section_with_its_defaults():
    cfg = check_config({"data": {"batch_size": 8}, "preprocess": {"frame": "hole"}})
    assert list(cfg) == list(CONFIG_SECTIONS)
    assert cfg["data"] == {**CONFIG_SECTIONS["data"], "batch_size": 8} and cfg["preprocess"] == {"frame": "hole"}
    assert cfg["train"] == {"num_batches": 1000} and cfg["policy"] == {"target_quantile": 0.9}
    with pytest.raises(KeyError, match="unknown preprocess fields"):
        check_config({"preprocess": {"frames": "hole"}})


def test_the_loss_section_reaches_each_methods_objective(steps):
    example = data_transform("test", steps, {})[0](steps[:2].clone())
    for method, beta in (("test", 0.25), ("bc_gsa", 0.25), ("lstm_gmm", 0.0)):  # LSTM+GMM: plain likelihood
        model = {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2}}.get(method, {})
        _, _, loss = get_method(method).build(example, {**model, "modalities": ["proprio", "vision"]}, H, 0,
                                              {"beta": 0.25})
        assert loss.beta == beta, method


def test_the_training_windows_stay_within_episodes_left_padded_with_a_mask(steps):
    transform, _ = data_transform("test", steps, {})
    buffer = window_buffer(steps, transform, {"context_length": H, "batch_size": 64})
    buffer.set_rng(torch.Generator().manual_seed(3))
    batch = buffer.sample()
    assert batch.batch_size == (64, H)
    framed = transform(steps.clone(False))
    for row in batch.unbind(0):
        valid = row["mask"]
        source = row["index"].reshape(H)  # the dataset step of each position
        end = int(source[-1])
        n = int(valid.sum())
        assert bool(valid[-1]) and n == min(H, int(steps["timestep"][end]) + 1)
        assert not valid[: H - n].any() and valid[H - n:].all()  # left padding
        assert (row["episode"] == steps["episode"][end]).all()
        t = int(steps["timestep"][end])
        assert row["timestep"][valid].tolist() == list(range(t - n + 1, t + 1))
        # every step is the sample's transform of the dataset's step; padding repeats the first real one
        assert (source[: H - n] == source[H - n]).all()
        for key in (("observation", "proprio"), ("observation", "tactile"), "action"):
            torch.testing.assert_close(row[key], framed[key][source])
    again = window_buffer(steps, transform, {"context_length": H, "batch_size": 64})
    again.set_rng(torch.Generator().manual_seed(3))
    assert (again.sample() == batch).all()
    with pytest.raises(ValueError, match="flat"):
        window_buffer(steps.reshape(-1, 1), transform, {"context_length": H, "batch_size": 64})


def test_each_rank_samples_the_window_ends_of_its_shard(steps):
    ctx = DistributedContext(rank=1, world_size=3, backend=None)
    buffer = window_buffer(steps, Compose(), {"context_length": H, "batch_size": 32}, ctx=ctx)
    ends = buffer.sample()["index"].reshape(-1, H)[:, -1]
    assert bool((ends % 3 == 1).all())


def test_relabeled_windows_get_their_goals_before_the_methods_transform(steps):
    transform, _ = data_transform("test", steps, {})
    plain = window_buffer(steps, transform, {"context_length": H, "batch_size": 16})
    assert "relabeled" not in plain.sample().keys()
    data = {"context_length": H, "batch_size": 16, "relabel": "future", "relabel_copies": 2}
    buffer = window_buffer(steps, transform, data, seed=0)
    assert [type(t).__name__ for t in buffer.transform] == ["HoleFrame", "DatasetNorm"]
    stored = buffer.storage[:]
    assert len(buffer) == 3 * steps.shape[0] and int(stored["relabeled"].sum()) == 2 * steps.shape[0]
    assert bool(buffer.sample()["relabeled"].any())
    assert "relabeled" not in window_buffer(steps, transform, data, relabel=False).sample().keys()


def test_the_evaluation_hook_sees_the_policy_being_trained(steps, tiny_config, tmp_path):
    # Every eval_interval batches the policy's actor runs on the current weights: its last
    # evaluation (after the last batch) acts as the checkpoint it ends with.
    transform, _ = data_transform("lstm_gmm", steps, {})
    raw = window_replay_buffer(steps, H, B)
    raw.set_rng(torch.Generator().manual_seed(0))
    window = transform(raw.sample())
    actions, policies = [], []

    def evaluate(policy):
        policies.append(policy)

        def run():
            with torch.no_grad():
                actions.append(policy.actor(window.clone())["action"])
            return {"probe": float(actions[-1].abs().mean())}

        return run

    path = train_method("lstm_gmm", steps, tmp_path / "l.pt", tiny_config(num_batches=4),
                        logger=make_logger("csv", tmp_path / "logs", "run"), log_interval=1,
                        evaluate=evaluate, eval_interval=2)
    (policy,) = policies
    assert isinstance(policy, HierarchicalPolicy)
    assert [type(t) for t in policy.env_transform] == [HoleFrame, DatasetNorm]
    assert policy.target_return.tolist() == [0.0] * 5 and policy.hold_return  # LSTM+GMM reads no return
    assert len(actions) == 2 and not torch.equal(actions[0], actions[1])
    with torch.no_grad():
        torch.testing.assert_close(actions[1], load_policy(path).actor(window.clone())["action"], rtol=0, atol=0)
    rows = (tmp_path / "logs" / "run" / "scalars" / "eval" / "probe.csv").read_text().splitlines()
    assert len(rows) == 2


def _segments(returns_by_segment, skills, lengths):
    """Flat steps of consecutive segments with the given skills, lengths and returns (the reward
    all at each segment's last step, so the first step's reward-to-go is the segment's return)."""
    from tensordict import TensorDict

    from torchrl_test.skills import segment_return_to_go

    segment = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    reward = torch.zeros(segment.numel(), 1)
    ends = torch.tensor(lengths).cumsum(0) - 1
    reward[ends, 0] = torch.tensor(returns_by_segment, dtype=torch.float32)
    return TensorDict({"segment": segment, "skill": torch.tensor(skills).repeat_interleave(torch.tensor(lengths)),
                       "return_to_go": segment_return_to_go(reward, segment), "next": {"reward": reward}},
                      [segment.numel()])


def test_the_target_return_is_a_quantile_of_each_skills_segment_returns():
    # pick segments return -10, -4, -6; reach -3, -1; no insert, screw or adjust segment
    steps = _segments([-10.0, -3.0, -4.0, -1.0, -6.0], [0, 1, 0, 1, 0], [3, 2, 4, 1, 2])
    assert target_return_of(steps, 1.0)[:2] == [-4.0, -1.0]
    assert target_return_of(steps, 0.5)[:2] == [-6.0, -2.0]
    assert target_return_of(steps, 0.0)[2:] == [-10.0] * 3  # skills the data never shows: every segment's
    with pytest.raises(ValueError, match="target_quantile"):
        target_return_of(steps, 1.5)
    with pytest.raises(ValueError, match="policy.target_quantile"):
        check_config({"policy": {"target_quantile": -0.1}})
    with pytest.raises(ValueError, match="data.relabel"):
        check_config({"data": {"relabel": "sometimes"}})


def test_filtered_bc_learns_only_the_top_segments_of_each_skill_with_their_context():
    from torchrl_test.methods.training import TARGET_KEY, top_segments

    steps = _segments([-10.0, -3.0, -4.0, -1.0, -6.0, -2.0], [0, 1, 0, 1, 0, 1], [3, 2, 4, 1, 2, 2])
    keep = top_segments(steps, 0.3)  # one of three pick segments (-4), one of three reach segments (-1)
    assert keep.tolist() == [False] * 5 + [True] * 4 + [True] + [False] * 4
    steps["observation"] = torch.arange(steps.shape[0]).float().unsqueeze(-1)
    steps["episode"] = torch.zeros(steps.shape[0], dtype=torch.long)
    steps[TARGET_KEY] = keep
    buffer = window_buffer(steps, Compose(), {"context_length": 3, "batch_size": 64}, target_key=TARGET_KEY)
    batch = buffer.sample()
    assert bool(keep[batch["index"][:, -1]].all())  # every window ends in a kept segment
    assert not bool(keep[batch["index"][batch["mask"]]].all())  # its context reaches the others


def test_relabeled_copies_recompute_reward_and_return_to_go_to_the_segments_end():
    """One relabeled copy of a two-segment episode, checked by hand: the goal of each segment is
    one of its own achieved states, r' = -1 - d(s', g') + 1[d <= 0.1] (the cell's defaults), and
    the reward-to-go sums r' to the segment's end."""
    from tensordict import TensorDict

    from torchrl_test.skills import GOAL_DIM, goal_distance

    n = 5
    achieved = torch.zeros(n, GOAL_DIM)
    achieved[:, 3] = achieved[:, 10] = 1.0  # identity quaternions
    achieved[:, 0] = torch.tensor([0.0, 0.02, 0.04, 0.1, 0.15])  # the tool moves along x (pick: ee distance)
    steps = TensorDict({
        "segment": torch.tensor([0, 0, 0, 1, 1]), "episode": torch.zeros(n, dtype=torch.long),
        "skill": torch.zeros(n, dtype=torch.long), "goal": achieved[[2, 2, 2, 4, 4]],
        "return_to_go": torch.zeros(n, 1), "obs": torch.arange(n).float(),
        "next": {"state": {"achieved": achieved}, "reward": torch.zeros(n, 1)}}, [n])
    buffer = window_buffer(steps, Compose(), {"context_length": 2, "batch_size": 2, "relabel": "uniform",
                                               "relabel_copies": 1}, seed=3)
    copy = buffer.storage[:][n:]
    assert copy["relabeled"].all() and (copy["segment"] >= 2**32).all() and (copy["obs"] == steps["obs"]).all()
    for seg in (0, 1):
        rows = (copy["segment"] - 2**32) == seg
        goal = copy["goal"][rows]
        assert (goal == goal[:1]).all()
        assert any(torch.equal(goal[0], a) for a in achieved[steps["segment"] == seg])  # a state it achieved
        d = goal_distance(achieved[rows], goal, 0)
        reward = -1.0 - d + (d <= 0.1).float()
        torch.testing.assert_close(copy["next", "reward"][rows, 0], reward)
        torch.testing.assert_close(copy["return_to_go"][rows, 0], reward.flip(0).cumsum(0).flip(0))
