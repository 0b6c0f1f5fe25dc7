"""The episodes the viewer records: a dataset's, or a policy's rolled out on a seeded initial state.

Both return a :class:`RecordedEpisode`: a flat ``[T]`` TensorDict in the dataset's keys
(``("observation", ...)`` the cell's own observations, ``"action"`` in the cell's action space,
``"skill"``, ``"segment"``, ``"timestep"``, ``("next", "reward")``, ...) with what else is known
of it (the simulated clock, camera frames, metrics), ready for
:func:`~torchrl_test.viz.recording.write_recording`.

Examples:
    >>> from torchrl_test.data.heuristics import HeuristicPolicy
    >>> from torchrl_test.evaluation import initial_state_list
    >>> states = initial_state_list("square_table", 1, seed=0)
    >>> recorded = policy_episode(HeuristicPolicy("square_table"), "square_table", states, max_steps=3,
    ...                           progress=False)
    >>> recorded.episode.shape, len(recorded.sim_time), recorded.frames
    (torch.Size([3]), 4, None)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_test.data.dataset import dataset_furniture, load_dataset, read_manifest
from torchrl_test.data.episodes import segment_ids
from torchrl_test.envs.furniture import FurnitureSpec, furniture_names, get_furniture
from torchrl_test.envs.rendering import render_frame
from torchrl_test.evaluation import (
    RAW_OBSERVATION_KEY,
    check_furniture,
    episode_cap,
    episode_metrics,
    furniture_name,
    make_eval_env,
)

__all__ = ["RecordedEpisode", "dataset_episode", "policy_episode", "rollout_episode"]


@dataclass
class RecordedEpisode:
    """One episode to record: ``episode`` (``[T]``, the dataset's keys), the ``furniture`` whose
    parts are drawn (a name or a spec; ``None``: unknown), the simulated clock (``T + 1`` values) and the
    camera's frames (``T + 1``, RGB ``[H, W, 3]``) when known, and the episode's metrics."""

    episode: TensorDictBase
    furniture: str | FurnitureSpec | None
    sim_time: list[float] | None = None
    frames: list[np.ndarray] | None = None
    metrics: dict = field(default_factory=dict)


def _episode_ids_text(ids: torch.Tensor) -> str:
    ids = torch.unique(ids)
    if ids.numel() and int(ids[-1] - ids[0]) + 1 == ids.numel():
        return f"episodes {int(ids[0])}-{int(ids[-1])} ({ids.numel()} episodes)"
    shown = ", ".join(str(int(i)) for i in ids[:10])
    return f"the {ids.numel()} episodes {shown}{', ...' if ids.numel() > 10 else ''}"


def _dataset_piece(manifest: dict) -> str | FurnitureSpec | None:
    """The piece a dataset holds: a registered one by name, another by the spec its manifest
    records, ``None`` when neither is known."""
    try:
        spec = dataset_furniture(manifest)
    except (KeyError, TypeError, ValueError):
        return None
    registered = spec.name in furniture_names() and get_furniture(spec.name) == spec
    return spec.name if registered else spec


def dataset_episode(path: str | Path, episode: int = 0, *, verify: bool = False) -> RecordedEpisode:
    """Episode ``episode`` (its ``"episode"`` entry) of the dataset at ``path``, in step order.

    The dataset is read in place (:func:`~torchrl_test.data.load_dataset`; ``verify`` recomputes
    its checksums, which reads every row). Raises :class:`FileNotFoundError` or
    :class:`~torchrl_test.data.DatasetError` for a path that holds no dataset and
    :class:`IndexError` for an episode it does not hold.

    Examples:
        >>> import tempfile
        >>> from torchrl_test.data import collect_dataset
        >>> path = tempfile.mkdtemp() + "/demo"
        >>> _ = collect_dataset(path, num_episodes=1, seed=0, progress=False)
        >>> recorded = dataset_episode(path, 0)
        >>> recorded.furniture, recorded.metrics["success"], recorded.episode["timestep"][:3].tolist()
        ('square_table', 1.0, [0, 1, 2])
        >>> try:
        ...     dataset_episode(path, 3)
        ... except IndexError as e:
        ...     print(e)
        episode 3 is not in the dataset: it holds episodes 0-0 (1 episodes)
    """
    manifest = read_manifest(path)
    data = load_dataset(path, verify=verify)[:]
    ids = data.get("episode")
    rows = torch.nonzero(ids == int(episode)).squeeze(-1)
    if rows.numel() == 0:
        raise IndexError(f"episode {episode} is not in the dataset: it holds {_episode_ids_text(ids)}")
    td = data[rows].exclude("index")
    td = td[torch.argsort(td.get("timestep"))].clone()
    return RecordedEpisode(td, _dataset_piece(manifest), metrics=episode_metrics(td, max_steps=td.shape[0]))


def rollout_episode(rollout: TensorDictBase, env_transform=None) -> TensorDictBase:
    """A rollout of a policy's env (:func:`~torchrl_test.evaluation.make_eval_env`) in the dataset's
    keys: the cell's own observations under ``"observation"`` (they are kept under
    :data:`~torchrl_test.evaluation.RAW_OBSERVATION_KEY` when the policy has an
    ``env_transform``), the action in the cell's space (the transform's inverse applied) and the
    skill segments (:func:`~torchrl_test.data.episodes.segment_ids`)."""
    out = rollout.clone(False)
    if env_transform is not None:
        for prefix in ((), ("next",)):
            out.set((*prefix, "observation"), rollout.get((*prefix, RAW_OBSERVATION_KEY)))
            out = out.exclude((*prefix, RAW_OBSERVATION_KEY))
        # the policy acts in its frame and standardization; a Compose inverts in reverse order
        acted = rollout.select("action", *[k for k in ("frame_rotation",) if k in rollout.keys()])
        out.set("action", env_transform.inv(acted.clone()).get("action"))
    out.set("segment", segment_ids(rollout.get("skill"), rollout.get(("next", "skill_done"))))
    return out


def policy_episode(policy: TensorDictModuleBase, furniture: str | FurnitureSpec, initial_states: Sequence[dict],
                   episode: int = 0, *, seed: int = 0, vision_noise: float | None = None,
                   max_steps: int | None = None, render: bool = False, width: int = 320, height: int = 240,
                   progress: bool | str = True) -> RecordedEpisode:
    """Roll ``policy`` out from ``initial_states[episode]`` of ``furniture`` (a registered name or a
    spec) for up to ``max_steps`` steps (``None``: the env's own cap) and return the episode.

    The env and the policy are seeded as :func:`~torchrl_test.evaluation.evaluate_policy` seeds
    the episode of that index (sensor noise ``seed``; a policy with ``reseed``, the heuristic,
    ``seed + episode``); the env applies the policy's ``env_transform``. The simulated clock is
    read before each action and after the last one; with ``render``, the fixed camera's
    ``width`` x ``height`` frame at the same instants (rendering needs an OpenGL backend:
    ``MUJOCO_GL=egl`` or ``osmesa``). ``progress`` shows a bar counting the steps (a string: its label).
    """
    check_furniture(furniture)
    if not 0 <= episode < len(initial_states):
        raise IndexError(f"episode {episode} is out of range: {len(initial_states)} initial states")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    transform = getattr(policy, "env_transform", None)
    env = make_eval_env(furniture, transform=transform, initial_states=[initial_states[episode]],
                        vision_noise=vision_noise, seed=seed, max_steps=max_steps)
    max_steps = episode_cap(env)
    if hasattr(policy, "reseed"):
        policy.reseed(seed + episode)
    if hasattr(policy, "reset"):
        policy.reset()
    clock, frames = [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_steps, desc=progress if isinstance(progress, str) else f"rollout {furniture_name(furniture)}",
                   unit="step", leave=False)

    def observe(env, td=None) -> None:
        clock.append(float(env.task.cell.data.time))
        if render:
            frames.append(render_frame(env, width=width, height=height))
        if bar is not None and td is not None:
            bar.update(1)

    try:
        with torch.no_grad():
            td = env.reset()
            observe(env)
            rollout = env.rollout(max_steps, policy, auto_reset=False, tensordict=td, break_when_any_done=True,
                                  callback=observe)
            observe(env, rollout[-1])  # EnvBase.rollout calls back between steps, not after the last one
    finally:
        if bar is not None:
            bar.close()
        env.close()
    return RecordedEpisode(rollout_episode(rollout, transform), furniture, sim_time=clock,
                           frames=frames if render else None, metrics=episode_metrics(rollout, max_steps=max_steps))
