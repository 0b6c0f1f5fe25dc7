"""GoalConditionedReward: the TorchRL transform contract (no env, compose, replay buffer, inverse, env)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, RenameTransform, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.skills import goal_reward
from torchrl_test.transforms import GoalConditionedReward


@pytest.fixture(scope="module")
def data():
    return synthetic_trajectories(num_episodes=2, seed=1)


def l2(s, g, z):
    return (s - g).norm(dim=-1)


def test_no_env_matches_the_reward_function(data):
    out = GoalConditionedReward(r_penalty=0.2, alpha=3.0, tolerance=0.05)(data.clone())
    expected = goal_reward(
        data["next", "state", "achieved"], data["goal"], data["skill"], r_penalty=0.2, alpha=3.0, tolerance=0.05
    )
    torch.testing.assert_close(out["next", "reward"], expected.unsqueeze(-1))


def test_reached_key_reproduces_the_stored_rewards(data):
    out = GoalConditionedReward(reached_key=("next", "skill_done"))(data.clone())
    torch.testing.assert_close(out["next", "reward"], data["next", "reward"], atol=1e-5, rtol=0)


def test_other_keys_and_goal_layout():
    td = TensorDict(
        {"pos": torch.tensor([[0.0, 0.0], [1.0, 0.0]]), "target": torch.tensor([[0.0, 0.0], [0.0, 0.0]]), "z": torch.zeros(2, dtype=torch.long)},
        batch_size=[2],
    )
    t = GoalConditionedReward(
        r_penalty=1.0, alpha=10.0, tolerance=0.5, distance_fn=l2, achieved_key="pos", goal_key="target", skill_key="z", reward_key="r"
    )
    assert t(td)["r"].squeeze(-1).tolist() == [9.0, -2.0]


def test_set_keys_and_unknown_key_name(data):
    t = GoalConditionedReward().set_keys(reward_key=("next", "goal_reward"))
    assert ("next", "goal_reward") in t(data.clone()).keys(True)
    with pytest.raises(ValueError, match="unknown key name 'foo_key'"):
        t.set_keys(foo_key="x")


def test_compose_with_rename(data):
    renamed = data.clone()
    renamed.rename_key_(("state", "achieved"), "achieved_now")  # an unrelated key is untouched
    t = Compose(
        RenameTransform([("next", "state", "achieved")], [("next", "s")], create_copy=True),
        GoalConditionedReward(achieved_key=("next", "s"), reward_key="r2"),
    )
    out = t(renamed)
    torch.testing.assert_close(out["r2"], GoalConditionedReward()(data.clone())["next", "reward"])


def test_replay_buffer_writes_rewards_on_extend_and_on_sample(data):
    stored = data.clone()
    stored["next", "reward"].zero_()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(500), batch_size=16, transform=GoalConditionedReward())
    rb.extend(stored)
    expected = GoalConditionedReward()(data.clone())["next", "reward"]
    torch.testing.assert_close(rb.storage[:]["next", "reward"], expected)
    assert (stored["next", "reward"] == 0).all()  # inv works on a copy
    sample = rb.sample()
    torch.testing.assert_close(sample["next", "reward"], expected[sample["index"].squeeze(-1)])


def test_inverse(data):
    t = GoalConditionedReward()
    src = data.clone()
    del src["next", "reward"]
    out = t.inv(src)
    assert ("next", "reward") in out.keys(True) and ("next", "reward") not in src.keys(True)


def test_missing_key_is_named(data):
    td = data.clone()
    del td["goal"]
    with pytest.raises(KeyError, match="'goal'"):
        GoalConditionedReward()(td)


def test_goal_shape_mismatch_names_the_shape(data):
    td = data.clone()
    td.set("goal", torch.zeros(data.shape[0], 3), validated=True)
    with pytest.raises(ValueError, match=r"shape \(\d+, 3\).*\(\d+, 16\)"):
        GoalConditionedReward()(td)


def test_env_rewards_follow_the_formula(point_env):
    env = TransformedEnv(point_env, GoalConditionedReward(r_penalty=0.1, alpha=5.0, tolerance=0.05, distance_fn=l2))
    check_env_specs(env)
    rollout = env.rollout(4, policy=lambda td: td.set("action", torch.tensor([1.0, 0.0])))
    d = (rollout["next", "state", "achieved"] - rollout["goal"]).norm(dim=-1)
    expected = -0.1 - d + 5.0 * (d <= 0.05)
    torch.testing.assert_close(rollout["next", "reward"].squeeze(-1), expected)
    assert rollout["next", "reward"][2].item() == pytest.approx(4.9)  # third step lands on the goal
