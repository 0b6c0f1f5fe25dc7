"""Every method of the tables trains on a tiny dataset, deploys as it was trained and acts in the cell."""

import dataclasses

import pytest
import torch

from torchrl_test.data import window_replay_buffer
from torchrl_test.evaluation import evaluate_policy, initial_state_list, make_eval_env
from torchrl_test.methods import (
    LEARNED_METHODS,
    METHODS,
    data_transform,
    load_policy,
    read_checkpoint,
    train_method,
)
from torchrl_test.transforms import (
    DEFAULT_IGNORE_FIELDS,
    DEFAULT_SQUASH_FIELDS,
    DatasetNorm,
    HoleFrame,
)

#: The reproduction's preprocessing (recipes/config/training.yaml).
PREPROCESS = {"frame": "skill", "squash": dict(DEFAULT_SQUASH_FIELDS), "ignore": list(DEFAULT_IGNORE_FIELDS)}


@pytest.mark.parametrize("method", LEARNED_METHODS)
def test_method_trains_and_acts_in_the_cell(method, steps, tiny_config, tmp_path):
    path = train_method(method, steps, tmp_path / f"{method}.pt", tiny_config(num_batches=3, preprocess=PREPROCESS),
                        seed=0)
    ckpt = read_checkpoint(path)
    assert ckpt["method"] == method and ckpt["train"]["num_batches"] == 3
    assert ("tactile" in ckpt["layout"]) == (method != "test_wo_tepo")
    plain = make_eval_env("square_table", seed=0)
    policy = load_policy(path, env=plain)  # the cell's layout is the checkpoint's
    plain.close()
    env = make_eval_env("square_table", transform=policy.env_transform, seed=0)
    rollout = env.rollout(4, policy)
    env.close()
    assert rollout.shape[0] == 4 and torch.isfinite(rollout["action"]).all()
    states = initial_state_list("square_table", 1, seed=0)
    eps = evaluate_policy(policy, "square_table", states, max_steps=3, progress=False)
    assert eps[0]["episode_steps"] <= 3


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_deploys_the_network_and_the_preprocessing_it_trained_with(method, steps, tiny_config, tmp_path):
    spec = METHODS[method]
    config = tiny_config(num_batches=2, preprocess=PREPROCESS)
    if not spec.learned:
        assert spec.build is None and method not in LEARNED_METHODS
        with pytest.raises(ValueError, match="not trained"):
            train_method(method, steps, tmp_path / "x.pt", config)
        assert not (tmp_path / "x.pt").exists()
        return
    built = {}

    def build(*args):  # the spec's own builder, keeping the network it trains
        net, actor, loss = spec.build(*args)
        built.update(net=net, actor=actor)
        return net, actor, loss

    path = train_method(dataclasses.replace(spec, build=build), steps, tmp_path / f"{method}.pt", config, seed=0)
    ckpt = read_checkpoint(path)
    assert ckpt["method"] == method and ckpt["train"]["num_batches"] == 2
    policy = load_policy(path)
    frame, norm = list(policy.env_transform)
    assert isinstance(frame, HoleFrame) and isinstance(norm, DatasetNorm)
    assert frame.frame == spec.frame("skill") and norm.standardize_actions
    assert norm.modalities == spec.modalities(["proprio", "vision", "tactile"])
    for key, value in policy_kwargs(spec).items():
        assert getattr(policy, key) == value, key

    # The same raw windows, through the training samples' transform and through the policy's env
    # transform, give the same observations and actions ...
    transform, _ = data_transform(method, steps, PREPROCESS)
    raw = window_replay_buffer(steps, 5, 8)
    raw.set_rng(torch.Generator().manual_seed(0))
    windows = raw.sample()
    trained = transform(windows.clone())
    deployed = policy.env_transform(windows.clone())
    for m in norm.modalities:
        torch.testing.assert_close(deployed["observation", m], trained["observation", m], rtol=0, atol=0)
    torch.testing.assert_close(deployed["action"], trained["action"], rtol=0, atol=0)
    # ... and the loaded actor acts on them as the network that was trained.
    net = built["net"]
    fresh, _, _ = spec.build(transform(steps[:2].clone()), ckpt["build"], ckpt["context_length"], 0, {})
    assert any(not torch.equal(v, fresh.state_dict()[k]) for k, v in net.state_dict().items()
               if v.is_floating_point()), "the network did not train"
    net.eval()
    with torch.no_grad():
        expected = built["actor"](trained.clone())["action"]
        got = policy.actor(trained.clone())["action"]
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def policy_kwargs(spec) -> dict:
    """The policy arguments a spec deploys with, as :class:`HierarchicalPolicy` attributes."""
    return {"skill_source": "stm" if spec.skill_transitions else "chain", "condition_on_skill": spec.skill_conditioned}
