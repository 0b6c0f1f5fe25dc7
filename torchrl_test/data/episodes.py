"""One heuristic demonstration by index: its seed, its rollout and its dataset rows.

An episode is a rollout of :class:`~torchrl_test.data.heuristics.HeuristicPolicy` in
:class:`~torchrl_test.envs.FurnitureEnv`, seeded by its own index only (:func:`episode_seed`), so
an episode's content does not depend on which worker ran it, on how many workers there were, or
on whether the collection was interrupted: the dataset is a pure function of its configuration.
:class:`EpisodeRunner` rolls out episodes by index; both collection backends run it (the local
worker pool of :mod:`torchrl_test.data.collect` and the Ray actors of
:mod:`torchrl_test.data.distributed`).

:func:`label_episode` turns a rollout into dataset rows: it cuts the episode into skill
segments, sets each segment's goal ``g_t`` (its terminal achieved state, where ``beta_z = 1``)
and recomputes the paper's reward and reward-to-go with that goal.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_test.data.dataset import furniture_id
from torchrl_test.data.heuristics import PLANNED_ACTION_KEY, HeuristicConfig, HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.cell import CellConfig
from torchrl_test.envs.furniture import FurnitureSpec
from torchrl_test.envs.task import TaskConfig, step_cap
from torchrl_test.skills import ALPHA, R_PENALTY, goal_reward, segment_return_to_go

__all__ = ["episode_seed", "segment_ids", "label_episode", "task_config", "EpisodeRunner"]

# Flags the env also writes at the root (copies of the previous step's "next" flags): not stored.
_ROOT_FLAGS = ("skill_done", "success", "diverged", "safety", "done", "terminated", "truncated")


def episode_seed(seed: int, episode: int) -> int:
    """The seed of episode ``episode`` of a collection seeded ``seed`` (env and policy derive theirs).

    Examples:
        >>> episode_seed(0, 3) == episode_seed(0, 3) != episode_seed(1, 3)
        True
    """
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1, np.uint32)[0])


def segment_ids(skill: torch.Tensor, skill_done: torch.Tensor) -> torch.Tensor:
    """Local segment index (0, 1, ...) of each step of one episode.

    A segment is a maximal run of steps of one skill that does not run past a termination: a new
    segment starts after a step whose ``skill_done`` (``beta_z`` of the next state) is set, and at
    any change of skill (a recovery such as a re-pick after a drop switches skill without
    terminating the previous one).

    Examples:
        >>> skill = torch.tensor([0, 0, 1, 1, 1, 0, 0])
        >>> done = torch.tensor([0, 1, 0, 0, 0, 0, 1], dtype=torch.bool)
        >>> segment_ids(skill, done).tolist()
        [0, 0, 1, 1, 1, 2, 2]
    """
    skill, skill_done = skill.reshape(-1), skill_done.reshape(-1)
    start = torch.zeros_like(skill_done)
    start[1:] = skill_done[:-1] | (skill[1:] != skill[:-1])
    return start.long().cumsum(0)


def label_episode(rollout: TensorDictBase, *, episode: int, segment_offset: int = 0, furniture: str | int = 0,
                  r_penalty: float = R_PENALTY, alpha: float = ALPHA) -> TensorDict:
    """Dataset rows of one episode rolled out by :meth:`torchrl.envs.EnvBase.rollout`.

    Adds ``"segment"`` (global id: ``segment_offset`` + local index of :func:`segment_ids`),
    ``"episode"``, ``"furniture"`` (int64 ids of :func:`~torchrl_test.data.dataset.furniture_id`),
    ``"next_skill"`` (skill of the next segment; the last segment of an episode repeats its own),
    ``"goal"`` (``g_t``: the achieved state ``("next", "state", "achieved")`` at the segment's last
    step, where ``beta_z = 1``; a segment cut by the episode's end or by a recovery never
    terminated, and its goal is its last state), ``("next", "reward")`` (the paper's
    ``-r_penalty - d_z(s', g) + alpha * beta_z(s')`` with that goal) and ``"return_to_go"`` (sum of
    the rewards from the step to its segment's end, :func:`~torchrl_test.skills.segment_return_to_go`). The env's own goal and reward (the task's
    goal for the current skill) are kept as ``"task_goal"`` and ``("next", "task_reward")``;
    the root copies of the previous step's flags are dropped. A rollout whose policy wrote a
    ``"planned_action"`` (:class:`~torchrl_test.data.heuristics.HeuristicConfig`'s
    ``perturb_label="planned"``) records it as ``"action"`` and the action the env executed as
    ``"executed_action"``.

    Examples:
        >>> from torchrl_test.envs import FurnitureEnv
        >>> from torchrl_test.data.heuristics import HeuristicPolicy
        >>> env = FurnitureEnv("square_table", seed=0)
        >>> rollout = env.rollout(20, HeuristicPolicy("square_table", seed=0))
        >>> rows = label_episode(rollout, episode=0)
        >>> last = rows["segment"] == rows["segment"][0]
        >>> bool((rows["goal"][last] == rows["next", "state", "achieved"][last][-1]).all())
        True
    """
    if rollout.batch_dims != 1:
        raise ValueError(f"label_episode expects one episode of shape [T], got batch size {tuple(rollout.batch_size)}")
    for key in ("skill", ("next", "skill_done"), ("next", "state", "achieved"), ("next", "reward")):
        if key not in rollout.keys(True):
            raise KeyError(f"label_episode: the rollout has no {key!r} entry")
    td = rollout.exclude(*_ROOT_FLAGS).clone()
    if PLANNED_ACTION_KEY in td.keys():  # DART's label: record what the plan asked for
        td.rename_key_("action", "executed_action")
        td.rename_key_(PLANNED_ACTION_KEY, "action")
    n = td.shape[0]
    for old, new in (("goal", "task_goal"), (("next", "goal"), ("next", "task_goal")),
                     (("next", "reward"), ("next", "task_reward"))):
        if old in td.keys(True):
            td.rename_key_(old, new)
    skill = td["skill"].long()
    skill_done = td["next", "skill_done"].reshape(n)
    local = segment_ids(skill, skill_done)
    last = torch.ones(n, dtype=torch.bool)
    last[:-1] = local[1:] != local[:-1]
    last_index = torch.nonzero(last).squeeze(-1)  # one per segment, in order
    achieved_next = td["next", "state", "achieved"]
    goal = achieved_next[last_index][local]
    segment_skill = skill[last_index]
    next_of_segment = torch.cat([segment_skill[1:], segment_skill[-1:]])
    reward = goal_reward(achieved_next, goal, skill, r_penalty=r_penalty, alpha=alpha, reached=skill_done)
    reward = reward.to(torch.float32).unsqueeze(-1)
    fid = furniture if isinstance(furniture, int) else furniture_id(furniture)
    td["goal"] = goal
    td["next_skill"] = next_of_segment[local]
    td["segment"] = local + int(segment_offset)
    td["episode"] = torch.full((n,), int(episode), dtype=torch.int64)
    td["furniture"] = torch.full((n,), fid, dtype=torch.int64)
    td["next", "reward"] = reward
    td["return_to_go"] = segment_return_to_go(reward, local)
    return td


def _from_fields(cls, overrides: dict, where: str):
    """``cls(**overrides)`` with lists as tuples; an unknown field raises a ValueError naming it."""
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"task config: no {cls.__name__} field {unknown[0]!r}{where} (fields: {sorted(fields)})")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})


def task_config(task: TaskConfig | dict | None = None, *, max_steps: int | None = None,
                vision_noise: float | None = None, furniture: str | FurnitureSpec | None = None) -> TaskConfig:
    """A :class:`~torchrl_test.envs.task.TaskConfig` from a config or a dict of field overrides.

    A dict names TaskConfig fields (``"cell"``: a dict of
    :class:`~torchrl_test.envs.cell.CellConfig` fields); lists become tuples, as a Hydra config or
    a JSON manifest hands them over. An unknown field raises a ``ValueError`` naming it.
    ``max_steps`` and ``vision_noise`` override last. A ``max_steps`` left ``None`` (the
    default: the piece's cap, resolved when the task is built) becomes ``furniture``'s
    :func:`~torchrl_test.envs.task.step_cap` where ``furniture`` is given.

    Examples:
        >>> task_config({"top_y": [-0.16, -0.06]}, max_steps=40).top_y
        (-0.16, -0.06)
        >>> task_config().max_steps, task_config(furniture="stool").max_steps
        (None, 300)
    """
    if task is None or isinstance(task, dict):
        overrides = dict(task or {})
        cell = overrides.pop("cell", None)
        task = _from_fields(TaskConfig, overrides, "")
        if cell is not None:
            task.cell = _from_fields(CellConfig, dict(cell), " under 'cell'")
    else:
        task = copy.deepcopy(task)
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        task.max_steps = int(max_steps)
    if vision_noise is not None:
        task.cell.vision_noise = vision_noise
    if task.max_steps is None and furniture is not None:
        task.max_steps = step_cap(furniture)
    return task


class EpisodeRunner:
    """An env and its heuristic policy that roll out episodes by index, reproducibly.

    Args:
        furniture: a furniture name or :class:`~torchrl_test.envs.furniture.FurnitureSpec`, or a
            sequence of them: then episode ``k`` is collected on piece
            :meth:`piece_index` ``(k)`` (blocks of ``episodes_per_piece`` consecutive episodes,
            cycling through the pieces), each on its own env, step cap and policy.
        seed: collection seed; episode ``k`` uses :func:`episode_seed` ``(seed, k)``.
        heuristic: :class:`~torchrl_test.data.heuristics.HeuristicConfig` (or a dict of its fields).
        max_steps: episode cap (default: the task's ``TaskConfig.max_steps``; ``None`` there, the
            piece's :func:`~torchrl_test.envs.task.step_cap`).
        vision_noise: camera noise override (metres).
        task: :class:`~torchrl_test.envs.task.TaskConfig` overrides (see :func:`task_config`).
        episodes_per_piece: consecutive episodes on one piece of a sequence.

    Examples:
        >>> runner = EpisodeRunner("square_table", seed=0)
        >>> rows = runner(0)
        >>> rows["episode"].unique().tolist(), rows["segment"][0].item()
        ([0], 0)
        >>> EpisodeRunner(["square_table", "stool"], episodes_per_piece=2).piece_index(5)
        0
    """

    #: Pieces whose env stays built in one runner (a worker's episodes come in blocks of a piece).
    CACHED_PIECES = 2

    def __init__(self, furniture: str | FurnitureSpec | Sequence[str | FurnitureSpec] = "square_table", *,
                 seed: int = 0, heuristic: HeuristicConfig | dict | None = None, max_steps: int | None = None,
                 vision_noise: float | None = None, task: TaskConfig | dict | None = None,
                 episodes_per_piece: int = 1):
        if isinstance(heuristic, dict):
            heuristic = HeuristicConfig(**heuristic)
        if isinstance(episodes_per_piece, bool) or not isinstance(episodes_per_piece, int) or episodes_per_piece < 1:
            raise ValueError(f"episodes_per_piece must be an integer >= 1, got {episodes_per_piece!r}")
        self.pieces = list(furniture) if isinstance(furniture, (list, tuple)) else [furniture]
        if not self.pieces:
            raise ValueError("furniture is an empty sequence: name at least one piece")
        self.furniture, self.seed, self.episodes_per_piece = furniture, int(seed), episodes_per_piece
        self._heuristic = heuristic
        self._configs = [task_config(task, max_steps=max_steps, vision_noise=vision_noise, furniture=p)
                         for p in self.pieces]
        self._built: collections.OrderedDict[int, tuple[FurnitureEnv, HeuristicPolicy]] = collections.OrderedDict()
        self.env, self.policy = self._piece(0)
        #: The longest cap of the pieces (a batch of padded episodes holds this many steps each).
        self.max_steps = max(c.max_steps for c in self._configs)
        self.task_config: TaskConfig = self.env.task.config

    def piece_index(self, episode: int) -> int:
        """The index in :attr:`pieces` of the piece episode ``episode`` is collected on."""
        return (int(episode) // self.episodes_per_piece) % len(self.pieces)

    def _piece(self, index: int) -> tuple[FurnitureEnv, HeuristicPolicy]:
        if index in self._built:
            self._built.move_to_end(index)
            return self._built[index]
        env = FurnitureEnv(self.pieces[index], task_config=self._configs[index])
        policy = HeuristicPolicy(self.pieces[index], seed=0, config=self._heuristic, task_config=env.task.config)
        self._built[index] = env, policy
        while len(self._built) > self.CACHED_PIECES:
            _, (old, _) = self._built.popitem(last=False)
            if old is not self.env:
                old.close()
        return env, policy

    def __call__(self, episode: int, segment_offset: int = 0) -> TensorDict:
        index = self.piece_index(episode)
        env, policy = self._piece(index)
        s = episode_seed(self.seed, episode)
        env.set_seed(s)
        policy.reseed(s + 1)
        with torch.no_grad():
            rollout = env.rollout(env.task.config.max_steps, policy, break_when_any_done=True)
        c = env.task.config
        return label_episode(rollout, episode=episode, segment_offset=segment_offset, furniture=self.pieces[index],
                             r_penalty=c.r_penalty, alpha=c.alpha)
