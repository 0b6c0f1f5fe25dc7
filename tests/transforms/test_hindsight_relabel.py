"""HindsightRelabel: transform contract, properties of the relabeled windows, augmentation, bad input."""

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import CatFrames, Compose, RenameTransform, Reward2GoTransform, TransformedEnv

from torchrl_test.data.samplers import ContextWindowSampler
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs.observations import PROPRIO_DIM
from torchrl_test.skills import goal_reward
from torchrl_test.transforms import STRATEGIES, HindsightRelabel, suffix_sum

R_PENALTY, ALPHA, TOL = 0.1, 5.0, 0.2


def l2(s, g, z):
    return (s - g).norm(dim=-1)


def make_data(lengths, seed, dim=3):
    """Flat data of contiguous segments (two per episode) in a 3-D goal layout with an L2 distance."""
    gen = torch.Generator().manual_seed(seed)
    lengths_t = torch.tensor(lengths)
    n = int(lengths_t.sum())
    segment = torch.repeat_interleave(torch.arange(len(lengths)), lengths_t)
    episode = segment // 2
    first = torch.cat([torch.ones(1, dtype=torch.bool), episode[1:] != episode[:-1]])
    start_of_episode = torch.cummax(torch.where(first, torch.arange(n), 0), 0).values
    achieved = torch.randn(n, dim, generator=gen)
    seg_last = torch.cumsum(lengths_t, 0) - 1
    goal = achieved[seg_last][segment]
    skill = segment % 5
    reward = goal_reward(achieved, goal, skill, r_penalty=R_PENALTY, alpha=ALPHA, tolerance=TOL, distance_fn=l2)
    return TensorDict(
        {
            "segment": segment,
            "episode": episode,
            "timestep": torch.arange(n) - start_of_episode,
            "skill": skill,
            "goal": goal,
            "obs": torch.randn(n, 4, generator=gen),
            "return_to_go": torch.full((n, 1), -99.0),
            "next": {"state": {"achieved": achieved}, "reward": reward.unsqueeze(-1)},
        },
        batch_size=[n],
    )


def relabeler(strategy="future", ratio=1.0, seed=0, **kwargs):
    return HindsightRelabel(
        strategy, ratio, r_penalty=R_PENALTY, alpha=ALPHA, tolerance=TOL, distance_fn=l2, seed=seed, **kwargs
    )


def window_buffer(data, window, num_windows=8, seed=0, **kwargs):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]),
        sampler=ContextWindowSampler(window),
        batch_size=num_windows * window,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )
    rb.extend(data)
    return rb


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 7), min_size=1, max_size=6),
    window=st.integers(1, 7),
    strategy=st.sampled_from(STRATEGIES),
    seed=st.integers(0, 2**16),
)
def test_relabeled_windows_properties(lengths, window, strategy, seed):
    assume(window <= max(lengths))
    data = make_data(lengths, seed)
    rb = window_buffer(data, window, seed=seed)
    before = rb.storage[:].clone()
    batch = relabeler(strategy, 0.5, seed, relabeled_key="relabeled")(rb.sample())
    mask, index = batch["mask"], batch["index"].squeeze(-1)
    achieved = data["next", "state", "achieved"]

    # padding is masked: real steps are exactly the window's steps at or after its segment start
    end = index[:, -1]
    seg_start = torch.searchsorted(data["segment"], data["segment"][end])
    steps_back = torch.arange(window - 1, -1, -1)
    assert torch.equal(mask, end.unsqueeze(-1) - steps_back >= seg_start.unsqueeze(-1))
    assert torch.equal(index[mask], (end.unsqueeze(-1) - steps_back)[mask])

    # one goal per window; a relabeled goal is an achieved state of the window's own segment,
    # at or before the window's end: never from another segment, never from its future
    goal = batch["goal"]
    assert (goal == goal[:, -1:]).all()
    drawn = batch["relabeled"][:, 0]
    for b in range(goal.shape[0]):
        if drawn[b]:
            source = (achieved == goal[b, 0]).all(-1).nonzero().squeeze(-1)
            assert source.numel() >= 1
            assert (data["segment"][source] == data["segment"][end[b]]).all()
            assert (source <= end[b]).all() and (source >= seg_start[b]).all()
        else:
            torch.testing.assert_close(goal[b], data["goal"][index[b]])

    # rewards: recomputed for relabeled windows, the bonus exactly where g' is reached
    reward = batch["next", "reward"].squeeze(-1)
    d = l2(batch["next", "state", "achieved"], goal, None)
    bonus = (reward + R_PENALTY + d) / ALPHA
    real_drawn = mask & drawn.unsqueeze(-1)
    torch.testing.assert_close(bonus[real_drawn], (d <= TOL).float()[real_drawn], atol=1e-5, rtol=0)
    kept = mask & ~drawn.unsqueeze(-1)
    torch.testing.assert_close(reward[kept], data["next", "reward"].squeeze(-1)[index][kept])
    assert (reward[~mask] == 0).all()

    # reward-to-go is the suffix sum of the rewards over the real steps
    rtg = batch["return_to_go"].squeeze(-1)
    torch.testing.assert_close(rtg, suffix_sum(torch.where(mask, reward, 0.0), 1) * mask)

    # storage untouched
    assert (rb.storage[:] == before).all()


def test_final_strategy_takes_the_last_real_step():
    data = make_data([5, 6, 4], seed=3)
    batch = relabeler("final")(window_buffer(data, 4).sample())
    torch.testing.assert_close(batch["goal"][:, 0], batch["next", "state", "achieved"][:, -1])
    assert (batch["next", "reward"][:, -1].squeeze(-1) == -R_PENALTY + ALPHA).all()


def _goal_positions(strategy, n=6, rows=3000):
    windows = make_data([n], seed=0).unsqueeze(0).expand(rows, n).clone()
    out = relabeler(strategy, seed=1)(windows)
    match = (out["goal"][:, :1] == windows["next", "state", "achieved"]).all(-1)
    return match.float().argmax(-1)


def test_strategy_distributions():
    assert (_goal_positions("final") == 5).all()
    uniform = torch.bincount(_goal_positions("uniform"), minlength=6) / 3000
    assert (uniform - 1 / 6).abs().max() < 0.04
    future = _goal_positions("future").float().mean()
    assert future > 3.0  # E[position] = 3.4 for "future" of a uniform anchor, 2.5 for uniform


def test_seeded_and_ratio_zero():
    data = make_data([5, 7], seed=0)
    batch = window_buffer(data, 3).sample()
    a = relabeler("uniform", 0.7, seed=5)(batch.clone())
    b = relabeler("uniform", 0.7, seed=5)(batch.clone())
    assert (a == b).all()
    kept = relabeler("uniform", 0.0)(batch.clone())
    torch.testing.assert_close(kept["goal"], batch["goal"])
    mask = batch["mask"].unsqueeze(-1)
    torch.testing.assert_close(kept["next", "reward"], batch["next", "reward"] * mask)


def test_mask_is_rebuilt_when_absent():
    data = make_data([2, 6, 3], seed=0)
    batch = window_buffer(data, 5, num_windows=32).sample()
    mask = batch["mask"].clone()
    del batch["mask"]
    out = relabeler()(batch)
    assert torch.equal(out["mask"], mask)


def test_as_replay_buffer_transform_storage_untouched():
    data = make_data([3, 6, 2, 5], seed=1)
    rb = window_buffer(data, 4, transform=relabeler())
    batch = rb.sample()
    assert (batch["next", "reward"][~batch["mask"]] == 0).all()
    assert (batch["goal"] == batch["goal"][:, -1:]).all()
    assert (rb.storage[:].exclude("index") == data).all()


@pytest.mark.filterwarnings("ignore:The last dimension of the tensordict should be marked")
def test_compose_with_catframes_and_rename():
    data = synthetic_trajectories(num_episodes=2, seed=0)
    t = Compose(
        HindsightRelabel(relabel_ratio=1.0, seed=0),
        CatFrames(N=2, dim=-1, in_keys=[("observation", "proprio")], out_keys=["proprio2"], done_key="skill_done"),
        RenameTransform(["return_to_go"], ["rtg"]),
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(500), sampler=ContextWindowSampler(4), batch_size=32, transform=t
    )
    rb.extend(data)
    batch = rb.sample()
    assert batch["proprio2"].shape == (8, 4, 2 * PROPRIO_DIM) and "return_to_go" not in batch.keys()
    torch.testing.assert_close(batch["rtg"].squeeze(-1), suffix_sum(batch["next", "reward"].squeeze(-1), 1) * batch["mask"])


def test_other_keys_and_layout():
    data = make_data([4, 4, 5], seed=2)
    other = TensorDict(
        {
            "traj": data["segment"],
            "desired": data["goal"],
            "ag": data["next", "state", "achieved"],
            "z": data["skill"],
            "r": data["next", "reward"],
        },
        batch_size=data.batch_size,
    )
    t = relabeler("final").set_keys(
        segment_key="traj", goal_key="desired", achieved_key="ag", skill_key="z", reward_key="r",
        return_to_go_key="R", timestep_key=None,
    )  # fmt: skip
    out = t(other.reshape(-1)[:4].unsqueeze(0))  # one window: the first segment
    torch.testing.assert_close(out["desired"][0, 0], data["next", "state", "achieved"][3])
    assert out["R"].shape == (1, 4, 1)


def test_augment_adds_relabeled_copies():
    data = synthetic_trajectories(num_episodes=2, seed=0)
    n = data.shape[0]
    aug = HindsightRelabel("uniform", mode="augment", num_copies=2, seed=0, relabeled_key="relabeled").augment(data)
    assert aug.shape[0] == 3 * n
    assert (aug[:n].exclude("relabeled") == data).all() and not aug["relabeled"][:n].any()
    assert aug["relabeled"][n:].all()
    for k in (1, 2):
        copy = aug[k * n : (k + 1) * n]
        assert torch.equal(copy["segment"], data["segment"] + k * 2**32)
        torch.testing.assert_close(copy["next", "state", "achieved"], data["next", "state", "achieved"])
        for s in data["segment"].unique():
            rows = data["segment"] == s
            g = copy["goal"][rows]
            assert (g == g[:1]).all()
            assert (copy["next", "state", "achieved"][rows] == g[0]).all(-1).any()  # from its own segment
            torch.testing.assert_close(copy["return_to_go"][rows], suffix_sum(copy["next", "reward"][rows], 0))
    final = HindsightRelabel("final", mode="augment", seed=0).augment(data)
    torch.testing.assert_close(final["goal"][n:], data["goal"], atol=1e-6, rtol=0)


def test_augment_in_a_replay_buffer_with_reward2go():
    data = synthetic_trajectories(num_episodes=2, seed=0)
    n = data.shape[0]
    t = Compose(
        Reward2GoTransform(in_keys=[("next", "reward")], out_keys=["return_to_go"], done_key="skill_done"),
        HindsightRelabel(mode="augment", num_copies=1, seed=0),
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(500), sampler=ContextWindowSampler(3), batch_size=48, transform=t)
    rb.extend(data)
    stored = rb.storage[:]
    own = HindsightRelabel(mode="augment", num_copies=1, seed=0).augment(data)
    assert len(rb) == 2 * n
    torch.testing.assert_close(stored["return_to_go"][n:], own["return_to_go"][n:])
    batch = rb.sample()  # forward is a no-op in augment mode; windows never mix originals and copies
    seg = batch["segment"]
    assert ((seg == seg[:, -1:]) | ~batch["mask"]).all()


def test_inverse_per_mode():
    data = make_data([3, 4], seed=0)
    assert relabeler().inv(data).shape == data.shape
    augment = relabeler(mode="augment", num_copies=3)
    assert augment.inv(data).shape[0] == 4 * data.shape[0]
    window = data[:3].unsqueeze(0)
    assert (augment(window.clone()) == window).all()


def test_env_is_refused(point_env):
    with pytest.raises(ValueError, match="cannot be appended to an env"):
        TransformedEnv(point_env, HindsightRelabel())


def test_bad_input():
    data = make_data([3, 4], seed=0)
    window = data[:3].unsqueeze(0)
    with pytest.raises(KeyError, match="'segment'"):
        relabeler()(window.exclude("segment"))
    with pytest.raises(ValueError, match=r"shape \(1, 3, 2\).*\(1, 3, 3\)"):
        relabeler()(window.clone().set("goal", torch.zeros(1, 3, 2), validated=True))
    with pytest.raises(ValueError, match="spans several segments"):
        relabeler()(data[1:5].unsqueeze(0).set("mask", torch.ones(1, 4, dtype=torch.bool)))
    with pytest.raises(ValueError, match="time dimension"):
        relabeler()(data[0])
    with pytest.raises(ValueError, match="unknown strategy 'episode'"):
        HindsightRelabel("episode")
    with pytest.raises(ValueError, match="relabel_ratio"):
        HindsightRelabel(relabel_ratio=1.5)
    with pytest.raises(ValueError, match="flat"):
        relabeler(mode="augment").augment(window)
