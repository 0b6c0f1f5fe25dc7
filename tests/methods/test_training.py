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
    data = {"context_length": H, "batch_size": 16, "relabel": "future", "relabel_ratio": 1.0}
    buffer = window_buffer(steps, transform, data, seed=0)
    assert [type(t).__name__ for t in buffer.transform] == ["HindsightRelabel", "HoleFrame", "DatasetNorm"]
    assert bool(buffer.sample()["relabeled"].any())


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
    assert policy.target_return == pytest.approx(target_return_of(steps, CONFIG_SECTIONS["policy"]["target_quantile"]))
    assert len(actions) == 2 and not torch.equal(actions[0], actions[1])
    with torch.no_grad():
        torch.testing.assert_close(actions[1], load_policy(path).actor(window.clone())["action"], rtol=0, atol=0)
    rows = (tmp_path / "logs" / "run" / "scalars" / "eval" / "probe.csv").read_text().splitlines()
    assert len(rows) == 2
