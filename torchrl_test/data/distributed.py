"""Ray-backed collection: whole heuristic episodes by index on TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`.

``collect_dataset(..., backend="ray")`` (``python -m recipes.collect backend=ray``) runs
:class:`EpisodeCollector` actors on a Ray cluster (one started locally by the recipe, or the one
at ``ray_address``). Each actor is a TorchRL collector that owns an
:class:`~torchrl_test.data.episodes.EpisodeRunner` (the env and its scripted heuristic policy) and
rolls out its shard of the episode indices: in round ``j`` actor ``i`` of ``n`` runs episodes
``start + (j * n + i) * k ... + k - 1`` (``k = episodes_per_batch``). The RayCollector runs the
actors synchronously, so a round returns ``n * k`` consecutive episodes, stacked in episode order
(zero-padded to the episode cap, with TorchRL's ``("collector", "mask")``): the driver merges the
shards into the one dataset by the same writer, commits and manifest as local collection, so a
killed Ray collection resumes exactly as a local one does, and the dataset equals the local
backend's (every episode is seeded by its index alone; see :mod:`torchrl_test.data.episodes`).
Rows travel through Ray's object store, so the workers need no shared filesystem.

``ray`` is an optional extra (``pip install 'torchrl_test[ray]'``); without it
:func:`require_ray` raises an :class:`ImportError` that says so.

Examples:
    >>> from torchrl_test.data.distributed import ray_available
    >>> isinstance(ray_available(), bool)
    True
"""

from __future__ import annotations

import functools
import importlib.util
import math
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase, pad
from torchrl.collectors import BaseCollector

from torchrl_test.data.dataset import resolve_furniture
from torchrl_test.data.episodes import EpisodeRunner
from torchrl_test.envs import task as task_module
from torchrl_test.envs.furniture import FurnitureSpec
from torchrl_test.envs.task import TaskConfig

__all__ = ["RAY_INSTALL", "EpisodeCollector", "RayEpisodeStream", "episode_cap", "ray_available", "require_ray"]

RAY_INSTALL = "pip install 'torchrl_test[ray]'"
_MASK = ("collector", "mask")


def ray_available() -> bool:
    """Whether ``ray`` can be imported (the optional ``[ray]`` extra).

    Examples:
        >>> ray_available() in (True, False)
        True
    """
    return importlib.util.find_spec("ray") is not None


def require_ray(what: str = "backend='ray'"):
    """Import and return ``ray``, or raise an :class:`ImportError` that says how to install it.

    Examples:
        >>> try:
        ...     ray = require_ray()
        ... except ImportError as err:
        ...     assert "torchrl_test[ray]" in str(err)
    """
    if not ray_available():
        raise ImportError(f"{what} needs the ray package, an optional extra: {RAY_INSTALL}")
    import ray

    return ray


def episode_cap(max_steps: int | None, furniture: str | FurnitureSpec | Sequence[str | FurnitureSpec]) -> int:
    """The episode cap of a collection: ``max_steps``, else the task's default
    (``TaskConfig.max_steps``), else (that default being ``None``) the piece's own cap
    (:func:`torchrl_test.envs.task.step_cap`; of several pieces, the longest).

    Examples:
        >>> episode_cap(40, "square_table")
        40
    """
    cap = max_steps if max_steps is not None else TaskConfig().max_steps
    if cap is None:
        pieces = furniture if isinstance(furniture, (list, tuple)) else [furniture]
        cap = max(task_module.step_cap(resolve_furniture(p)) for p in pieces)
    return int(cap)


def pad_episode(rows: TensorDictBase, length: int) -> TensorDict:
    """``rows`` (one episode, ``[T]``) zero-padded to ``[length]`` with ``("collector", "mask")``.

    Examples:
        >>> td = pad_episode(TensorDict({"x": torch.ones(2)}, [2]), 4)
        >>> td["x"].tolist(), td["collector", "mask"].tolist()
        ([1.0, 1.0, 0.0, 0.0], [True, True, False, False])
    """
    n = rows.shape[0]
    if n > length:
        raise ValueError(f"an episode of {n} steps does not fit the cap of {length}")
    out = pad(rows, [0, length - n])
    out[_MASK] = torch.arange(length) < n
    return out


def unpad_episodes(batch: TensorDictBase) -> list[TensorDict]:
    """The episodes of a ``[..., length]`` batch of :func:`pad_episode` rows, in order.

    Examples:
        >>> batch = torch.stack([pad_episode(TensorDict({"x": torch.ones(n)}, [n]), 3) for n in (1, 3)])
        >>> [e.shape[0] for e in unpad_episodes(batch)]
        [1, 3]
    """
    batch = batch.reshape(-1, batch.shape[-1])
    return [episode[episode[_MASK]].exclude("collector") for episode in batch.unbind(0)]


class EpisodeCollector(BaseCollector):
    """A TorchRL collector yielding whole labelled heuristic episodes of its shard of the indices.

    Iterating yields ``[episodes_per_batch, max_steps]`` batches (zero-padded episodes, real steps
    flagged by ``("collector", "mask")``); batch ``j`` of worker ``worker_idx`` of
    ``num_workers`` holds episodes ``start_episode + (j * num_workers + worker_idx) *
    episodes_per_batch`` onwards. The policy is the runner's scripted heuristic, so there are no
    weights to synchronise. It is the ``collector_class`` that :class:`RayEpisodeStream` gives
    :class:`~torchrl.collectors.distributed.RayCollector`, which passes its own collector keywords
    (``frames_per_batch``, devices, ...): those are checked or ignored.

    Args:
        create_env_fn: a callable returning an :class:`~torchrl_test.data.episodes.EpisodeRunner`
            (the env and its heuristic policy), or a list of one such callable.

    Keyword Args:
        start_episode: first episode index of the collection run.
        num_workers: workers sharing the indices.
        episodes_per_batch: consecutive episodes per batch.
        worker_idx: this worker's index (set by the RayCollector).
        num_threads: torch threads of this worker.

    Examples:
        >>> import functools
        >>> collector = EpisodeCollector(functools.partial(EpisodeRunner, "square_table", seed=0),
        ...                              num_workers=2, worker_idx=1, num_threads=0)
        >>> batch = collector.next()  # episode 1: the second worker's first
        >>> batch.batch_size == torch.Size([1, collector.max_steps])
        True
        >>> unpad_episodes(batch)[0]["episode"].unique().tolist()
        [1]
    """

    def __init__(self, create_env_fn: Callable | list[Callable], policy=None, *, start_episode: int = 0,
                 num_workers: int = 1, episodes_per_batch: int = 1, worker_idx: int | None = None,
                 num_threads: int = 1, frames_per_batch: int | None = None, total_frames: int = -1,
                 policy_factory=None, **collector_kwargs):
        super().__init__()
        if isinstance(create_env_fn, (list, tuple)):
            if len(create_env_fn) != 1:
                raise ValueError(f"EpisodeCollector runs one env, got {len(create_env_fn)} constructors")
            create_env_fn = create_env_fn[0]
        if policy is not None or policy_factory is not None:
            raise ValueError("EpisodeCollector runs the runner's heuristic policy; pass no policy")
        if num_threads:
            torch.set_num_threads(int(num_threads))
        self.runner = create_env_fn()
        self.max_steps = episode_cap(self.runner.max_steps, self.runner.furniture)
        self.start_episode, self.num_workers = int(start_episode), int(num_workers)
        self.episodes_per_batch = int(episodes_per_batch)
        self.worker_idx = 0 if worker_idx is None else int(worker_idx)
        if not 0 <= self.worker_idx < self.num_workers or self.episodes_per_batch < 1:
            raise ValueError(f"worker_idx {self.worker_idx} of {self.num_workers} workers, "
                             f"episodes_per_batch={self.episodes_per_batch}")
        expected = self.episodes_per_batch * self.max_steps
        if frames_per_batch is not None and int(frames_per_batch) != expected:
            raise ValueError(f"frames_per_batch={frames_per_batch}, but a batch holds episodes_per_batch * "
                             f"max_steps = {expected} (padded) frames")
        self.frames_per_batch = expected
        self.total_frames = total_frames
        self.batches_done = 0
        self._iterator = None

    def episodes(self, batch: int) -> range:
        """The episode indices of batch ``batch`` of this worker.

        Examples:
            >>> c = EpisodeCollector(lambda: EpisodeRunner(), num_workers=2, worker_idx=1,
            ...                      episodes_per_batch=3, num_threads=0)
            >>> list(c.episodes(0)), list(c.episodes(1))
            ([3, 4, 5], [9, 10, 11])
        """
        first = self.start_episode + (batch * self.num_workers + self.worker_idx) * self.episodes_per_batch
        return range(first, first + self.episodes_per_batch)

    def iterator(self) -> Iterator[TensorDictBase]:
        while True:
            episodes = [pad_episode(self.runner(e), self.max_steps) for e in self.episodes(self.batches_done)]
            self.batches_done += 1
            yield torch.stack(episodes)

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Episodes are seeded by their index from the runner's collection seed: nothing to do."""
        return seed

    def state_dict(self) -> OrderedDict:
        return OrderedDict(batches_done=self.batches_done)

    def load_state_dict(self, state_dict: OrderedDict, strict: bool = True) -> None:
        self.batches_done = int(state_dict["batches_done"])
        self._iterator = None

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        if close_env and not self.runner.env.is_closed:
            self.runner.env.close()

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(worker_idx={self.worker_idx}, num_workers={self.num_workers}, "
                f"episodes_per_batch={self.episodes_per_batch}, max_steps={self.max_steps})")


class RayEpisodeStream:
    """Episodes ``start, start + 1, ...`` in order, rolled out by ``num_workers`` Ray actors.

    The Ray counterpart of the local worker pool of :func:`~torchrl_test.data.collect.collect_dataset`
    (same interface: iterate, then :meth:`close`). Needs ``ray``.

    Args:
        runner_kwargs: :class:`~torchrl_test.data.episodes.EpisodeRunner` keyword arguments (its
            ``furniture`` best a :class:`~torchrl_test.envs.furniture.FurnitureSpec`: the actors
            receive it pickled, so they need not have registered the piece).
        start: first episode index.
        num_workers: Ray actors (each reserves ``num_cpus_per_worker`` CPUs).
        max_episodes: an upper bound of the episodes this run may need (sizes ``total_frames``).

    Keyword Args:
        ray_address: address of a running cluster (``"auto"``, ``"ray://head:10001"``, ...);
            ``None`` starts a local one with ``num_workers`` CPUs, shut down by :meth:`close`.
        ray_init: more :func:`ray.init` keyword arguments (e.g. ``runtime_env``).
        episodes_per_batch: consecutive episodes per actor per round.
        num_cpus_per_worker: Ray CPUs reserved by each actor.

    Examples:
        >>> stream = RayEpisodeStream(dict(furniture="square_table", seed=0), 0, 2, max_episodes=2)  # doctest: +SKIP
        >>> [int(next(stream)["episode"][0]) for _ in range(2)]  # doctest: +SKIP
        [0, 1]
        >>> stream.close()  # doctest: +SKIP

    (Skipped in the doctests: it starts a Ray cluster; ``tests/data/test_collect_ray.py`` runs it.)
    """

    def __init__(self, runner_kwargs: dict, start: int, num_workers: int, max_episodes: int, *,
                 ray_address: str | None = None, ray_init: dict | None = None, episodes_per_batch: int = 1,
                 num_cpus_per_worker: float = 1):
        require_ray("collection with backend='ray'")
        from torchrl.collectors.distributed import RayCollector

        max_steps = episode_cap(runner_kwargs.get("max_steps"), runner_kwargs.get("furniture", "square_table"))
        self.next_episode = start
        init = {"address": ray_address, "include_dashboard": False, "log_to_driver": False,
                **({"num_cpus": math.ceil(num_workers * num_cpus_per_worker)} if ray_address is None else {}),
                **(ray_init or {})}
        per_round = num_workers * episodes_per_batch
        rounds = max(1, math.ceil(max_episodes / per_round))

        with warnings.catch_warnings():  # the policy is the runner's scripted heuristic: no weights
            warnings.filterwarnings("ignore", message="The policy is not an nn.Module")
            self.collector = RayCollector(
                [functools.partial(EpisodeRunner, **runner_kwargs)] * num_workers,
                None,
                collector_class=EpisodeCollector,
                collector_kwargs={"start_episode": start, "num_workers": num_workers,
                                  "episodes_per_batch": episodes_per_batch},
                frames_per_batch=per_round * max_steps,
                total_frames=rounds * per_round * max_steps,
                sync=True,
                ray_init_config=init,
                remote_configs={"num_cpus": num_cpus_per_worker},
                weight_sync_schemes={},
            )
        self._batches = iter(self.collector)
        self._ready: list[TensorDict] = []

    def __iter__(self):
        return self

    def __next__(self) -> TensorDict:
        if not self._ready:
            with warnings.catch_warnings():  # no weight sync to initialise (see __init__)
                warnings.filterwarnings("ignore", message="RayCollector iteration started before weight")
                batch = next(self._batches)
            self._ready = unpad_episodes(batch)
        rows = self._ready.pop(0)
        episode = int(rows["episode"][0])
        if episode != self.next_episode:
            raise RuntimeError(f"Ray workers returned episode {episode}, expected {self.next_episode}")
        self.next_episode += 1
        return rows

    def close(self) -> None:
        """Stop the actors (and the local Ray cluster this stream started)."""
        self.collector.shutdown()
