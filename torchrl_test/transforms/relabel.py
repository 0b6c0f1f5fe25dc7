"""Hindsight goal and reward relabeling for sub-skill segments (the paper's relabeling equation).

For a window (or a whole segment) of sub-skill ``z_k``, a new goal ``g'`` is drawn from the
achieved states of that segment, ``g' ~ p_s(tau_k)``; the rewards are recomputed as
``r'_t = r(s_{t+1}, g'; z_k)`` (arrival bonus included wherever ``g'`` is reached) and the
reward-to-go as the suffix sum of ``r'`` over the steps the window holds. One goal is drawn per
window and written at every step of it, unlike :class:`~torchrl.data.HERReplayBuffer`, which draws
one per transition and leaves the reward-to-go stale.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import EnvBase, Transform

from torchrl_test.skills import ALPHA, R_PENALTY, DistanceFn, goal_reward, segment_return_to_go
from torchrl_test.transforms.reward import (
    check_default_distance,
    check_goal_shape,
    get_entry,
    resolve_distance,
    skill_missing_error,
)

__all__ = ["HindsightRelabel", "STRATEGIES", "window_mask", "suffix_sum"]

#: the mask TorchRL's :class:`~torchrl.data.SliceSampler` writes with ``pad_output=True``.
COLLECTOR_MASK_KEY = ("collector", "mask")

#: segments relabeled at once by :meth:`HindsightRelabel.augment` (bounds its padded batch).
_SEGMENTS_PER_CHUNK = 1024

#: goal-sampling strategies: the last real step of the window/segment, a future state of a
#: uniformly drawn step, or a uniformly drawn step.
STRATEGIES = ("final", "future", "uniform")


def suffix_sum(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """``out[t] = sum_{u >= t} x[u]`` along ``dim`` (the reward-to-go, undiscounted)."""
    return x.flip(dim).cumsum(dim).flip(dim)


def window_mask(segment: torch.Tensor, timestep: torch.Tensor | None = None) -> torch.Tensor:
    """The real steps of left-padded ``[B, T]`` windows when no mask was stored with them.

    A step is real when it belongs to the segment of the window's last step and (if
    ``timestep`` is given) precedes the next real step in time; left padding repeats the first
    real step, so it fails the second test.
    """
    mask = torch.ones_like(segment, dtype=torch.bool)
    for h in range(segment.shape[-1] - 2, -1, -1):
        ok = mask[..., h + 1] & (segment[..., h] == segment[..., h + 1])
        if timestep is not None:
            ok = ok & (timestep[..., h] < timestep[..., h + 1])
        mask[..., h] = ok
    return mask


def _goal_positions(mask: torch.Tensor, strategy: str, generator) -> torch.Tensor:
    """For each row of ``mask`` [B, T], the position of the step whose achieved state becomes g'."""
    n = mask.sum(-1)
    if strategy == "final":
        k = n - 1
    else:
        u = torch.rand(2, n.shape[0], generator=generator).to(n.device)
        k = torch.minimum((u[0] * n).long(), n - 1)
        if strategy == "future":
            left = n - k
            k = k + torch.minimum((u[1] * left).long(), left - 1)
    rank = mask.long().cumsum(-1) - 1
    return ((rank == k.unsqueeze(-1)) & mask).long().argmax(-1)


class HindsightRelabel(Transform):
    """Relabels goals, rewards and reward-to-go of sub-skill windows with goals from their own segment.

    The input has batch dimensions ``[..., T]``, time last: ``[B, H]`` context windows at sample
    time, or segments laid out flat ``[N]`` in storage for :meth:`augment`.

    **Sample mode** (``mode="sample"``, on a replay-buffer sample or any TensorDict): for each
    window, with probability ``relabel_ratio``, a goal ``g'`` is drawn from the achieved states of
    the window's real steps (all of the same segment) with ``strategy``:

    - ``"final"``: the last real step (the window then ends where its goal is reached);
    - ``"future"``: a future state of a uniformly drawn real step (HER's *future*, one goal per window);
    - ``"uniform"``: a uniformly drawn real step.

    ``g'`` is written at every step of the window, rewards are recomputed with
    :func:`torchrl_test.skills.goal_reward` (the arrival bonus fires wherever
    ``d_z(s_{t+1}, g') <= tolerance``), and the reward-to-go becomes the suffix sum of the
    rewards over the window's real steps. Windows not drawn keep their goal and reward, and get
    the reward-to-go of the same definition, so one batch holds one definition. Padded steps
    (``mask`` False) get a zero reward and reward-to-go. The mask is read from ``mask_key``; when
    absent (a transform on a replay buffer runs before the sampler's info is attached) it is
    rebuilt with :func:`window_mask` from the segment and timestep entries, and written. TorchRL's
    ``("collector", "mask")`` (:class:`~torchrl.data.SliceSampler` with ``pad_output=True``) is
    read when ``mask_key`` is absent. Entries are replaced, never written in place: stored data is
    left untouched.

    **Flat batches** (batch ``[N]``, as TorchRL's :class:`~torchrl.data.SliceSampler` returns
    them: ``num_slices`` slices laid end to end) are cut into their slices, each relabeled as a
    window: a slice ends where the trajectory key ``segment_key`` changes, where the sampler
    marked the slice's end (``truncated_key``, ``("next", "truncated")``), where the sampled
    storage ``index_key`` jumps, every ``slice_len`` steps if it is known (given, or read from the
    replay buffer's ``SliceSampler``), and around padded steps (``("collector", "mask")``). A flat
    batch with none of the index, the end markers and ``slice_len`` is refused (reshape it to
    ``[num_slices, slice_len]`` or pass ``slice_len=``). The output keeps the input's ``[N]``
    layout. Appended to a replay buffer (``rb.append_transform``), the transform runs before
    the buffer attaches the sampler's info (index, slice ends, mask): pass ``slice_len=`` (the
    sampler's, with ``strict_length=True``) there; a flat batch with neither the index nor
    ``slice_len`` is refused. With ``strict_length=False`` or ``pad_output=True`` call the
    transform on ``rb.sample()``'s output, which carries the slice ends and the mask.

    **Augment mode** (``mode="augment"``, Algorithm 1's ``D ∪ {tau'}``): on a replay buffer
    ``extend`` (the transform's ``inv``), or by calling :meth:`augment`, each segment of a flat
    ``[N]`` TensorDict gets ``num_copies`` relabeled copies, appended after the original data with
    fresh segment and episode ids (``id + k * id_stride``). The reward-to-go of a copy is summed
    to the end of its segment. Sampling is then a no-op.

    The transform is meaningless on an env (goals come from whole trajectories): appending it to
    one raises, as for :class:`~torchrl.envs.Reward2GoTransform`.

    Args:
        strategy (str): one of :data:`STRATEGIES`. Defaults to ``"future"``.
        relabel_ratio (float): fraction of windows relabeled in sample mode. Defaults to ``0.8``.

    Keyword Args:
        mode (str): ``"sample"`` or ``"augment"``. Defaults to ``"sample"``.
        num_copies (int): relabeled copies per segment in augment mode. Defaults to ``1``.
        r_penalty, alpha, tolerance, distance_fn: the reward, as in
            :class:`~torchrl_test.transforms.GoalConditionedReward`.
        generator (torch.Generator, optional): source of randomness. ``seed`` builds one. Its state
            travels in :meth:`state_dict` (a resumed run relabels as the uninterrupted one).
        slice_len (int, optional): the slice length of flat ``[num_slices * slice_len]`` batches.
        achieved_key (NestedKey): defaults to ``("next", "state", "achieved")``.
        goal_key (NestedKey): defaults to ``"goal"``.
        skill_key (NestedKey, optional): defaults to ``"skill"``; ``None`` for single-task data
            (the distance is then Euclidean, or ``distance_fn`` called with ``skill=None``; a
            ``distance_fn`` of ``(achieved, goal)`` never reads the skill either).
        segment_key (NestedKey): the trajectory (segment) id, e.g. the ``traj_key`` of a
            ``SliceSampler``. Defaults to ``"segment"``.
        reward_key (NestedKey): defaults to ``("next", "reward")``.
        return_to_go_key (NestedKey): defaults to ``"return_to_go"``.
        mask_key (NestedKey): defaults to ``"mask"``.
        timestep_key (NestedKey, optional): used to rebuild a missing mask. Defaults to ``"timestep"``.
        episode_key (NestedKey, optional): re-numbered in copies. Defaults to ``"episode"``.
        relabeled_key (NestedKey, optional): if set, a boolean entry telling relabeled steps.
        truncated_key (NestedKey, optional): the slice-end marker of flat batches. Defaults to
            ``("next", "truncated")``.
        done_key (NestedKey, optional): the trajectory-end marker of flat batches. Defaults to
            ``("next", "done")``.
        index_key (NestedKey, optional): the storage index of flat batches (a replay buffer's
            sample carries it). Defaults to ``"index"``.
        id_stride (int): offset between the ids of successive copies. Defaults to ``2**32``.

    Examples:
        >>> import torch
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> from torchrl_test.data.samplers import ContextWindowSampler
        >>> from torchrl.data import TensorDictReplayBuffer, LazyTensorStorage
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000),
        ...     sampler=ContextWindowSampler(window=4), batch_size=8 * 4)
        >>> _ = rb.extend(synthetic_trajectories(num_episodes=3, seed=0))
        >>> relabel = HindsightRelabel("future", relabel_ratio=1.0, seed=0)
        >>> batch = relabel(rb.sample())
        >>> batch.batch_size, batch["goal"].shape
        (torch.Size([8, 4]), torch.Size([8, 4, 16]))
        >>> bool((batch["goal"] == batch["goal"][:, -1:]).all())   # one goal per window
        True
        >>> aug = HindsightRelabel(mode="augment", num_copies=2, seed=0)
        >>> data = synthetic_trajectories(num_episodes=1, seed=0)
        >>> aug.augment(data).shape[0] == 3 * data.shape[0]
        True

    On TorchRL's own :class:`~torchrl.data.SliceSampler`, with foreign keys and no skills:

        >>> from tensordict import TensorDict
        >>> from torchrl.data import SliceSampler
        >>> n = 40
        >>> steps = TensorDict({"segment_id": torch.arange(n) // 10, "desired_goal": torch.zeros(n, 3),
        ...     ("observation", "position"): torch.randn(n, 3), "act": torch.randn(n, 2),
        ...     "next": {"achieved_goal": torch.randn(n, 3), "reward": torch.zeros(n, 1)}}, [n])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n),
        ...     sampler=SliceSampler(slice_len=5, traj_key="segment_id"), batch_size=20)
        >>> _ = rb.extend(steps)
        >>> _ = rb.append_transform(HindsightRelabel("future", 1.0, seed=0, skill_key=None, slice_len=5,
        ...     segment_key="segment_id", goal_key="desired_goal", achieved_key=("next", "achieved_goal"),
        ...     timestep_key=None, episode_key=None))
        >>> batch = rb.sample()
        >>> batch.shape, bool(batch["mask"].all()), bool((batch["next", "reward"] != 0).any())
        (torch.Size([20]), True, True)
    """

    def __init__(
        self,
        strategy: str = "future",
        relabel_ratio: float = 0.8,
        *,
        mode: str = "sample",
        num_copies: int = 1,
        r_penalty: float = R_PENALTY,
        alpha: float = ALPHA,
        tolerance: float = 0.1,
        distance_fn: DistanceFn | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        achieved_key: NestedKey = ("next", "state", "achieved"),
        goal_key: NestedKey = "goal",
        skill_key: NestedKey = "skill",
        segment_key: NestedKey = "segment",
        reward_key: NestedKey = ("next", "reward"),
        return_to_go_key: NestedKey = "return_to_go",
        mask_key: NestedKey = "mask",
        timestep_key: NestedKey | None = "timestep",
        episode_key: NestedKey | None = "episode",
        relabeled_key: NestedKey | None = None,
        truncated_key: NestedKey | None = ("next", "truncated"),
        done_key: NestedKey | None = ("next", "done"),
        index_key: NestedKey | None = "index",
        slice_len: int | None = None,
        id_stride: int = 2**32,
    ):
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")
        if not 0.0 <= relabel_ratio <= 1.0:
            raise ValueError(f"relabel_ratio must lie in [0, 1], got {relabel_ratio}")
        if mode not in ("sample", "augment"):
            raise ValueError(f"mode must be 'sample' or 'augment', got {mode!r}")
        if num_copies < 1:
            raise ValueError(f"num_copies must be at least 1, got {num_copies}")
        if slice_len is not None and int(slice_len) < 1:
            raise ValueError(f"slice_len must be at least 1, got {slice_len}")
        super().__init__(in_keys=[], out_keys=[])
        self.slice_len = None if slice_len is None else int(slice_len)
        self.strategy = strategy
        self.relabel_ratio = float(relabel_ratio)
        self.mode = mode
        self.num_copies = int(num_copies)
        self.r_penalty, self.alpha, self.tolerance = float(r_penalty), float(alpha), float(tolerance)
        self.distance_fn = distance_fn
        if generator is None and seed is not None:
            generator = torch.Generator().manual_seed(seed)
        self.generator = generator
        self.id_stride = int(id_stride)
        self._keys = {}
        self.set_keys(
            achieved_key=achieved_key,
            goal_key=goal_key,
            skill_key=skill_key,
            segment_key=segment_key,
            reward_key=reward_key,
            return_to_go_key=return_to_go_key,
            mask_key=mask_key,
            timestep_key=timestep_key,
            episode_key=episode_key,
            relabeled_key=relabeled_key,
            truncated_key=truncated_key,
            done_key=done_key,
            index_key=index_key,
        )

    _KEY_NAMES = (
        "achieved_key", "goal_key", "skill_key", "segment_key", "reward_key", "return_to_go_key",
        "mask_key", "timestep_key", "episode_key", "relabeled_key", "truncated_key", "done_key", "index_key",
    )  # fmt: skip
    _REQUIRED_KEYS = ("achieved_key", "goal_key", "segment_key", "reward_key", "return_to_go_key", "mask_key")

    def set_keys(self, **keys: NestedKey | None) -> HindsightRelabel:
        """Changes the keys read and written (``goal_key=...``, ``segment_key=...``); returns ``self``."""
        for name, key in keys.items():
            if name not in self._KEY_NAMES:
                raise ValueError(f"unknown key name {name!r}; expected one of {list(self._KEY_NAMES)}")
            if key is None and name in self._REQUIRED_KEYS:
                raise ValueError(f"{name} cannot be None")
            setattr(self, name, None if key is None else unravel_key(key))
        self._distance, self.needs_skill = resolve_distance(self.distance_fn, self.skill_key)
        skill = [self.skill_key] if self.needs_skill else []
        self.in_keys = [self.achieved_key, self.goal_key, *skill, self.segment_key, self.reward_key]
        self.out_keys = [self.goal_key, self.reward_key, self.return_to_go_key]
        return self

    # -- the generator's state travels with the transform ----------------------------------------

    def get_extra_state(self) -> dict:
        return {"generator": None if self.generator is None else self.generator.get_state()}

    def set_extra_state(self, state) -> None:
        rng = state.get("generator") if isinstance(state, dict) else None
        if rng is None:
            return
        if self.generator is None:
            self.generator = torch.Generator()
        self.generator.set_state(rng)

    # -- the relabeling itself ------------------------------------------------------------------

    def relabel(
        self, tensordict: TensorDictBase, mask: torch.Tensor | None = None, ratio: float | None = None
    ) -> TensorDictBase:
        """Relabels the windows of ``tensordict`` (batch ``[..., T]``); ``mask`` marks real steps."""
        who = type(self).__name__
        if tensordict.batch_dims < 1:
            raise ValueError(f"{who} needs a time dimension: got batch size {tuple(tensordict.batch_size)}")
        ratio = self.relabel_ratio if ratio is None else ratio
        shape = tensordict.batch_size
        T = shape[-1]
        B = shape[:-1].numel()
        segment = get_entry(tensordict, self.segment_key, who).reshape(B, T)
        achieved = get_entry(tensordict, self.achieved_key, who)
        goal = get_entry(tensordict, self.goal_key, who)
        check_goal_shape(achieved, goal, self.achieved_key, self.goal_key, who)
        skill = None
        if self.needs_skill:
            skill = tensordict.get(self.skill_key, None)
            if skill is None:
                raise skill_missing_error(who, self.skill_key)
            skill = skill.reshape(B, T)
        check_default_distance(self._distance, achieved, who)
        reward = get_entry(tensordict, self.reward_key, who)
        event = achieved.shape[len(shape) :]
        achieved_f = achieved.reshape(B, T, *event)
        goal_f = goal.reshape(B, T, *event)
        reward_f = reward.reshape(B, T, -1)
        if reward_f.shape[-1] != 1:
            raise ValueError(f"{who}: the reward {self.reward_key!r} must hold one value per step, got shape {tuple(reward.shape)}")

        if mask is None:
            mask = tensordict.get(self.mask_key, None)
        if mask is None:
            mask = tensordict.get(COLLECTOR_MASK_KEY, None)
        if mask is None:
            ts = None if self.timestep_key is None else tensordict.get(self.timestep_key, None)
            mask = window_mask(segment, None if ts is None else ts.reshape(B, T))
            tensordict.set(self.mask_key, mask.reshape(shape))
        mask = mask.reshape(B, T).bool()
        if not mask.any(-1).all():
            raise ValueError(f"{who}: a window has no real step (mask {self.mask_key!r} all False)")
        last = T - 1 - mask.flip(-1).long().argmax(-1)
        row_segment = segment.gather(1, last.unsqueeze(-1))
        if ((segment != row_segment) & mask).any():
            raise ValueError(
                f"{who}: a window spans several segments (key {self.segment_key!r}); relabeling draws "
                "one goal per segment, so sample windows within segments (traj_key=segment)."
            )

        rows = torch.arange(B, device=mask.device)
        new_goal = achieved_f[rows, _goal_positions(mask, self.strategy, self.generator)]
        new_goal = new_goal.unsqueeze(1).expand_as(achieved_f)
        new_reward = goal_reward(
            achieved_f,
            new_goal,
            skill,
            r_penalty=self.r_penalty,
            alpha=self.alpha,
            tolerance=self.tolerance,
            distance_fn=self._distance,
        ).unsqueeze(-1).to(reward_f.dtype)
        drawn = torch.rand(B, generator=self.generator).to(mask.device) < ratio
        drawn_t = drawn.view(B, 1, 1)
        goal_out = torch.where(drawn_t.view(B, 1, *([1] * len(event))), new_goal.to(goal_f.dtype), goal_f)
        reward_out = torch.where(drawn_t, new_reward, reward_f)
        reward_out = torch.where(mask.unsqueeze(-1), reward_out, torch.zeros_like(reward_out))
        rtg = torch.where(mask.unsqueeze(-1), suffix_sum(reward_out, 1), torch.zeros_like(reward_out))

        tensordict.set(self.goal_key, goal_out.reshape(goal.shape))
        tensordict.set(self.reward_key, reward_out.reshape(reward.shape))
        old_rtg = tensordict.get(self.return_to_go_key, None)
        tensordict.set(self.return_to_go_key, rtg.reshape(reward.shape if old_rtg is None else old_rtg.shape))
        if self.relabeled_key is not None:
            tensordict.set(self.relabeled_key, drawn.view(B, 1).expand(B, T).reshape(shape))
        return tensordict

    def augment(self, tensordict: TensorDictBase, num_copies: int | None = None) -> TensorDictBase:
        """``tensordict`` (flat ``[N]``, segments contiguous) followed by ``num_copies`` relabeled copies.

        Each copy holds every step of the original with its segment's goal relabeled (one ``g'``
        per segment, drawn with :attr:`strategy` from the segment's achieved states), the rewards
        recomputed and the reward-to-go summed to the segment's end; its segment and episode ids
        are shifted by ``k * id_stride``. The relabeling reads only the goal, achieved state,
        skill, segment and reward entries, a bounded number of segments at a time.
        """
        who = type(self).__name__
        num_copies = self.num_copies if num_copies is None else num_copies
        if tensordict.batch_dims != 1:
            raise ValueError(
                f"{who}.augment expects flat [N] data with contiguous segments (the storage layout), "
                f"got batch size {tuple(tensordict.batch_size)}"
            )
        segment = get_entry(tensordict, self.segment_key, who).reshape(-1)
        n = segment.shape[0]
        starts = torch.cat([segment.new_zeros(1), (segment[1:] != segment[:-1]).nonzero().squeeze(-1) + 1])
        lengths = torch.diff(torch.cat([starts, starts.new_tensor([n])]))
        keys = [self.achieved_key, self.goal_key, self.segment_key, self.reward_key]
        if self.needs_skill:
            if tensordict.get(self.skill_key, None) is None:
                raise skill_missing_error(who, self.skill_key)
            keys.append(self.skill_key)
        slim = tensordict.select(*keys)
        original = tensordict.copy()
        if self.return_to_go_key not in original.keys(True, True):
            reward = get_entry(original, self.reward_key, who)
            original.set(self.return_to_go_key, segment_return_to_go(reward, segment))
        if self.relabeled_key is not None:
            original.set(self.relabeled_key, torch.zeros(n, dtype=torch.bool, device=segment.device))
        out = [original]
        for k in range(1, num_copies + 1):
            labels = torch.cat([self._relabel_segments(slim, starts[i:i + _SEGMENTS_PER_CHUNK],
                                                       lengths[i:i + _SEGMENTS_PER_CHUNK])
                                for i in range(0, starts.numel(), _SEGMENTS_PER_CHUNK)], 0)
            copy = tensordict.exclude(self.goal_key, self.reward_key, self.return_to_go_key)
            copy.set(self.goal_key, labels.get(self.goal_key))
            copy.set(self.reward_key, labels.get(self.reward_key))
            copy.set(self.return_to_go_key, segment_return_to_go(labels.get(self.reward_key), segment))
            if self.relabeled_key is not None:
                copy.set(self.relabeled_key, torch.ones(n, dtype=torch.bool, device=segment.device))
            for key in (self.segment_key, self.episode_key):
                if key is not None and key in copy.keys(True, True):
                    copy.set(key, copy.get(key) + k * self.id_stride)
            out.append(copy)
        return torch.cat(out, 0)

    def _relabel_segments(self, slim: TensorDictBase, starts: torch.Tensor, lengths: torch.Tensor) -> TensorDictBase:
        """The relabeled goal and reward of the steps of the segments at ``starts`` (flat, in order)."""
        steps = torch.arange(int(lengths.max()), device=starts.device)
        index = starts.unsqueeze(-1) + torch.minimum(steps, (lengths - 1).unsqueeze(-1))
        mask = steps < lengths.unsqueeze(-1)
        windows = slim[index]
        return self.relabel(windows, mask=mask, ratio=1.0)[mask].select(self.goal_key, self.reward_key)

    # -- Transform plumbing -----------------------------------------------------------------------

    def _flat_entry(self, tensordict: TensorDictBase, key: NestedKey | None, n: int):
        if key is None:
            return None
        value = tensordict.get(key, None)
        if value is None or value.numel() != n:
            return None
        return value.reshape(n)

    def relabel_flat(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabels a flat ``[N]`` batch of slices laid end to end (TorchRL's ``SliceSampler`` layout)."""
        who = type(self).__name__
        n = tensordict.shape[0]
        segment = get_entry(tensordict, self.segment_key, who).reshape(n)
        mask = tensordict.get(self.mask_key, None)
        mask_given = mask is not None
        if mask is None:
            mask = tensordict.get(COLLECTOR_MASK_KEY, None)
            mask_given = mask is not None
        real = torch.ones(n, dtype=torch.bool, device=segment.device) if mask is None else mask.reshape(n).bool()
        truncated = self._flat_entry(tensordict, self.truncated_key, n)
        done = self._flat_entry(tensordict, self.done_key, n)
        ends = None
        if truncated is not None or done is not None:
            ends = torch.zeros(n, dtype=torch.bool, device=segment.device)
            for marks in (truncated, done):
                if marks is not None:
                    ends |= marks.bool()
        index = self._flat_entry(tensordict, self.index_key, n)
        slice_len = self.slice_len
        if index is None and slice_len is None:
            # Without the sampler's info (a replay buffer runs its transforms before attaching it),
            # a stored ("next", "truncated") cannot tell two slices of one trajectory apart.
            raise ValueError(
                f"{who} got a flat batch of size {tuple(tensordict.batch_size)} without its slice structure: no "
                f"storage index {self.index_key!r} (with the sampler's slice ends {self.truncated_key!r}) and no "
                "slice_len. Appended to a replay buffer (which runs its transforms before it attaches the "
                "sampler's info), pass slice_len=<the SliceSampler's slice_len> (strict_length=True); otherwise "
                "call the transform on rb.sample()'s output, or reshape the batch to [num_slices, slice_len]."
            )
        if slice_len is not None and n % slice_len:
            raise ValueError(f"{who}: a flat batch of {n} steps is not made of slices of slice_len={slice_len}")
        # a slice starts where the trajectory changes, after a slice end, where the index jumps,
        # every slice_len steps
        start = torch.zeros(n, dtype=torch.bool, device=segment.device)
        start[0] = True
        start[1:] |= segment[1:] != segment[:-1]
        if ends is not None:
            start[1:] |= ends[:-1]
        if index is not None:
            start[1:] |= index[1:] != index[:-1] + 1
        if slice_len is not None:
            start[::slice_len] = True
        pos = real.nonzero().squeeze(-1)
        if pos.numel() == 0:
            raise ValueError(f"{who}: the batch has no real step (mask all False)")
        start_r = start[pos]
        start_r[1:] |= pos[1:] != pos[:-1] + 1  # padding in between
        start_r[0] = True
        starts = start_r.nonzero().squeeze(-1)
        if slice_len is None:
            # a SliceSampler marks the end of every slice (truncated_key): marks missing at the
            # ends found here mean the batch does not carry them (e.g. a replay buffer's transform
            # runs before the sampler's info is attached), and two slices could run together.
            last_real = pos[torch.cat([starts[1:] - 1, starts.new_tensor([pos.numel() - 1])])]
            if ends is None or not ends[last_real].all():
                raise ValueError(
                    f"{who} got a flat batch whose slice ends are not marked ({self.truncated_key!r}, as the "
                    "SliceSampler writes them into its sample): its slices cannot be told apart. Appended to a "
                    "replay buffer (which runs its transforms before it attaches the sampler's info), pass "
                    "slice_len=<the SliceSampler's slice_len> (strict_length=True); otherwise call the transform "
                    "on rb.sample()'s output, or reshape the batch to [num_slices, slice_len]."
                )
        lengths = torch.diff(torch.cat([starts, starts.new_tensor([pos.numel()])]))
        steps = torch.arange(int(lengths.max()), device=segment.device)
        wmask = steps < lengths.unsqueeze(-1)
        windows = tensordict[pos[starts.unsqueeze(-1) + torch.minimum(steps, (lengths - 1).unsqueeze(-1))]]
        out = self.relabel(windows, mask=wmask)

        for key in (self.goal_key, self.reward_key, self.return_to_go_key):
            value = out.get(key)[wmask]
            old = tensordict.get(key, None)
            if key == self.goal_key:
                new = old.clone()
            else:
                new = torch.zeros((n, *value.shape[1:]), dtype=value.dtype, device=value.device)
                if old is not None:
                    new = new.reshape(old.shape)
            new[pos] = value.reshape(new[pos].shape)
            tensordict.set(key, new)
        if self.relabeled_key is not None:
            relabeled = torch.zeros(n, dtype=torch.bool, device=segment.device)
            relabeled[pos] = out.get(self.relabeled_key)[wmask]
            tensordict.set(self.relabeled_key, relabeled)
        if not mask_given:
            tensordict.set(self.mask_key, real)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.mode == "augment":
            return tensordict
        if tensordict.batch_dims == 1:
            return self.relabel_flat(tensordict)
        return self.relabel(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.mode == "sample":
            return tensordict
        return self.augment(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(f"{type(self).__name__} relabels stored trajectories; it cannot run on an env step.")

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase) or getattr(container, "parent", None) is not None:
            raise ValueError(
                f"{type(self).__name__} relabels stored trajectories and cannot be appended to an env; "
                "use it as a replay-buffer transform or call it on sampled windows."
            )
        super().set_container(container)

    def __repr__(self):
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, relabel_ratio={self.relabel_ratio}, "
            f"mode={self.mode!r}, num_copies={self.num_copies}, goal_key={self.goal_key}, "
            f"segment_key={self.segment_key})"
        )
