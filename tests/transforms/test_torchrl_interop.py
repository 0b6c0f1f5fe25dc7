"""Regression tests of issue 34 for the transforms: TorchRL's own samplers, the generator's state,
single-task (skill-free) data and foreign key names."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import Compose

from torchrl_test import skills
from torchrl_test.data.samplers import ContextWindowSampler
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.skills import goal_reward
from torchrl_test.transforms import GoalConditionedReward, HindsightRelabel, suffix_sum

R_PENALTY, ALPHA, TOL = 0.1, 5.0, 0.2


def l2(s, g, z):
    return (s - g).norm(dim=-1)


def foreign_steps(n=120, segment_length=12, seed=0):
    """A single-task dataset in someone else's key names: no skill, no timestep, no episode."""
    gen = torch.Generator().manual_seed(seed)
    achieved = torch.randn(n, 3, generator=gen).cumsum(0) * 0.05
    return TensorDict(
        {
            "segment_id": torch.arange(n) // segment_length,
            "obs": torch.randn(n, 5, generator=gen),
            "act": torch.randn(n, 2, generator=gen),
            "goal_pos": torch.randn(n, 3, generator=gen),
            ("observation", "position"): achieved,
            "desired_goal": torch.randn(n, 3, generator=gen),
            "next": {"achieved_goal": achieved + 0.01, "reward": torch.zeros(n, 1)},
        },
        batch_size=[n],
    )


def foreign_relabel(seed=0, **kwargs):
    return HindsightRelabel(
        "future", 1.0, seed=seed, skill_key=None, segment_key="segment_id", goal_key="desired_goal",
        achieved_key=("next", "achieved_goal"), return_to_go_key="rtg", timestep_key=None, episode_key=None,
        r_penalty=R_PENALTY, alpha=ALPHA, tolerance=TOL, **kwargs,
    )  # fmt: skip


def slice_buffer(data, traj_key, seed=0, batch_size=64, **sampler_kwargs):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]),
        sampler=SliceSampler(slice_len=8, traj_key=traj_key, **sampler_kwargs),
        batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
    )
    rb.extend(data)
    return rb


def check_slices(batch, starts, lengths, goal_key="goal", achieved_key=("next", "state", "achieved"),
                 rtg_key="return_to_go", real=None):
    """Every slice: one goal drawn from its own achieved states, rewards of the formula, reward-to-go
    summed to the slice's end; padded steps (``real`` False) get zero reward and reward-to-go."""
    reward = batch["next", "reward"].squeeze(-1)
    rtg = batch[rtg_key].squeeze(-1)
    for s, n in zip(starts.tolist(), lengths.tolist(), strict=True):
        rows = slice(s, s + n)
        goal, achieved = batch[goal_key][rows], batch[achieved_key][rows]
        assert (goal == goal[:1]).all()
        assert (achieved == goal[0]).all(-1).any()  # from the slice's own achieved states
        d = (achieved - goal).norm(dim=-1)
        torch.testing.assert_close(reward[rows], -R_PENALTY - d + ALPHA * (d <= TOL))
        torch.testing.assert_close(rtg[rows], suffix_sum(reward[rows], 0))
    if real is not None:
        assert (reward[~real] == 0).all() and (rtg[~real] == 0).all()


def test_slice_sampler_flat_batch_keeps_every_step():
    """TorchRL's SliceSampler: a flat [64] batch of 8 slices of 8 steps, all of them real."""
    data = synthetic_trajectories(num_episodes=4, seed=0)
    rb = slice_buffer(data, "segment")
    rb.append_transform(HindsightRelabel("future", 1.0, seed=0, slice_len=8, distance_fn=l2, r_penalty=R_PENALTY, alpha=ALPHA,
                                         tolerance=TOL))
    batch = rb.sample()
    assert batch.shape == (64,)
    assert batch["mask"].all()  # before: 56 of 64 steps were masked out
    assert (batch["next", "reward"] != 0).all() and (batch["return_to_go"] != 0).all()
    check_slices(batch, torch.arange(0, 64, 8), torch.full((8,), 8))


def test_flat_batch_relabels_as_its_slices():
    """The flat batch is relabeled exactly as its [num_slices, slice_len] reshape (same draws)."""
    data = synthetic_trajectories(num_episodes=4, seed=1)
    batch = slice_buffer(data, "segment", seed=1).sample()
    flat = HindsightRelabel("uniform", 0.5, seed=3, relabeled_key="relabeled")(batch.clone())
    windows = HindsightRelabel("uniform", 0.5, seed=3, relabeled_key="relabeled")(batch.clone().reshape(8, 8))
    assert (flat.reshape(8, 8) == windows).all()


def test_flat_batch_with_slice_len_only():
    """Without the sampler's index and end markers, slice_len= gives the structure (the [B*T] reshape)."""
    data = synthetic_trajectories(num_episodes=4, seed=2)
    batch = slice_buffer(data, "segment", seed=2).sample().exclude("index", ("next", "truncated"))
    with pytest.raises(ValueError, match=r"without its slice structure.*slice_len="):
        HindsightRelabel(seed=0)(batch.clone())
    flat = HindsightRelabel("future", 1.0, seed=0, slice_len=8)(batch.clone())
    windows = HindsightRelabel("future", 1.0, seed=0)(batch.clone().reshape(8, 8))
    assert (flat.reshape(8, 8) == windows).all()
    with pytest.raises(ValueError, match="slice_len=5"):
        HindsightRelabel(seed=0, slice_len=5)(batch.clone())


def test_slice_sampler_pad_output_collector_mask():
    """SliceSampler(pad_output=True) pads short slices and writes ("collector", "mask"): padding is ignored."""
    data = synthetic_trajectories(num_episodes=4, seed=3)
    rb = slice_buffer(data, "segment", seed=3, strict_length=False, pad_output=True)
    t = HindsightRelabel("final", 1.0, seed=0, distance_fn=l2, r_penalty=R_PENALTY, alpha=ALPHA, tolerance=TOL)
    batch = t(rb.sample())  # the sample carries the sampler's info
    real = batch["collector", "mask"]
    assert not real.all()  # some slices are short
    lengths = real.view(8, 8).sum(-1)
    check_slices(batch, torch.arange(0, 64, 8), lengths, real=real)
    # "final": the last real step of each slice reaches its goal
    last = torch.arange(0, 64, 8) + lengths - 1
    torch.testing.assert_close(batch["next", "reward"][last].squeeze(-1), torch.full((8,), ALPHA - R_PENALTY))


def test_buffer_transform_needs_the_slice_len():
    """On the buffer the transform runs before the sampler's info (index, slice ends) is attached:
    without slice_len= the flat batch is refused, with a message that says what to pass."""
    rb = slice_buffer(synthetic_trajectories(num_episodes=4, seed=0), "segment")
    rb.append_transform(HindsightRelabel(seed=0))
    with pytest.raises(ValueError, match=r"not marked.*slice_len=<the SliceSampler's slice_len>"):
        rb.sample()


def test_buffer_transform_num_slices():
    data = synthetic_trajectories(num_episodes=4, seed=7)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]),
                                sampler=SliceSampler(num_slices=4, traj_key="segment"), batch_size=24)
    rb.extend(data)
    rb.append_transform(HindsightRelabel("future", 1.0, seed=0, slice_len=6, distance_fn=l2, r_penalty=R_PENALTY,
                                         alpha=ALPHA, tolerance=TOL))
    batch = rb.sample()
    assert batch.shape == (24,) and batch["mask"].all()
    check_slices(batch, torch.arange(0, 24, 6), torch.full((4,), 6))


def test_slice_sampler_variable_length_slices():
    """strict_length=False without padding: slices of several lengths laid end to end, cut at the
    sampler's ("next", "truncated") marks."""
    data = synthetic_trajectories(num_episodes=4, seed=4)
    batch = slice_buffer(data, "segment", seed=4, strict_length=False).sample()
    ends = batch["next", "truncated"].view(-1).nonzero().squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    assert (ends - starts + 1).unique().numel() > 1  # slices of several lengths
    out = HindsightRelabel("future", 1.0, seed=0, distance_fn=l2, r_penalty=R_PENALTY, alpha=ALPHA,
                           tolerance=TOL)(batch.clone())
    assert out["mask"].all()
    check_slices(out, starts, ends - starts + 1)


def test_collector_mask_on_windows():
    """A [B, T] batch with TorchRL's ("collector", "mask") (padding at the right) uses that mask."""
    data = synthetic_trajectories(num_episodes=4, seed=5)
    batch = slice_buffer(data, "segment", seed=5, strict_length=False, pad_output=True).sample().reshape(8, 8)
    out = HindsightRelabel("future", 1.0, seed=0, r_penalty=R_PENALTY, alpha=ALPHA)(batch.clone())
    mask = batch["collector", "mask"]
    reward = out["next", "reward"].squeeze(-1)
    assert (reward[~mask] == 0).all() and (reward[mask] != 0).all()
    torch.testing.assert_close(out["return_to_go"].squeeze(-1), suffix_sum(reward, 1) * mask)


def test_context_windows_keep_their_mask_key():
    """ContextWindowSampler's [B, H] windows (mask "mask", left padding) are relabeled as before."""
    data = synthetic_trajectories(num_episodes=3, seed=6)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=ContextWindowSampler(5),
                                batch_size=40, generator=torch.Generator().manual_seed(0))
    rb.extend(data)
    batch = rb.sample()
    out = HindsightRelabel("future", 1.0, seed=0, r_penalty=R_PENALTY, alpha=ALPHA)(batch.clone())
    mask = batch["mask"]
    assert not mask.all()
    reward = out["next", "reward"].squeeze(-1)
    assert (reward[~mask] == 0).all()
    torch.testing.assert_close(out["return_to_go"].squeeze(-1), suffix_sum(reward, 1) * mask)


# -- the generator's state --------------------------------------------------------------------


@pytest.mark.parametrize("strategy", ["future", "uniform"])
def test_state_dict_carries_the_generator(strategy):
    data = synthetic_trajectories(num_episodes=3, seed=0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=ContextWindowSampler(4),
                                batch_size=32, generator=torch.Generator().manual_seed(0))
    rb.extend(data)
    batches = [rb.sample() for _ in range(4)]
    t = HindsightRelabel(strategy, 0.5, seed=0)
    t(batches[0].clone())  # advance the generator
    state = t.state_dict()
    assert "_extra_state" in state
    first = [t(b.clone()) for b in batches[1:]]
    t.load_state_dict(state)
    again = [t(b.clone()) for b in batches[1:]]
    for a, b in zip(first, again, strict=True):
        assert (a == b).all()
    # a fresh transform (another seed, or none) resumes from the saved state too
    for fresh in (HindsightRelabel(strategy, 0.5, seed=123), HindsightRelabel(strategy, 0.5)):
        fresh.load_state_dict(state)
        for a, b in zip(first, [fresh(b.clone()) for b in batches[1:]], strict=True):
            assert (a == b).all()


def test_state_dict_through_compose():
    t = Compose(HindsightRelabel("uniform", 1.0, seed=0))
    state = t.state_dict()
    other = Compose(HindsightRelabel("uniform", 1.0, seed=9))
    other.load_state_dict(state)
    assert torch.equal(other[0].generator.get_state(), t[0].generator.get_state())
    assert HindsightRelabel().state_dict()["_extra_state"] == {"generator": None}


# -- single task, foreign keys ----------------------------------------------------------------


def test_foreign_keys_slice_sampler_relabel():
    """The documented single-task path: foreign keys, no skill entry, TorchRL's SliceSampler."""
    data = foreign_steps()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]),
                                sampler=SliceSampler(slice_len=8, traj_key="segment_id"), batch_size=64)
    rb.extend(data)
    rb.append_transform(foreign_relabel(slice_len=8))
    batch = rb.sample()
    assert batch.shape == (64,) and batch["mask"].all()
    check_slices(batch, torch.arange(0, 64, 8), torch.full((8,), 8), goal_key="desired_goal",
                 achieved_key=("next", "achieved_goal"), rtg_key="rtg")
    assert "skill" not in batch.keys()
    assert (rb.storage[:]["desired_goal"] == data["desired_goal"]).all()  # storage untouched


def test_foreign_keys_observation_position_and_collector_traj_ids():
    """Trajectories under ("collector", "traj_ids") (as collectors write them), goals read from a
    nested observation, a two-argument distance."""
    data = foreign_steps()
    data["collector", "traj_ids"] = data["segment_id"]
    t = HindsightRelabel(
        "final", 1.0, seed=0, distance_fn=lambda s, g: (s - g).abs().sum(-1), segment_key=("collector", "traj_ids"),
        goal_key="goal_pos", achieved_key=("observation", "position"), timestep_key=None, episode_key=None,
    )  # fmt: skip
    assert not t.needs_skill and "skill" not in t.in_keys
    rb = slice_buffer(data, ("collector", "traj_ids"))
    batch = t(rb.sample())  # called on the sample: its index and slice ends give the slices
    slices = batch.reshape(8, 8)
    torch.testing.assert_close(slices["goal_pos"][:, 0], slices["observation", "position"][:, -1])
    assert (slices["next", "reward"][:, -1] == skills.ALPHA - skills.R_PENALTY).all()  # the cell's defaults


def test_relabel_names_the_single_task_path():
    data = foreign_steps()
    window = data[:8].unsqueeze(0)
    t = HindsightRelabel(segment_key="segment_id", goal_key="desired_goal", achieved_key=("next", "achieved_goal"),
                         distance_fn=l2)
    with pytest.raises(KeyError, match=r"skill_key=None.*distance_fn="):
        t(window.clone())
    cell_default = HindsightRelabel(relabel_ratio=1.0, segment_key="segment_id", goal_key="desired_goal",
                                    achieved_key=("next", "achieved_goal"), skill_key=None)
    out = cell_default(window.clone())  # skill-free: Euclidean default
    d = (out["next", "achieved_goal"] - out["desired_goal"]).norm(dim=-1)
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), -skills.R_PENALTY - d + skills.ALPHA * (d <= 0.1))
    with pytest.raises(ValueError, match=r"16.*distance_fn=.*skill_key=None"):
        HindsightRelabel(segment_key="segment_id", goal_key="desired_goal", achieved_key=("next", "achieved_goal"))(
            window.clone().set("skill", torch.zeros(1, 8, dtype=torch.long)))


def test_goal_reward_single_task_keys():
    data = foreign_steps(n=10)
    t = GoalConditionedReward(R_PENALTY, ALPHA, TOL, skill_key=None, achieved_key=("observation", "position"),
                              goal_key="goal_pos", reward_key="r")
    assert t.in_keys == [("observation", "position"), "goal_pos"]
    out = t(data.clone())
    expected = goal_reward(data["observation", "position"], data["goal_pos"], None, r_penalty=R_PENALTY, alpha=ALPHA,
                           tolerance=TOL, distance_fn=l2)
    torch.testing.assert_close(out["r"].squeeze(-1), expected)
    # a distance of (achieved, goal) needs no skill either, whatever skill_key says
    two_args = GoalConditionedReward(distance_fn=lambda s, g: (s - g).norm(dim=-1), achieved_key=("next", "achieved_goal"),
                                     goal_key="desired_goal")
    assert "skill" not in two_args.in_keys
    assert two_args(data.clone())["next", "reward"].shape == (10, 1)


def test_goal_reward_errors_name_the_single_task_path():
    data = foreign_steps(n=10)
    with pytest.raises(KeyError, match=r"skill_key=None.*distance_fn="):
        GoalConditionedReward(distance_fn=l2, achieved_key=("next", "achieved_goal"), goal_key="desired_goal")(data)
    data["skill"] = torch.zeros(10, dtype=torch.long)
    with pytest.raises(ValueError, match=r"16 entries.*distance_fn=.*skill_key=None"):
        GoalConditionedReward(achieved_key=("next", "achieved_goal"), goal_key="desired_goal")(data)


def test_replay_buffer_state_dict_resumes_the_relabeling():
    """The buffer's state_dict carries the transform's generator: a resumed buffer relabels as the
    uninterrupted one."""
    data = synthetic_trajectories(num_episodes=3, seed=0)
    rb = slice_buffer(data, "segment", batch_size=32)
    rb.append_transform(HindsightRelabel("uniform", 0.5, seed=0, slice_len=8, relabeled_key="relabeled"))
    rb.sample()
    state = rb.state_dict()
    assert any(key.endswith("_extra_state") for key in state["_transforms"])
    torch.manual_seed(1)
    first = [rb.sample() for _ in range(3)]
    resumed = slice_buffer(data, "segment", batch_size=32)
    resumed.append_transform(HindsightRelabel("uniform", 0.5, seed=99, slice_len=8, relabeled_key="relabeled"))
    resumed.load_state_dict(state)
    torch.manual_seed(1)
    for a, b in zip(first, [resumed.sample() for _ in range(3)], strict=True):
        assert (a == b).all()
