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

from torchrl_test.skills import DistanceFn, goal_reward
from torchrl_test.transforms.reward import check_goal_shape, get_entry

__all__ = ["HindsightRelabel", "STRATEGIES", "window_mask", "suffix_sum"]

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
    rebuilt with :func:`window_mask` from the segment and timestep entries, and written.
    Entries are replaced, never written in place: stored data is left untouched.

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
        generator (torch.Generator, optional): source of randomness. ``seed`` builds one.
        achieved_key (NestedKey): defaults to ``("next", "state", "achieved")``.
        goal_key (NestedKey): defaults to ``"goal"``.
        skill_key (NestedKey): defaults to ``"skill"``.
        segment_key (NestedKey): defaults to ``"segment"``.
        reward_key (NestedKey): defaults to ``("next", "reward")``.
        return_to_go_key (NestedKey): defaults to ``"return_to_go"``.
        mask_key (NestedKey): defaults to ``"mask"``.
        timestep_key (NestedKey, optional): used to rebuild a missing mask. Defaults to ``"timestep"``.
        episode_key (NestedKey, optional): re-numbered in copies. Defaults to ``"episode"``.
        relabeled_key (NestedKey, optional): if set, a boolean entry telling relabeled steps.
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
    """

    def __init__(
        self,
        strategy: str = "future",
        relabel_ratio: float = 0.8,
        *,
        mode: str = "sample",
        num_copies: int = 1,
        r_penalty: float = 0.1,
        alpha: float = 5.0,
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
        super().__init__(in_keys=[], out_keys=[])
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
        )

    _KEY_NAMES = (
        "achieved_key", "goal_key", "skill_key", "segment_key", "reward_key", "return_to_go_key",
        "mask_key", "timestep_key", "episode_key", "relabeled_key",
    )  # fmt: skip

    def set_keys(self, **keys: NestedKey | None) -> HindsightRelabel:
        """Changes the keys read and written (``goal_key=...``, ``segment_key=...``); returns ``self``."""
        for name, key in keys.items():
            if name not in self._KEY_NAMES:
                raise ValueError(f"unknown key name {name!r}; expected one of {list(self._KEY_NAMES)}")
            setattr(self, name, None if key is None else unravel_key(key))
        self.in_keys = [self.achieved_key, self.goal_key, self.skill_key, self.segment_key, self.reward_key]
        self.out_keys = [self.goal_key, self.reward_key, self.return_to_go_key]
        return self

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
        skill = get_entry(tensordict, self.skill_key, who).reshape(B, T)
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
            distance_fn=self.distance_fn,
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
        """``tensordict`` (flat ``[N]``, segments contiguous) followed by ``num_copies`` relabeled copies."""
        who = type(self).__name__
        num_copies = self.num_copies if num_copies is None else num_copies
        if tensordict.batch_dims != 1:
            raise ValueError(
                f"{who}.augment expects flat [N] data with contiguous segments (the storage layout), "
                f"got batch size {tuple(tensordict.batch_size)}"
            )
        segment = get_entry(tensordict, self.segment_key, who)
        n = segment.shape[0]
        starts = torch.cat([segment.new_zeros(1), (segment[1:] != segment[:-1]).nonzero().squeeze(-1) + 1])
        lengths = torch.diff(torch.cat([starts, starts.new_tensor([n])]))
        steps = torch.arange(int(lengths.max()), device=segment.device)
        index = starts.unsqueeze(-1) + torch.minimum(steps, (lengths - 1).unsqueeze(-1))
        mask = steps < lengths.unsqueeze(-1)
        segments = tensordict[index]

        original = tensordict.copy()
        if self.return_to_go_key not in original.keys(True, True):
            reward = get_entry(original, self.reward_key, who)
            reward_s = torch.where(mask.unsqueeze(-1), reward[index].reshape(*mask.shape, 1), 0.0)
            original.set(self.return_to_go_key, suffix_sum(reward_s, 1)[mask].reshape(reward.shape))
        if self.relabeled_key is not None:
            original.set(self.relabeled_key, torch.zeros(n, dtype=torch.bool, device=segment.device))
        out = [original]
        for k in range(1, num_copies + 1):
            copy = self.relabel(segments.copy(), mask=mask, ratio=1.0)[mask]
            for key in (self.segment_key, self.episode_key):
                if key is not None and key in copy.keys(True, True):
                    copy.set(key, copy.get(key) + k * self.id_stride)
            out.append(copy)
        return torch.cat(out, 0)

    # -- Transform plumbing -----------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.mode == "augment":
            return tensordict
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
