"""ContextWindowSampler and as_windows: [B, H] windows ending at t', left padding, epochs, errors."""

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ReplayBuffer,
    SliceSampler,
    TensorDictReplayBuffer,
)

from torchrl_test.data import ContextWindowSampler, as_windows
from torchrl_test.data.synthetic import synthetic_trajectories


def flat_data(lengths, per_episode=2):
    """Contiguous segments, ``per_episode`` of them per episode, with a step counter as observation."""
    lengths_t = torch.tensor(lengths)
    n = int(lengths_t.sum())
    segment = torch.repeat_interleave(torch.arange(len(lengths)), lengths_t)
    episode = segment // per_episode
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[:-1, 0] = episode[1:] != episode[:-1]
    done[-1] = True
    return TensorDict(
        {"segment": segment, "episode": episode, "step": torch.arange(n), "next": {"done": done}}, batch_size=[n]
    )


def buffer(data, sampler, num_windows=8, seed=0, cls=TensorDictReplayBuffer, storage=None):
    rb = cls(
        storage=storage or LazyTensorStorage(data.shape[0]),
        sampler=sampler,
        batch_size=num_windows * sampler.window,
        generator=torch.Generator().manual_seed(seed),
    )
    rb.extend(data)
    return rb


@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(1, 9), min_size=1, max_size=6), window=st.integers(1, 9), seed=st.integers(0, 999))
def test_windows_end_at_t_and_are_left_padded(lengths, window, seed):
    assume(window <= max(lengths))
    data = flat_data(lengths)
    batch = buffer(data, ContextWindowSampler(window), seed=seed).sample()
    assert batch.batch_size == (8, window)
    step, mask = batch["step"], batch["mask"]
    end = step[:, -1]
    start = torch.searchsorted(data["segment"], data["segment"][end])
    back = torch.arange(window - 1, -1, -1)
    # real steps: the H steps ending at t', cut at the segment start; padding repeats the first real step
    assert torch.equal(mask, end.unsqueeze(-1) - back >= start.unsqueeze(-1))
    assert torch.equal(step, torch.maximum(end.unsqueeze(-1) - back, start.unsqueeze(-1)))
    assert (batch["segment"] == batch["segment"][:, -1:]).all()


def test_every_step_is_a_window_end():
    data = flat_data([3, 1, 5, 2])
    batch = buffer(data, ContextWindowSampler(2), num_windows=400).sample()
    counts = torch.bincount(batch["step"][:, -1], minlength=data.shape[0])
    assert (counts > 0).all() and counts.max() < 3 * counts.float().mean()


def test_episode_windows_cross_segments_not_episodes():
    data = flat_data([2, 3, 2, 4], per_episode=2)
    batch = buffer(data, ContextWindowSampler(5, traj_key="episode"), num_windows=200).sample()
    mask = batch["mask"]
    episode = batch["episode"]
    assert ((episode == episode[:, -1:]) | ~mask).all()
    assert ((batch["segment"] != batch["segment"][:, -1:]) & mask).any()
    by_end = buffer(data, ContextWindowSampler(5, end_key=("next", "done")), num_windows=200).sample()
    assert ((by_end["episode"] == by_end["episode"][:, -1:]) | ~by_end["mask"]).all()


def test_epochs_without_replacement():
    data = flat_data([3, 4, 2, 5])
    rb = buffer(data, ContextWindowSampler(3, without_replacement=True), num_windows=4)
    ends = torch.cat([b["step"][:, -1] for b in rb])  # one epoch, last batch short
    assert torch.equal(ends.sort().values, torch.arange(data.shape[0]))
    ends2 = torch.cat([b["step"][:, -1] for b in rb])  # a second epoch, another order
    assert torch.equal(ends2.sort().values, ends.sort().values) and not torch.equal(ends, ends2)
    drop = buffer(data, ContextWindowSampler(3, without_replacement=True, drop_last=True), num_windows=4)
    sizes = [b.shape[0] for b in drop]
    assert sizes == [4, 4, 4]


def test_seeded_and_memmap_storage(tmp_path):
    data = synthetic_trajectories(num_episodes=2, seed=0)
    a = buffer(data, ContextWindowSampler(4), seed=3, storage=LazyMemmapStorage(200, scratch_dir=tmp_path)).sample()
    b = buffer(data, ContextWindowSampler(4), seed=3).sample()
    assert torch.equal(a["timestep"], b["timestep"]) and torch.equal(a["return_to_go"], b["return_to_go"])
    assert a["observation", "tactile"].shape == (8, 4, 2, 4, 9, 7)


def test_circular_storage_windows_stay_contiguous():
    data = flat_data([4, 5, 3, 6, 4, 5])
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20), sampler=ContextWindowSampler(3), batch_size=60, generator=torch.Generator().manual_seed(0)
    )
    rb.extend(data)  # 27 steps into 20 slots: the oldest are overwritten
    batch = rb.sample()
    step, mask = batch["step"], batch["mask"]
    diffs = step[:, 1:] - step[:, :-1]
    assert ((diffs == 1) | ~mask[:, :-1]).all()
    assert ((batch["segment"] == batch["segment"][:, -1:]) | ~mask).all()


def test_as_windows_for_plain_buffers_and_flat_samples():
    data = flat_data([3, 4])
    rb = buffer(data, ContextWindowSampler(3), num_windows=5, cls=ReplayBuffer)
    sample, info = rb.sample(return_info=True)
    assert "mask" not in sample.keys()
    windows = as_windows(sample, info=info)
    assert torch.equal(windows["mask"], info["mask"])
    slices = TensorDictReplayBuffer(storage=LazyTensorStorage(7), sampler=SliceSampler(slice_len=3, traj_key="segment"), batch_size=6)
    slices.extend(data)
    flat = slices.sample()
    w = as_windows(flat, window=3)
    assert w.batch_size == (2, 3) and w["mask"].all()
    assert ((w["step"][:, 1:] - w["step"][:, :-1]) == 1).all()
    with pytest.raises(ValueError, match="divides"):
        as_windows(flat, window=4)


def test_bad_input():
    data = flat_data([3, 4])
    with pytest.raises(ValueError, match="window=5 is longer than every stored run.*longest 4"):
        buffer(data, ContextWindowSampler(5)).sample()
    with pytest.raises(KeyError, match="'segment'"):
        buffer(data.exclude("segment"), ContextWindowSampler(2)).sample()
    with pytest.raises(ValueError, match="multiple of window=3"):
        ContextWindowSampler(3).sample(buffer(data, ContextWindowSampler(3)).storage, 7)
    with pytest.raises(ValueError, match="positive"):
        ContextWindowSampler(0)
