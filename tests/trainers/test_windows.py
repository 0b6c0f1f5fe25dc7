import pytest
import torch

from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.trainers import ContextWindows

H = 6


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(4, seed=0)


def test_without_history_dropout_the_batches_are_the_windows_at_uniform_ends(steps):
    windows = ContextWindows(steps, H, 16, generator=torch.Generator().manual_seed(3))
    ends = torch.randint(len(steps), (16,), generator=torch.Generator().manual_seed(3))
    assert (windows.sample() == windows[ends]).all()


def test_history_dropout_cuts_a_share_of_the_windows_to_a_random_shorter_history(steps):
    windows = ContextWindows(steps, H, 2000, generator=torch.Generator().manual_seed(0), history_dropout=0.5)
    rng = torch.Generator().manual_seed(0)
    ends = torch.randint(len(steps), (2000,), generator=rng)
    batch, full = windows.sample(), windows[ends]  # the same ends: the first draws of the same seed
    kept, whole = batch["mask"], full["mask"]
    assert kept[:, -1].all() and not (kept & ~whole).any()  # a suffix of the full window's steps
    assert torch.equal(kept, kept.cummax(dim=1).values)  # padding only before the first kept step
    same = kept.unsqueeze(-1)
    assert (torch.where(same, batch["action"], 0.0) == torch.where(same, full["action"], 0.0)).all()
    assert (batch["action"][~kept] == 0).all()
    cut = kept.sum(1) < whole.sum(1)
    # cut with probability 0.5 to a length uniform in 1..H: shorter than the window 0.5 * (H - 1) / H of the time
    # (less, where the episode's start already cut it)
    assert 0.3 < cut.float().mean() < 0.45
    assert set(kept.sum(1)[cut].tolist()) == set(range(1, H))
    again = ContextWindows(steps, H, 2000, generator=torch.Generator().manual_seed(0), history_dropout=0.5).sample()
    assert (again == batch).all()


def test_history_dropout_outside_zero_one_is_refused(steps):
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="history_dropout"):
            ContextWindows(steps, H, 4, history_dropout=bad)
