"""Heuristic demonstrations collected into the offline dataset.

Each episode is rolled out and labelled by index (:mod:`torchrl_test.data.episodes`:
:class:`~torchrl_test.data.episodes.EpisodeRunner`, :func:`~torchrl_test.data.episodes.label_episode`,
re-exported here), so the dataset is a pure function of its configuration, whichever workers ran
it. :func:`collect_dataset` runs episodes in worker processes, writes them in episode order into
the dataset's :class:`~torchrl.data.TensorDictReplayBuffer` and commits them to the manifest (see
:mod:`torchrl_test.data.dataset`), and resumes where a killed run left off.

The workers are a process pool fed with episode indices rather than TorchRL's
``MultiSyncCollector``/``MultiAsyncCollector``: those hand out fixed-size frame batches that cut
episodes, and each worker's env continues its own random stream, so their data would depend on
the worker count and a killed run could not be replayed episode by episode. Whole episodes by
index keep the dataset reproducible and resumable; they scale the same way (one env per worker,
results streamed back in order, rows never held in RAM beyond one commit batch).

The piece is a registered name or a :class:`~torchrl_test.envs.furniture.FurnitureSpec`; the
workers receive the spec itself (a frozen dataclass, pickled), so a piece registered in this
process only, or not registered at all, is collected alike under every start method (``fork``,
``spawn``, ``forkserver``) and on Ray. The manifest records its name and its fields
(:func:`~torchrl_test.data.dataset.spec_to_dict`).

``backend="ray"`` runs the workers as TorchRL :class:`~torchrl.collectors.distributed.RayCollector`
actors on a Ray cluster instead, over the same episode indices, writer and manifest (see
:mod:`torchrl_test.data.distributed`); the dataset is the same.

Examples:
    >>> import tempfile
    >>> from torchrl_test.data.collect import collect_dataset
    >>> path = tempfile.mkdtemp() + "/demo"
    >>> rb = collect_dataset(path, num_episodes=1, seed=0, progress=False)
    >>> int(rb[:]["episode"].max()), bool(rb[:]["next", "success"][-1])
    (0, True)
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from torchrl_test.data.dataset import DatasetWriter, resolve_furniture
from torchrl_test.data.distributed import RayEpisodeStream, episode_cap, require_ray
from torchrl_test.data.episodes import (
    EpisodeRunner,
    episode_seed,
    label_episode,
    segment_ids,
    task_config,
)
from torchrl_test.data.heuristics import HeuristicConfig
from torchrl_test.envs.furniture import FurnitureSpec
from torchrl_test.envs.task import TaskConfig

__all__ = ["episode_seed", "segment_ids", "label_episode", "task_config", "EpisodeRunner", "collect_dataset"]


# -- worker processes ------------------------------------------------------------------------
_RUNNER: EpisodeRunner | None = None


def _exit_with_parent() -> None:
    """End this worker when the collecting process dies (e.g. ``kill -9``): no orphans left."""
    parent = os.getppid()
    try:  # Linux: the kernel delivers SIGKILL when the parent goes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (AttributeError, OSError):
        pass

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _init_worker(kwargs: dict) -> None:
    global _RUNNER
    _exit_with_parent()
    torch.set_num_threads(1)
    _RUNNER = EpisodeRunner(**kwargs)


def _run_episode(episode: int) -> TensorDict:
    return _RUNNER(episode)


class _EpisodeStream:
    """Episodes ``start, start + 1, ...`` in order, computed by ``num_workers`` processes."""

    def __init__(self, runner_kwargs: dict, start: int, num_workers: int, start_method: str | None):
        self.next_episode, self.num_workers = start, num_workers
        self.pool = None
        if num_workers > 1:
            if start_method is None:
                start_method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            self.pool = ProcessPoolExecutor(num_workers, mp_context=mp.get_context(start_method),
                                            initializer=_init_worker, initargs=(runner_kwargs,))
            self.pending: dict[int, object] = {}
            self.submitted = start
            self._fill(start)  # start the workers now
        else:
            self.runner = EpisodeRunner(**runner_kwargs)

    def __iter__(self):
        return self

    def __next__(self) -> TensorDict:
        episode = self.next_episode
        self.next_episode += 1
        if self.pool is None:
            return self.runner(episode)
        self._fill(episode)
        return self.pending.pop(episode).result()

    def _fill(self, episode: int) -> None:
        while self.submitted < episode + 2 * self.num_workers:  # keep every worker busy
            self.pending[self.submitted] = self.pool.submit(_run_episode, self.submitted)
            self.submitted += 1

    def close(self) -> None:
        if self.pool is not None:
            for future in self.pending.values():
                future.cancel()
            self.pool.shutdown(wait=True, cancel_futures=True)


def collect_dataset(path: str | Path, *, furniture: str | FurnitureSpec | Sequence[str | FurnitureSpec] = "square_table",
                    num_segments: int | None = None, num_episodes: int | None = None, seed: int = 0,
                    num_workers: int = 1, episodes_per_piece: int = 10,
                    heuristic: HeuristicConfig | dict | None = None, max_steps: int | None = None,
                    vision_noise: float | None = None, task: TaskConfig | dict | None = None,
                    flush_every: int = 8, overwrite: bool = False,
                    progress: bool = True, start_method: str | None = None, backend: str = "local",
                    ray_address: str | None = None, ray_init: dict | None = None) -> TensorDictReplayBuffer:
    """Collect heuristic demonstrations into a dataset directory and return its replay buffer.

    Episodes run in index order until at least ``num_segments`` skill segments (or exactly
    ``num_episodes`` episodes, if given instead) are stored. Every ``flush_every`` episodes the
    finished episodes are written to the memmap storage and committed to the manifest atomically;
    a rerun after an interrupt (even ``kill -9``) with the same configuration drops any rows past
    the last commit and continues from the next episode, so the result equals an uninterrupted
    run. A finished dataset with the same configuration is returned as is; one that differs only
    by a smaller target is extended from its next episode, into the dataset one collection to
    the larger target gives (each episode's seed is its index); any other existing directory
    raises :class:`FileExistsError` unless ``overwrite=True``.

    Args:
        path: dataset directory (created).
        furniture: a registered furniture name or a
            :class:`~torchrl_test.envs.furniture.FurnitureSpec` (registered or not), or a list of
            them (e.g. a generated family, :func:`~torchrl_test.envs.family.furniture_family`):
            blocks of ``episodes_per_piece`` consecutive episodes go to each piece in turn,
            cycling (:meth:`~torchrl_test.data.episodes.EpisodeRunner.piece_index`), each to its
            own step cap; the ``"furniture"`` entry of every row says which.
        episodes_per_piece: consecutive episodes on one piece of a list (ignored for one piece).
        num_segments: stop once this many skill segments are stored (default: the paper's 2,000).
        num_episodes: stop after this many episodes instead.
        seed: collection seed.
        num_workers: worker processes rolling out episodes (1 runs in this process); Ray actors
            with ``backend="ray"``.
        heuristic: heuristic policy configuration.
        max_steps: episode cap; vision_noise: camera noise (see :class:`FurnitureEnv`).
        task: :class:`~torchrl_test.envs.task.TaskConfig` overrides, e.g. the initial-state ranges
            ``{"top_y": (-0.16, -0.06)}`` (see :func:`task_config`); ``max_steps`` and
            ``vision_noise`` apply on top. Recorded in the manifest with the rest.
        flush_every: episodes per commit.
        overwrite: replace an existing dataset or a collection with another configuration.
        progress: show a progress bar (episodes/s and success so far).
        start_method: multiprocessing start method of the workers; default ``"fork"`` where the
            platform has it (the workers then start in well under a second instead of importing
            torch and MuJoCo again; they run single-threaded and the pool starts before this
            process has run any parallel work), else ``"spawn"``.
        backend: ``"local"`` (worker processes of this machine) or ``"ray"`` (TorchRL's
            ``RayCollector`` actors; needs ``pip install 'torchrl_test[ray]'``). Any backend resumes
            a collection of another.
        ray_address: with ``backend="ray"``, the cluster to join (``"auto"``, ``"ray://head:10001"``);
            ``None`` starts a local Ray cluster for the run.
        ray_init: with ``backend="ray"``, more :func:`ray.init` keyword arguments.

    Examples:
        >>> import tempfile
        >>> path = tempfile.mkdtemp() + "/demo"
        >>> rb = collect_dataset(path, num_episodes=1, seed=0, progress=False)
        >>> rb2 = collect_dataset(path, num_episodes=1, seed=0, progress=False)  # finished: reopened
        >>> len(rb) == len(rb2)
        True
    """
    pieces = ([resolve_furniture(f, field="furniture[]") for f in furniture]
              if isinstance(furniture, (list, tuple)) else None)
    if pieces is not None and not pieces:
        raise ValueError("collect_dataset: furniture is an empty list; name at least one piece")
    if pieces is not None and len({p.name for p in pieces}) < len(pieces):
        raise ValueError(f"collect_dataset: furniture names a piece twice: {[p.name for p in pieces]}")
    spec = resolve_furniture(furniture) if pieces is None else None
    if num_segments is not None and num_episodes is not None:
        raise ValueError("give one of num_segments and num_episodes, not both")
    if num_segments is None and num_episodes is None:
        num_segments = 2000
    for name, value in (("num_segments", num_segments), ("num_episodes", num_episodes), ("seed", seed),
                        ("num_workers", num_workers), ("flush_every", flush_every),
                        ("episodes_per_piece", episodes_per_piece)):
        if value is None and name in ("num_segments", "num_episodes"):
            continue
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"collect_dataset: {name} must be an integer, got {value!r} ({type(value).__name__})")
        if value < (0 if name == "seed" else 1):
            raise ValueError(f"collect_dataset: {name} must be >= {0 if name == 'seed' else 1}, got {value!r}")
    target = num_segments if num_segments is not None else num_episodes
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if backend == "ray":
        require_ray("collect_dataset(backend='ray')")
    if num_workers < 1 or flush_every < 1:
        raise ValueError(f"num_workers and flush_every must be >= 1, got {num_workers} and {flush_every}")
    if isinstance(heuristic, dict):
        heuristic = HeuristicConfig(**heuristic)
    heuristic = heuristic or HeuristicConfig()
    # One piece: its cap is recorded; several: each episode runs to its own piece's cap.
    task = task_config(task, max_steps=max_steps, vision_noise=vision_noise, furniture=spec)
    # The specs themselves, not their names: a worker process need not know the registry of this one.
    runner_kwargs = dict(furniture=pieces if pieces is not None else spec, seed=seed,
                         heuristic=dataclasses.asdict(heuristic), max_steps=task.max_steps, task=dataclasses.asdict(task))
    config = dict(furniture=[p.name for p in pieces] if pieces is not None else spec.name, seed=int(seed),
                  num_segments=num_segments, num_episodes=num_episodes,
                  heuristic=dataclasses.asdict(heuristic), task=dataclasses.asdict(task))
    if pieces is not None:
        runner_kwargs["episodes_per_piece"] = config["episodes_per_piece"] = int(episodes_per_piece)
    # Upper bound of the rows: every episode has at least one segment and at most max_steps steps.
    capacity = int(target) * episode_cap(task.max_steps, pieces if pieces is not None else spec)
    # A manifest without a later option is read with its default.
    defaults = dict(heuristic=dataclasses.asdict(HeuristicConfig()), task=dataclasses.asdict(TaskConfig()))
    writer = DatasetWriter(path, furniture=pieces if pieces is not None else spec, config=config, capacity=capacity,
                           overwrite=overwrite,
                           defaults=defaults)
    if writer.complete:
        return writer.open()

    counts = writer.counts
    done = (lambda c: c["segments"] >= num_segments) if num_segments is not None else \
        (lambda c: c["episodes"] >= num_episodes)
    start_time, start_episodes = time.perf_counter(), counts["episodes"]
    if backend == "ray":  # at most one episode per missing segment
        left = num_episodes - counts["episodes"] if num_episodes is not None else num_segments - counts["segments"]
        stream = RayEpisodeStream(runner_kwargs, counts["episodes"], num_workers, max_episodes=left,
                                  ray_address=ray_address, ray_init=ray_init)
    else:
        stream = _EpisodeStream(runner_kwargs, counts["episodes"], num_workers, start_method)
    # How this run went (kept in the manifest: resumed collections list one session per run).
    session = {"backend": backend, "num_workers": num_workers, "start_episode": start_episodes, "episodes": 0, "seconds": 0.0,
               "first_episode_seconds": None}
    writer.manifest.setdefault("sessions", []).append(session)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(target), initial=min(int(target), counts["segments" if num_segments else "episodes"]),
                   unit="seg" if num_segments else "ep", desc=f"collect {spec.name if spec else f'{len(pieces)} pieces'}", dynamic_ncols=True)
    batch, pending = [], {"episodes": 0, "segments": 0}
    try:
        while not done(_counts_plus(counts, pending)):
            rows = next(stream)
            if session["first_episode_seconds"] is None:
                session["first_episode_seconds"] = round(time.perf_counter() - start_time, 3)
            rows["segment"] += counts["segments"] + pending["segments"]
            batch.append(rows)
            pending["episodes"] += 1
            pending["segments"] += int(rows["segment"][-1] - rows["segment"][0]) + 1
            if len(batch) >= flush_every or done(_counts_plus(counts, pending)):
                session["episodes"] += len(batch)
                session["seconds"] = round(time.perf_counter() - start_time, 3)
                writer.append(torch.cat(batch))
                counts = writer.counts
                batch, pending = [], {"episodes": 0, "segments": 0}
            if bar is not None:
                c = _counts_plus(counts, pending)
                bar.n = min(int(target), c["segments" if num_segments else "episodes"])
                rate = (c["episodes"] - start_episodes) / max(1e-9, time.perf_counter() - start_time)
                success = counts["successes"] + sum(bool(r["next", "success"][-1]) for r in batch)
                bar.set_postfix(ep=c["episodes"], eps_per_s=f"{rate:.2f}",
                                success=f"{success / max(1, c['episodes']):.2f}", refresh=False)
                bar.refresh()
    finally:
        stream.close()
        if bar is not None:
            bar.close()
    return writer.finalize()


def _counts_plus(counts: dict, pending: dict) -> dict:
    # Committed counts plus the episodes and segments waiting for the next flush.
    return {"episodes": counts["episodes"] + pending["episodes"],
            "segments": counts["segments"] + pending["segments"]}

