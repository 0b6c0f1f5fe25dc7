"""Left-padded context windows ``[B, H]`` drawn from a flat ``[N]`` dataset of contiguous episodes.

For an in-memory TensorDict (tests, benchmarks, notebooks): windows can be picked by their end
step (``windows[ends]``) as well as sampled, and padding holds zeros. Over a replay buffer (the
dataset on disk, :func:`torchrl_test.data.load_dataset`) use
:class:`torchrl_test.data.ContextWindowSampler`, as ``recipes/train_test.py`` does; both plug
into :class:`~torchrl_test.trainers.OfflineBatches` (anything with ``sample()`` returning
``[B, H]`` windows and, optionally, ``set_rng(generator)``).

Examples:
    >>> import torch
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.trainers.windows import ContextWindows
    >>> windows = ContextWindows(synthetic_trajectories(2, seed=0), context_length=10, batch_size=4)
    >>> batch = windows[torch.tensor([0, 5])]   # the windows ending at steps 0 and 5
    >>> batch.batch_size, batch["mask"][0].sum().item(), batch["mask"][1].sum().item()
    (torch.Size([2, 10]), 1, 6)
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["ContextWindows"]


class ContextWindows:
    """The windows of ``context_length`` steps ending at every step of ``steps``, left-padded.

    Args:
        steps: a flat ``[N]`` TensorDict in the dataset schema, episodes contiguous (a replay
            buffer is read whole with ``buffer[:]``).
        context_length: ``H``.
        batch_size: windows per :meth:`sample`.

    Keyword Args:
        episode_key: the entry identifying episodes.
        mask_key: the entry written with True at real steps and False at padding.
        generator: random generator of :meth:`sample` (see :meth:`set_rng`).

    Padding positions hold zeros (and ``mask`` False); a window never crosses an episode start.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> w = ContextWindows(synthetic_trajectories(3, seed=1), context_length=4, batch_size=8,
        ...                    generator=torch.Generator().manual_seed(0))
        >>> w.sample()["observation", "tactile"].shape
        torch.Size([8, 4, 2, 4, 9, 7])
    """

    def __init__(
        self,
        steps: TensorDictBase,
        context_length: int,
        batch_size: int,
        *,
        episode_key: NestedKey = "episode",
        mask_key: NestedKey = "mask",
        generator: torch.Generator | None = None,
    ) -> None:
        if not isinstance(steps, TensorDictBase):
            steps = steps[:]
        if steps.batch_dims != 1:
            raise ValueError(f"ContextWindows needs a flat [N] TensorDict of steps, got batch_size {steps.batch_size}")
        if context_length < 1 or batch_size < 1:
            raise ValueError("context_length and batch_size must be positive")
        episode = steps.get(episode_key, None)
        if episode is None:
            raise KeyError(f"ContextWindows: the steps have no entry {episode_key!r}")
        episode = episode.reshape(-1)
        n = episode.numel()
        starts = torch.ones(n, dtype=torch.bool)
        starts[1:] = episode[1:] != episode[:-1]
        index = torch.arange(n)
        self.episode_start = torch.where(starts, index, torch.zeros_like(index)).cummax(0).values
        self.steps = steps
        self.context_length = int(context_length)
        self.batch_size = int(batch_size)
        self.mask_key = mask_key
        self._rng = generator

    def __len__(self) -> int:
        return self.steps.shape[0]

    def set_rng(self, generator: torch.Generator | None) -> None:
        """Use ``generator`` for :meth:`sample`."""
        self._rng = generator

    def __getitem__(self, ends: torch.Tensor) -> TensorDictBase:
        """The windows ending at step indices ``ends`` ``[B]`` -> ``[B, H]``."""
        ends = torch.as_tensor(ends, dtype=torch.long).reshape(-1)
        offsets = torch.arange(-self.context_length + 1, 1)
        index = ends[:, None] + offsets
        valid = index >= self.episode_start[ends][:, None]
        index = torch.where(valid, index, ends[:, None])
        windows = self.steps[index.reshape(-1)].reshape(*index.shape)

        def pad(x: torch.Tensor) -> torch.Tensor:
            m = valid.reshape(*valid.shape, *([1] * (x.ndim - 2)))
            return torch.where(m, x, torch.zeros((), dtype=x.dtype))

        windows = windows.apply(pad)
        windows.set(self.mask_key, valid)
        return windows

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """``batch_size`` windows ending at uniformly drawn steps."""
        batch_size = self.batch_size if batch_size is None else batch_size
        ends = torch.randint(len(self), (batch_size,), generator=self._rng)
        return self[ends]
