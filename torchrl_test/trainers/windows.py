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
        history_dropout: probability that :meth:`sample` cuts a window's history to a random
            length (uniform over 1 to ``H`` steps, the earlier ones padded as before an episode's
            start), so a policy cannot lean on a long history alone (a learner that copies what
            its window shows it doing keeps doing it).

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
        history_dropout: float = 0.0,
    ) -> None:
        if not isinstance(steps, TensorDictBase):
            steps = steps[:]
        if steps.batch_dims != 1:
            raise ValueError(f"ContextWindows needs a flat [N] TensorDict of steps, got batch_size {steps.batch_size}")
        if context_length < 1 or batch_size < 1:
            raise ValueError("context_length and batch_size must be positive")
        if not 0.0 <= history_dropout < 1.0:
            raise ValueError(f"history_dropout must lie in [0, 1), got {history_dropout}")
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
        self.history_dropout = float(history_dropout)
        self._rng = generator

    def __len__(self) -> int:
        return self.steps.shape[0]

    def set_rng(self, generator: torch.Generator | None) -> None:
        """Use ``generator`` for :meth:`sample`."""
        self._rng = generator

    def __getitem__(self, ends: torch.Tensor) -> TensorDictBase:
        """The windows ending at step indices ``ends`` ``[B]`` -> ``[B, H]``."""
        return self._windows(torch.as_tensor(ends, dtype=torch.long).reshape(-1))

    def _windows(self, ends: torch.Tensor, history: torch.Tensor | None = None) -> TensorDictBase:
        """The windows ending at ``ends``, each holding at most ``history`` steps (``[B]``; None: ``H``)."""
        offsets = torch.arange(-self.context_length + 1, 1)
        index = ends[:, None] + offsets
        first = self.episode_start[ends]
        if history is not None:
            first = torch.maximum(first, ends - history + 1)
        valid = index >= first[:, None]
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
        if self.history_dropout == 0:  # no further draws: the batches of runs before the option
            return self._windows(ends)
        cut = torch.rand(batch_size, generator=self._rng) < self.history_dropout
        shorter = torch.randint(1, self.context_length + 1, (batch_size,), generator=self._rng)
        return self._windows(ends, torch.where(cut, shorter, torch.full_like(shorter, self.context_length)))
