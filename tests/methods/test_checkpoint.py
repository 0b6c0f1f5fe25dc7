"""Policy checkpoints: what load_policy refuses, and a list of checkpoints deployed as one ensemble."""


import pytest
import torch

from torchrl_test.data import window_replay_buffer
from torchrl_test.data.dataset import SCHEMA_VERSION
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.evaluation import make_eval_env
from torchrl_test.methods import (
    POLICY_CHECKPOINT_FORMAT,
    LayoutError,
    check_layout,
    data_transform,
    load_policy,
    make_policy,
    read_checkpoint,
    target_return_of,
    train_method,
)
from torchrl_test.methods.checkpoint import POLICY_CHECKPOINT_VERSION
from torchrl_test.modules import ActorEnsemble


@pytest.fixture(scope="module")
def lstm_checkpoint(steps, tmp_path_factory):
    config = {"data": {"context_length": 5, "batch_size": 4}, "train": {"num_batches": 1},
              "models": {"lstm_gmm": {"hidden_size": 16}}}
    return train_method("lstm_gmm", steps, tmp_path_factory.mktemp("ckpt") / "lstm.pt", config)


def test_files_that_are_not_this_releases_policy_checkpoints(lstm_checkpoint, tmp_path):
    with pytest.raises(FileNotFoundError, match="no policy checkpoint"):
        load_policy(tmp_path / "missing.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a policy checkpoint"):
        load_policy(tmp_path / "other.pt")
    (tmp_path / "cut.pt").write_bytes(lstm_checkpoint.read_bytes()[:200])
    with pytest.raises(ValueError, match="cut.pt cannot be read as a policy checkpoint"):
        load_policy(tmp_path / "cut.pt")
    ckpt = read_checkpoint(lstm_checkpoint)
    assert ckpt["format"] == POLICY_CHECKPOINT_FORMAT and ckpt["version"] == POLICY_CHECKPOINT_VERSION == 3
    # version 1 deployed its preprocessing inside the actor: refused, with what to do
    torch.save({**ckpt, "version": 1}, tmp_path / "v1.pt")
    with pytest.raises(LayoutError, match=r"version 1; this release deploys version 3: retrain it"):
        load_policy(tmp_path / "v1.pt")
    torch.save({**ckpt, "method": "dreamer"}, tmp_path / "dreamer.pt")
    with pytest.raises(ValueError, match="unknown method 'dreamer'"):
        read_checkpoint(tmp_path / "dreamer.pt")


def test_checkpoint_of_another_observation_layout(steps, tiny_config, tmp_path):
    other = steps.clone()
    other.set(("observation", "proprio"), other["observation", "proprio"][:, :8].clone())
    with pytest.raises(ValueError, match=r"proprio.*has 8 features per step; the cell's layout has 17.*frame='world'"):
        train_method("lstm_gmm", other, tmp_path / "small.pt", tiny_config())  # the hole frame needs the cell's layout
    path = train_method("lstm_gmm", other, tmp_path / "small.pt", tiny_config(preprocess={"frame": "world"}))
    assert read_checkpoint(path)["layout"]["proprio"] == [8]
    env = make_eval_env("square_table", seed=0)
    with pytest.raises(LayoutError, match=r"'proprio' with shape \[17\] instead of \[8\]"):
        load_policy(path, env=env)
    env.close()
    with pytest.raises(LayoutError, match="'tactile', which the env does not observe"):
        check_layout({"tactile": [2, 4, 9, 7]}, {"proprio": [17]})


def test_checkpoint_of_another_dataset_schema(steps, tiny_config, tmp_path):
    old = train_method("lstm_gmm", steps, tmp_path / "old.pt", tiny_config(), dataset_schema=SCHEMA_VERSION - 1)
    with pytest.raises(LayoutError, match="schema version"):
        load_policy(old)
    ok = train_method("lstm_gmm", steps, tmp_path / "ok.pt", tiny_config(), dataset_schema=SCHEMA_VERSION)
    assert read_checkpoint(ok)["dataset_schema"] == SCHEMA_VERSION
    assert load_policy(ok).context_length == 5


def test_target_return_and_record_keys(lstm_checkpoint, steps, tiny_config, tmp_path):
    ckpt = read_checkpoint(lstm_checkpoint)
    # a behaviour-cloning method reads no return: its R_0 is 0, held
    assert ckpt["target_return"] == [0.0] * 5 and ckpt["return_quantiles"] == {}
    assert load_policy(lstm_checkpoint).hold_return
    assert load_policy(lstm_checkpoint, target_return=3.5).target_return.tolist() == [3.5] * 5
    # a return-conditioned one records R_0 per skill and the quantiles it may be deployed at instead
    path = train_method("test", steps, tmp_path / "t.pt", tiny_config(num_batches=1))
    test = read_checkpoint(path)
    assert test["target_return"] == pytest.approx(target_return_of(steps, 0.9))
    assert sorted(test["return_quantiles"]) == ["0.5", "0.9", "0.99", "1.0"]
    assert load_policy(path, target_quantile=1.0).target_return.tolist() == pytest.approx(target_return_of(steps, 1.0))
    assert not load_policy(path).hold_return and load_policy(path, hold_return=True).hold_return
    with pytest.raises(ValueError, match=r"quantiles \['0.5', '0.9', '0.99', '1.0'\], not 0.7"):
        load_policy(path, target_quantile=0.7)
    with pytest.raises(ValueError, match="not both"):
        load_policy(path, target_quantile=0.5, target_return=1.0)
    assert "hidden" in load_policy(lstm_checkpoint, record_keys=["hidden"]).out_keys
    actor = load_policy(lstm_checkpoint).actor
    with pytest.raises(ValueError, match="finite"):
        make_policy("lstm_gmm", actor, ckpt["preprocessing"], context_length=5, target_return=float("nan"),
                    modalities=list(ckpt["layout"]))


def test_a_list_of_checkpoints_deploys_as_their_ensemble(steps, tiny_config, tmp_path):
    paths = [train_method("test", steps, tmp_path / f"t{s}.pt", tiny_config(num_batches=2), seed=s) for s in (0, 1)]
    singles = [load_policy(p) for p in paths]
    env = make_eval_env("square_table", transform=singles[0].env_transform, seed=0)
    singles = [load_policy(p, env=env) for p in paths]
    ensemble = load_policy(paths, env=env)
    assert isinstance(ensemble.actor, ActorEnsemble) and len(ensemble.actor.actors) == 2
    assert ensemble.target_return.tolist() == pytest.approx(((singles[0].target_return + singles[1].target_return) / 2).tolist())
    # The first step's windows are the same for every policy: the ensemble acts with the mean action.
    td = env.reset()
    actions = [p(td.clone())["action"] for p in singles]
    assert not torch.allclose(actions[0], actions[1])
    torch.testing.assert_close(ensemble(td.clone())["action"], (actions[0] + actions[1]) / 2)
    env.close()
    transform, _ = data_transform("test", steps, {})
    window = transform(window_replay_buffer(steps, 5, 2).sample())  # two windows of the dataset's schema
    logits = [m(window.copy())["skill_logits"] for m in ensemble.actor.actors]
    mixed = torch.stack([x.softmax(-1) for x in logits]).mean(0)
    torch.testing.assert_close(ensemble.actor(window.copy())["skill_logits"].softmax(-1), mixed)
    short = train_method("test", steps, tmp_path / "short.pt", tiny_config(context_length=3))
    with pytest.raises(ValueError, match="context_length"):
        load_policy([paths[0], short])
    with pytest.raises(ValueError, match="non-empty"):
        load_policy([])


def test_an_ensemble_of_checkpoints_trained_on_other_data_is_refused(steps, tiny_config, tmp_path):
    # Their statistics differ: one env transform cannot feed both networks what they trained on.
    same = train_method("lstm_gmm", steps, tmp_path / "same.pt", tiny_config(), seed=1)
    base = train_method("lstm_gmm", steps, tmp_path / "base.pt", tiny_config(), seed=0)
    assert len(load_policy([base, same]).actor.actors) == 2  # the same data, another seed: one ensemble
    other = train_method("lstm_gmm", synthetic_trajectories(6, seed=1), tmp_path / "other.pt", tiny_config())
    with pytest.raises(ValueError, match=r"other\.pt was preprocessed otherwise than .*base\.pt \(frame or statistics\)"):
        load_policy([base, other])
    world = train_method("lstm_gmm", steps, tmp_path / "world.pt", tiny_config(preprocess={"frame": "world"}))
    with pytest.raises(ValueError, match="preprocessed otherwise"):
        load_policy([base, world])
    raw = train_method("lstm_gmm", steps, tmp_path / "raw.pt", tiny_config(preprocess={"standardize_actions": False}))
    with pytest.raises(ValueError, match="preprocessed otherwise"):
        load_policy([base, raw])


def test_weights_that_do_not_fit_their_network_name_the_file(lstm_checkpoint, tmp_path):
    ckpt = torch.load(lstm_checkpoint, weights_only=True)
    name = next(k for k, v in ckpt["state_dict"].items() if v.ndim == 2)
    ckpt["state_dict"][name] = torch.zeros(3, 3)
    torch.save(ckpt, tmp_path / "resized.pt")
    with pytest.raises(ValueError, match=r"resized.pt: its weights do not fit the 'lstm_gmm' network.*size mismatch"):
        load_policy(tmp_path / "resized.pt")
