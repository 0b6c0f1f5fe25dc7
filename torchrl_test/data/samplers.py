"""Context-window sampling for sequence models: the paper's ``c_t'``, H steps ending at ``t'``.

:class:`ContextWindowSampler` is a :class:`~torchrl.data.SliceSampler` (it reuses TorchRL's
trajectory-boundary discovery, caching and circular-storage handling) that samples the *end* of
each window uniformly over the stored steps, so every step is a prediction target equally often,
and left-pads windows that start before their segment (or episode). It returns ``[B, H]``
indices, so a :class:`~torchrl.data.TensorDictReplayBuffer` hands back ``[B, H]`` TensorDicts
with a boolean ``"mask"`` (``True`` = real step). Padded steps repeat the first real step of the
window: the mask, not their content, tells them apart.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["ContextWindowSampler", "as_windows", "every_window", "window_replay_buffer"]


class ContextWindowSampler(SliceSampler):
    """Samples ``[B, H]`` context windows ending at uniformly drawn steps, left-padded with a mask.

    The replay buffer's batch size counts steps, as for :class:`~torchrl.data.SliceSampler`:
    ``batch_size = B * window``.

    Args:
        window (int): ``H``, the number of steps per window.

    Keyword Args:
        traj_key (NestedKey): the entry whose changes delimit the runs a window stays within.
            Defaults to ``"segment"`` (sub-skill windows); ``"episode"`` gives windows that cross
            skill boundaries. Missing from the storage: :class:`KeyError` naming it.
        end_key (NestedKey, optional): delimit runs by an end flag instead of ``traj_key``.
        mask_key (NestedKey): where the mask goes. Defaults to ``"mask"``.
        without_replacement (bool): visit every step once as a window end per epoch, in
            shuffled order; :attr:`ran_out` is set at the end of an epoch (so ``for batch in rb``
            runs one epoch). Defaults to ``False``. (TorchRL's ``replacement=`` keyword is taken
            by its sampler metaclass, hence the name.)
        shuffle (bool): shuffle the epoch order without replacement. Defaults to ``True``.
        drop_last (bool): without replacement, end an epoch rather than return a short last
            batch. Defaults to ``False``.
        cache_values (bool): cache the run boundaries until the storage changes (see
            :class:`~torchrl.data.SliceSampler`). Defaults to ``True``.
        generator (torch.Generator, optional): source of randomness (a replay buffer built with
            ``generator=`` overrides it).
        num_shards (int): split the window ends into this many interleaved shards (step ``p``
            belongs to shard ``p % num_shards``), as a data-parallel job does with one shard per
            rank. Defaults to ``1``.
        shard (int): the shard this sampler draws from, in ``[0, num_shards)``. Defaults to ``0``.
        target_key (NestedKey, optional): a boolean entry of the storage: only the steps where it
            is True end a window (the prediction targets, e.g. the steps of the segments a filtered
            behaviour cloning learns from), while a window's context reaches back over any step of
            its run. Defaults to ``None`` (every step).

    Examples:
        >>> from torchrl.data import TensorDictReplayBuffer, LazyTensorStorage
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000),
        ...     sampler=ContextWindowSampler(window=6), batch_size=4 * 6)
        >>> _ = rb.extend(synthetic_trajectories(num_episodes=2, seed=0))
        >>> batch = rb.sample()
        >>> batch.batch_size, batch["mask"].dtype
        (torch.Size([4, 6]), torch.bool)
        >>> bool(batch["mask"][:, -1].all())  # windows end at a real step
        True
        >>> seg = batch["segment"]
        >>> bool(((seg == seg[:, -1:]) | ~batch["mask"]).all())  # within one segment
        True
    """

    def __init__(
        self,
        window: int,
        *,
        traj_key: NestedKey | None = "segment",
        end_key: NestedKey | None = None,
        mask_key: NestedKey = "mask",
        without_replacement: bool = False,
        shuffle: bool = True,
        drop_last: bool = False,
        cache_values: bool = True,
        generator: torch.Generator | None = None,
        num_shards: int = 1,
        shard: int = 0,
        target_key: NestedKey | None = None,
    ):
        if int(window) < 1:
            raise ValueError(f"window must be a positive number of steps, got {window}")
        if int(num_shards) < 1 or not 0 <= int(shard) < int(num_shards):
            raise ValueError(f"need num_shards >= 1 and 0 <= shard < num_shards, got shard={shard} of {num_shards}")
        if end_key is not None:
            traj_key = None
        super().__init__(
            slice_len=int(window),
            traj_key=traj_key,
            end_key=end_key,
            cache_values=cache_values,
            truncated_key=None,
            strict_length=False,
        )
        self.window = int(window)
        self.mask_key = unravel_key(mask_key)
        self.without_replacement = without_replacement
        self.shuffle = shuffle
        self.drop_last = drop_last
        self._rng = generator
        self.num_shards, self.shard = int(num_shards), int(shard)
        self.target_key = None if target_key is None else unravel_key(target_key)
        self._targets: torch.Tensor | None = None
        self._order: torch.Tensor | None = None
        self._cursor = 0
        self._ran_out = False

    @property
    def ran_out(self) -> bool:
        return self._ran_out

    @ran_out.setter
    def ran_out(self, value: bool) -> None:
        self._ran_out = bool(value)

    def extend(self, index: torch.Tensor) -> None:
        super().extend(index)
        self._order = self._targets = None

    def add(self, index: torch.Tensor) -> None:
        super().add(index)
        self._order = self._targets = None

    def _empty(self):
        super()._empty()
        self._order = self._targets = None

    def _target_positions(self, storage: Storage, start: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """The positions (in the runs laid end to end) of the steps where ``target_key`` is True."""
        if self._targets is None:
            data = getattr(storage, "_storage", None)
            if not isinstance(data, TensorDictBase) or self.target_key not in data.keys(True, True):
                raise KeyError(f"{type(self).__name__}: the storage has no {self.target_key!r} entry (target_key)")
            flag = data.get(self.target_key)[: len(storage)].reshape(-1).bool()
            run = torch.repeat_interleave(torch.arange(lengths.numel(), device=lengths.device), lengths)
            offset = torch.arange(int(lengths.sum()), device=lengths.device) - (lengths.cumsum(0) - lengths)[run]
            positions = torch.nonzero(flag[(start[run] + offset) % len(storage)]).squeeze(-1)
            if positions.numel() == 0:
                raise ValueError(f"{type(self).__name__}: no stored step has {self.target_key!r} set")
            self._targets = positions
        return self._targets

    def _check_storage(self, storage: Storage) -> None:
        if len(storage) == 0:
            raise RuntimeError(f"{type(self).__name__}: cannot sample from an empty storage.")
        if storage.ndim != 1:
            raise ValueError(f"{type(self).__name__} needs a flat 1-D storage, got ndim={storage.ndim}.")
        if self.traj_key is not None and self._fetch_traj:
            data = getattr(storage, "_storage", None)
            if isinstance(data, TensorDictBase) and self.traj_key not in data.keys(True, True):
                raise KeyError(
                    f"{type(self).__name__}: the storage has no {self.traj_key!r} entry to delimit "
                    "windows; pass traj_key= (e.g. 'episode') or end_key= naming the entry your data has."
                )

    def _runs(self, storage: Storage):
        self._check_storage(storage)
        start, _, lengths = self._get_stop_and_length(storage)
        longest = int(lengths.max())
        if self.window > longest:
            raise ValueError(
                f"{type(self).__name__}: window={self.window} is longer than every stored run "
                f"(longest {longest} steps, delimited by {self.traj_key or self.end_key!r})."
            )
        return start[:, 0], lengths

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        return len(storage)

    def _ends(self, lengths: torch.Tensor, num: int) -> torch.Tensor:
        """Positions (in ``[0, sum(lengths))``, in this sampler's shard) of the next batch's window ends."""
        if self.num_shards == 1:
            return self._shard_ends(int(lengths.sum()), num, lengths.device)
        total = (int(lengths.sum()) - self.shard + self.num_shards - 1) // self.num_shards
        if total < 1:
            raise ValueError(f"shard {self.shard} of {self.num_shards} is empty: only {int(lengths.sum())} steps stored")
        return self._shard_ends(total, num, lengths.device) * self.num_shards + self.shard

    def _shard_ends(self, total: int, num: int, device) -> torch.Tensor:
        # Indices in [0, total) of the shard's positions.
        if not self.without_replacement:
            return torch.randint(total, (num,), generator=self._rng).to(device)
        if self._order is None or self._order.numel() != total or self._cursor >= total:
            self._new_epoch(total, device)
        if self.drop_last and total - self._cursor < num:
            self._new_epoch(total, device)
        if num > total and self.drop_last:
            raise ValueError(f"batch of {num} windows but an epoch has only {total} with drop_last=True")
        ends = self._order[self._cursor : self._cursor + num]
        self._cursor += ends.numel()
        remaining = total - self._cursor
        self._ran_out = remaining == 0 or (self.drop_last and remaining < num)
        return ends

    def _new_epoch(self, total: int, device) -> None:
        if self.shuffle:
            self._order = torch.randperm(total, generator=self._rng).to(device)
        else:
            self._order = torch.arange(total, device=device)
        self._cursor = 0

    def sample(self, storage: Storage, batch_size: int) -> tuple[tuple[torch.Tensor], dict[str, Any]]:
        if batch_size % self.window:
            raise ValueError(
                f"batch_size counts steps and must be a multiple of window={self.window}, got {batch_size}"
            )
        start, lengths = self._runs(storage)
        if self.target_key is None:
            ends = self._ends(lengths, batch_size // self.window)
        else:
            targets = self._target_positions(storage, start, lengths)
            ends = targets[self._ends(targets.new_tensor([targets.numel()]), batch_size // self.window)]
        cum = lengths.cumsum(0)
        run = torch.searchsorted(cum, ends, right=True)
        offset = ends - (cum[run] - lengths[run])
        rel = offset.unsqueeze(-1) - self.window + 1 + torch.arange(self.window, device=ends.device)
        mask = rel >= 0
        index = (start[run].unsqueeze(-1) + rel.clamp_min(0)) % storage.shape[0]
        return (index,), {self.mask_key: mask}

    def __repr__(self):
        return (
            f"{type(self).__name__}(window={self.window}, traj_key={self.traj_key}, "
            f"end_key={self.end_key if self.traj_key is None else None}, "
            f"without_replacement={self.without_replacement}, mask_key={self.mask_key}"
            + (f", shard={self.shard}/{self.num_shards})" if self.num_shards > 1 else ")")
        )


def as_windows(
    sample: TensorDictBase,
    window: int | None = None,
    *,
    info: dict | None = None,
    mask_key: NestedKey = "mask",
) -> TensorDictBase:
    """A buffer sample as ``[B, H]`` windows carrying ``mask_key``.

    Accepts the ``[B, H]`` output of a :class:`~torchrl.data.TensorDictReplayBuffer` with a
    :class:`ContextWindowSampler` (returned as is), the ``(data, info)`` pair of a plain
    :class:`~torchrl.data.ReplayBuffer` (``info`` carries the mask), or a flat ``[B * H]``
    sample, e.g. from a :class:`~torchrl.data.SliceSampler`, reshaped with ``window`` (its
    ``("collector", "mask")`` is used when present, else every step counts as real).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> flat = TensorDict({"obs": torch.arange(6)}, batch_size=[6])
        >>> w = as_windows(flat, window=3)
        >>> w["obs"].tolist(), bool(w["mask"].all())
        ([[0, 1, 2], [3, 4, 5]], True)
    """
    mask_key = unravel_key(mask_key)
    if sample.batch_dims == 1:
        if window is None or sample.shape[0] % window:
            raise ValueError(
                f"a flat sample of {sample.shape[0]} steps needs a window that divides it, got window={window}"
            )
        sample = sample.reshape(-1, window)
    elif sample.batch_dims != 2:
        raise ValueError(f"expected a [B * H] or [B, H] sample, got batch size {tuple(sample.batch_size)}")
    mask = None if info is None else info.get(mask_key)
    if mask is None:
        mask = sample.get(mask_key, None)
    if mask is None:
        mask = sample.get(("collector", "mask"), None)
    if mask is None:
        mask = torch.ones(sample.shape, dtype=torch.bool, device=sample.device)
    sample.set(mask_key, mask.reshape(sample.shape).bool())
    return sample


def window_replay_buffer(
    steps: TensorDictBase,
    context_length: int,
    batch_size: int,
    *,
    traj_key: NestedKey = "episode",
    num_shards: int = 1,
    shard: int = 0,
    target_key: NestedKey | None = None,
) -> TensorDictReplayBuffer:
    """An in-memory :class:`~torchrl.data.TensorDictReplayBuffer` of flat ``[N]`` ``steps``
    sampled as ``[batch_size, context_length]`` windows by :class:`ContextWindowSampler` (within
    ``traj_key`` runs, left-padded, ``"mask"`` False at padding; the window ends of shard
    ``shard`` of ``num_shards``, among the steps where ``target_key`` is True if given).

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> rb = window_replay_buffer(synthetic_trajectories(2, seed=0), context_length=4, batch_size=3)
        >>> rb.sample().batch_size
        torch.Size([3, 4])
    """
    if steps.batch_dims != 1:
        raise ValueError(f"window_replay_buffer needs flat [N] steps, got batch size {tuple(steps.batch_size)}")
    for name, value in (("context_length", context_length), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    sampler = ContextWindowSampler(window=context_length, traj_key=traj_key, num_shards=num_shards, shard=shard,
                                   target_key=target_key)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(steps.shape[0]), sampler=sampler,
                                    batch_size=batch_size * context_length)
    buffer.extend(steps)
    return buffer


def every_window(steps: TensorDictBase, context_length: int, *, traj_key: NestedKey = "episode") -> TensorDictBase:
    """The ``[N, context_length]`` windows ending at each of the ``N`` flat ``steps``, in storage
    order, as :class:`ContextWindowSampler` draws them (within ``traj_key`` runs, left-padded,
    ``"mask"`` False at padding): for reading a whole episode through a sequence model.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> steps = synthetic_trajectories(1, seed=0)
        >>> windows = every_window(steps, context_length=4)
        >>> windows.batch_size[1], bool((windows["timestep"][:, -1] == steps["timestep"]).all())
        (4, True)
        >>> windows["mask"][0].tolist()
        [False, False, False, True]
    """
    sampler = ContextWindowSampler(context_length, traj_key=traj_key, without_replacement=True, shuffle=False)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(steps.shape[0]), sampler=sampler,
                                    batch_size=steps.shape[0] * context_length)
    buffer.extend(steps)
    windows = buffer.sample()
    windows.del_("index")
    return windows
