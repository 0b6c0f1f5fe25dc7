"""The offline dataset as a Minari dataset, and Minari datasets as TorchRL replay buffers.

:func:`export_minari` writes one Minari episode per dataset episode into an explicit directory
(never Minari's home folder), in any of Minari's storage formats, losslessly (no JPEG
encoding). Each array of a Minari episode is a *stream* with a name (its path in the episode)
and the entry it holds:

``observations/<m>``
    the ``("observation", m)`` modalities, a ``Dict`` observation space; ``T + 1`` rows: the
    observation of each step, then the last step's ``("next", "observation", m)``.
``actions``
    ``"action"``.
``rewards``, ``terminations``, ``truncations``
    ``("next", "reward" | "terminated" | "truncated")``, one value per step.
``infos/<name>``
    every other entry (skill labels, segment ids, goals, the reward-to-go, the privileged state,
    ``("next", "done" | "skill_done" | ...)``), under its dotted name. Like Gymnasium's infos
    they have ``T + 1`` rows aligned with the observations (row ``0`` the reset's, row ``t + 1``
    what step ``t`` returned): an entry ``K`` fills rows ``0..T-1`` (the last row repeats),
    ``("next", *K)`` rows ``1..T`` (row ``0`` is zeros), and a key stored both ways (the state,
    ``"timestep"``, ``"task_goal"``) fills all ``T + 1``; the name drops the ``"next"``.

A key stored both as ``K`` and ``("next", *K)`` must have ``("next", *K)`` at step ``t`` equal
to ``K`` at step ``t + 1`` within each episode (one stream holds both); TorchRL's replay-buffer
``"index"`` is not carried (a buffer sets it again). The export records its streams, per-step
shapes and the source's manifest in the Minari metadata (``"torchrl_test"``), from which
:func:`import_minari` rebuilds the same dataset directory (same checksums) and
:func:`minari_replay_buffer` the same steps.

A Minari dataset made elsewhere is read with TorchRL's names (those of
:class:`torchrl.data.datasets.MinariExperienceReplay`): ``observations`` -> ``"observation"``
and its ``("next", ...)`` twin, ``actions`` -> ``"action"``, rewards, terminations and
truncations under ``"next"`` with a trailing dimension of one, ``infos/<path>`` -> ``("info",
*path)`` and its twin, the Minari episode id as ``"episode"`` and ``("next", "done")`` as
terminated or truncated. A ``key_map`` (stream name -> the entry it fills at step ``t``, or
``None`` to drop it) changes any of these; :func:`minari_key_map` lists a dataset's defaults.

The ``minari`` package is optional: ``pip install 'torchrl_test[minari]'``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_test.data.dataset import (
    SCHEMA_VERSION,
    DatasetError,
    DatasetWriter,
    _quiet_torchrl,
    load_dataset,
)
from torchrl_test.data.interchange.common import (
    ExportDirectory,
    episode_ranges,
    key_name,
    next_twins,
    source_steps,
)

__all__ = ["MINARI_FORMATS", "MinariStream", "check_dataset_id", "export_minari", "import_minari",
           "minari_key_map", "minari_replay_buffer", "minari_to_tensordict", "open_minari"]

INSTALL_HINT = "pip install 'torchrl_test[minari]'"
#: Minari's storage formats.
MINARI_FORMATS = ("hdf5", "arrow", "parquet")
#: The Minari metadata entry where an export records its streams and source.
RECORD = "torchrl_test"
RECORD_FORMAT = "torchrl_test.minari_export"
#: The per-step streams every Minari episode has, and the entries an export puts there.
STEP_STREAMS = {"actions": ("action",), "rewards": ("next", "reward"), "terminations": ("next", "terminated"),
                "truncations": ("next", "truncated")}


def _minari():
    try:
        import minari
    except ImportError as e:  # the optional extra is missing
        raise ImportError(f"the Minari interchange needs the minari package: {INSTALL_HINT}") from e
    return minari


@dataclass(frozen=True)
class MinariStream:
    """One array of a Minari episode and the entry it fills.

    Args:
        name: its path in the episode (``"observations/proprio"``, ``"actions"``, ``"infos/skill"``).
        key: the entry it fills at step ``t``.
        rows: ``"step"`` (row ``t`` is step ``t``), ``"next"`` (row ``t + 1`` is step ``t``,
            row ``0`` the reset's) or ``"both"`` (rows ``0..T-1`` fill ``key``, rows ``1..T``
            its twin ``("next", *key)``).
        shape: the entry's per-step shape (``None``: as stored).
        dtype: the entry's dtype, e.g. ``"float32"`` (``None``: as stored).
    """

    name: str
    key: tuple[str, ...]
    rows: str
    shape: tuple[int, ...] | None = None
    dtype: str | None = None

    def record(self) -> dict:
        return {"name": self.name, "key": list(self.key), "rows": self.rows,
                "shape": None if self.shape is None else list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_record(cls, record: Mapping) -> MinariStream:
        shape = record.get("shape")
        return cls(record["name"], tuple(record["key"]), record["rows"], None if shape is None else tuple(shape),
                   record.get("dtype"))

    def keys(self) -> list[tuple[str, ...]]:
        """The entries the stream fills."""
        return [self.key, ("next", *self.key)] if self.rows == "both" else [self.key]


def _as_key(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


# -- export --------------------------------------------------------------------------------------
def _export_streams(steps: TensorDictBase, ranges: list[tuple[int, int]]) -> list[MinariStream]:
    keys = [_as_key(k) for k in steps.keys(True, True)]
    twins = next_twins(steps, ranges)
    for key, same in twins.items():
        if not same:
            raise DatasetError(f"{('next', *key)} is not {key} of the following step within an episode: Minari keeps "
                               f"one stream of {key_name(key)!r} per episode, so it cannot hold both")
    streams = [_stream(steps, name, key, "step") for name, key in STEP_STREAMS.items() if key in keys]
    missing = sorted(set(STEP_STREAMS) - {s.name for s in streams})
    if missing:
        raise DatasetError(f"the steps have no {[STEP_STREAMS[m] for m in missing]} entries for Minari's {missing}")
    taken = set(STEP_STREAMS.values())
    for key in sorted(keys):
        if key in taken or (key[0] == "next" and key[1:] in twins):
            continue
        root = key[1:] if key[0] == "next" else key
        rows = "both" if key in twins else "next" if key[0] == "next" else "step"
        observed = root[0] == "observation"
        name = "/".join(("observations", *root[1:])) if observed else f"infos/{key_name(root)}"
        if observed and rows != "both":
            raise DatasetError(f"{key} has no {('next', *root) if rows == 'step' else root} twin: Minari's "
                               "observations have one row more than the steps")
        streams.append(_stream(steps, name, key, rows))
    if not any(_is_observation(s) for s in streams):
        raise DatasetError("the steps have no 'observation' entries for Minari's observations")
    return streams


def _stream(steps: TensorDictBase, name: str, key: tuple[str, ...], rows: str) -> MinariStream:
    value = steps.get(key)
    return MinariStream(name, key, rows, tuple(value.shape[1:]), str(value.dtype).removeprefix("torch."))


def _is_observation(stream: MinariStream) -> bool:
    return stream.name == "observations" or stream.name.startswith("observations/")


def _box(shape, dtype: torch.dtype, low=None, high=None) -> gym.spaces.Box:
    np_dtype = torch.empty((), dtype=dtype).numpy().dtype
    if np_dtype == np.bool_:
        low, high = 0, 1
    elif np.issubdtype(np_dtype, np.integer):
        info = np.iinfo(np_dtype)
        low, high = info.min, info.max
    elif low is None:
        low, high = -np.inf, np.inf
    return gym.spaces.Box(low, high, tuple(shape), np_dtype)


def _dict_space(tree) -> gym.Space:
    return gym.spaces.Dict({k: _dict_space(v) for k, v in tree.items()}) if isinstance(tree, dict) else tree


def _nest(flat: Mapping[str, object]) -> dict:
    out: dict = {}
    for path, value in flat.items():
        parts = path.split("/")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def _stream_rows(episode: TensorDictBase, stream: MinariStream) -> np.ndarray:
    """The rows of ``stream`` for one episode's steps (``T`` or ``T + 1`` of them)."""
    value = episode.get(stream.key)
    if stream.name in ("rewards", "terminations", "truncations"):
        if value[0].numel() != 1:
            raise DatasetError(f"{stream.key} holds {value[0].numel()} values per step; Minari's {stream.name} hold one")
        return value.reshape(-1).numpy()
    if stream.name == "actions":
        return value.numpy()
    if stream.rows == "both":
        rows = torch.cat([value, episode.get(("next", *stream.key))[-1:]])
    elif stream.rows == "step":
        rows = torch.cat([value, value[-1:]])
    else:
        rows = torch.cat([torch.zeros_like(value[:1]), value])
    if stream.name.startswith("infos/") and rows.dim() == 1:
        rows = rows.unsqueeze(-1)  # minari 0.5.4's arrow reader cannot decode per-step scalars in infos
    return rows.numpy()


def _episode_buffers(steps: TensorDictBase, ranges, streams: list[MinariStream]) -> Iterator:
    from minari.data_collector import EpisodeBuffer

    for episode_id, (start, stop) in enumerate(ranges):
        episode = steps[start:stop]
        arrays = {s.name: _stream_rows(episode, s) for s in streams}
        nested = _nest(arrays)
        yield EpisodeBuffer(id=episode_id, observations=nested["observations"], actions=arrays["actions"],
                            rewards=arrays["rewards"], terminations=arrays["terminations"],
                            truncations=arrays["truncations"], infos=nested.get("infos"))


def check_dataset_id(dataset_id: str) -> None:
    """Raise :class:`~torchrl_test.data.DatasetError` unless ``dataset_id`` is a Minari id."""
    _minari()
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise DatasetError(f"dataset_id={dataset_id!r} is not a Minari dataset id: '<name>-v<version>', e.g. "
                           "'square_table-v0' (by default the directory's name)") from None


def export_minari(source, path: str | os.PathLike, *, dataset_id: str | None = None, data_format: str = "hdf5",
                  episode_key: NestedKey = "episode", overwrite: bool = False, description: str | None = None):
    """Write ``source`` as a Minari dataset in the directory ``path``; returns the ``MinariDataset``.

    The directory is laid out as Minari lays out ``<MINARI_DATASETS_PATH>/<dataset_id>``
    (``path/data/``), so ``minari.load_dataset(dataset_id)`` finds it under ``path``'s parent
    when the id is the directory's name; :func:`open_minari` opens it from any path.

    Args:
        source: a dataset directory, a replay buffer or a flat ``[N]`` TensorDict of steps.
        path: the export's directory: missing, empty, or a previous Minari export (with ``overwrite``).
        dataset_id: the Minari id, ``<name>-v<version>`` (default: ``path``'s name).
        data_format: Minari's storage format, one of :data:`MINARI_FORMATS`.
        episode_key: the entry whose runs of equal ids are the episodes.
        overwrite: replace a previous Minari export at ``path``.
        description: the dataset's description in its metadata.

    Raises:
        DatasetError: a bad argument or a source Minari cannot hold (named in the message),
        before anything is written. FileExistsError: ``path`` holds something else.
    """
    minari = _minari()
    from minari.dataset.minari_storage import MinariStorage

    path = Path(path)
    dataset_id = path.name if dataset_id is None else dataset_id
    check_dataset_id(dataset_id)
    if data_format not in MINARI_FORMATS:
        raise DatasetError(f"data_format={data_format!r} is not a Minari storage format; choose one of {MINARI_FORMATS}")
    steps, manifest = source_steps(source)
    ranges = episode_ranges(steps, episode_key)
    streams = _export_streams(steps, ranges)
    target = ExportDirectory(path, marker="data/metadata.json", overwrite=overwrite, what="Minari dataset")
    actions = steps.get(STEP_STREAMS["actions"])
    bounded = actions.is_floating_point() and bool(actions.abs().max() <= 1)
    observation_space = _dict_space(_nest({s.name: _box(s.shape, steps.get(s.key).dtype) for s in streams
                                           if _is_observation(s)})["observations"])
    action_space = _box(actions.shape[1:], actions.dtype, *((-1.0, 1.0) if bounded else ()))
    record = {"format": RECORD_FORMAT, "version": 1, "episode_key": list(_as_key(episode_key)),
              "streams": [s.record() for s in streams], "dataset": None if manifest is None else {
                  "furniture": manifest["furniture"], "config": manifest["config"],
                  "schema_version": manifest["schema_version"], "sha256": manifest["checksums"]["sha256"]}}
    tmp = target.temporary()
    try:
        storage = MinariStorage.new(tmp / "data", observation_space=observation_space, action_space=action_space,
                                    data_format=data_format, jpeg_encoding=False)
        storage.update_metadata({
            "dataset_id": dataset_id, "minari_version": minari.__version__, "algorithm_name": "torchrl_test",
            "description": description or ("torchrl_test offline dataset" + (
                f" ({manifest['furniture']}, schema {manifest['schema_version']})" if manifest else "")),
            RECORD: record})
        storage.update_episodes(_episode_buffers(steps, ranges, streams))
        target.commit()
    except BaseException:
        target.discard()
        raise
    return minari.MinariDataset(path / "data")


# -- import --------------------------------------------------------------------------------------
def open_minari(dataset):
    """A ``MinariDataset`` from itself, its directory (holding ``data/``) or its ``data/`` directory."""
    minari = _minari()
    if isinstance(dataset, minari.MinariDataset):
        return dataset
    if not isinstance(dataset, (str, os.PathLike)):
        raise TypeError(f"dataset must be a MinariDataset or its directory, got {type(dataset).__name__}")
    path = Path(dataset)
    if not path.exists():
        raise FileNotFoundError(f"no Minari dataset at {path}: the directory does not exist")
    data = path / "data" if (path / "data" / "metadata.json").exists() else path
    if not (data / "metadata.json").exists():
        raise DatasetError(f"{path} is not a Minari dataset directory: no data/metadata.json")
    return minari.MinariDataset(data)


def _space_streams(space: gym.Space, name: str, key: tuple[str, ...], rows: str) -> list[MinariStream]:
    if isinstance(space, gym.spaces.Dict):
        return [s for k, sub in space.spaces.items() for s in _space_streams(sub, f"{name}/{k}", (*key, k), rows)]
    if isinstance(space, gym.spaces.Tuple):
        return [s for i, sub in enumerate(space.spaces) for s in _space_streams(sub, f"{name}/{i}", (*key, str(i)), rows)]
    return [MinariStream(name, key, rows)]


def _info_names(infos: Mapping, prefix: str = "infos") -> list[str]:
    names = []
    for k, v in infos.items():
        names += _info_names(v, f"{prefix}/{k}") if isinstance(v, Mapping) else [f"{prefix}/{k}"]
    return names


def _record(dataset) -> dict | None:
    record = dataset.storage.metadata.get(RECORD)
    return record if isinstance(record, dict) and record.get("format") == RECORD_FORMAT else None


def _streams(dataset, key_map: Mapping[str, NestedKey | None] | None) -> list[MinariStream]:
    record = _record(dataset)
    if record is not None:
        streams = [MinariStream.from_record(r) for r in record["streams"]]
    else:
        streams = [*_space_streams(dataset.observation_space, "observations", ("observation",), "both"),
                   *_space_streams(dataset.action_space, "actions", ("action",), "step")]
        streams += [MinariStream(name, key, "step", (1,)) for name, key in STEP_STREAMS.items() if name != "actions"]
        if dataset.total_episodes:
            first = next(iter(dataset.iterate_episodes([dataset.episode_indices[0]])))
            streams += [MinariStream(n, ("info", *n.split("/")[1:]), "both") for n in _info_names(first.infos or {})]
    names = [s.name for s in streams]
    unknown = sorted(set(key_map or {}) - set(names))
    if unknown:
        raise DatasetError(f"key_map names {unknown}, which the Minari dataset does not have; its streams: {names}")
    out = []
    for s in streams:
        if key_map and s.name in key_map:
            if key_map[s.name] is None:
                continue
            s = replace(s, key=_as_key(key_map[s.name]))
        out.append(s)
    keys = [k for s in out for k in s.keys()]
    repeated = sorted({key_name(k) for k in keys if keys.count(k) > 1})
    if repeated:
        raise DatasetError(f"key_map fills {repeated} from more than one stream")
    return out


def minari_key_map(dataset) -> dict[str, NestedKey]:
    """The default key map of a Minari dataset: stream name -> the entry it fills at step ``t``."""
    dataset = open_minari(dataset)
    return {s.name: s.key for s in _streams(dataset, None)}


def _lookup(episode, name: str):
    head, *path = name.split("/")
    value = {"observations": episode.observations, "actions": episode.actions, "rewards": episode.rewards,
             "terminations": episode.terminations, "truncations": episode.truncations,
             "infos": episode.infos or {}}[head]
    for part in path:
        value = value[int(part)] if isinstance(value, (tuple, list)) else value[part]
    return value


def _episode_steps(episode, streams: list[MinariStream]) -> TensorDict:
    steps = len(episode)
    td = TensorDict({}, [steps])
    for s in streams:
        array = np.array(_lookup(episode, s.name))  # a writable copy
        if array.dtype.kind not in "biuf":
            raise DatasetError(f"Minari stream {s.name!r} holds {array.dtype} values, not numbers; drop it with "
                               f"key_map={{{s.name!r}: None}}")
        rows = torch.from_numpy(array)
        if s.rows != "step" and rows.shape[0] == steps:  # an info not given at reset (as TorchRL reads it)
            rows = torch.cat([torch.zeros_like(rows[:1]), rows])
        need = steps if s.rows == "step" else steps + 1
        if rows.shape[0] < need:
            raise DatasetError(f"Minari stream {s.name!r} of episode {episode.id} has {rows.shape[0]} rows for "
                               f"{steps} steps")
        parts = {"step": [(s.key, rows[:steps])], "next": [(s.key, rows[1:need])],
                 "both": [(s.key, rows[:steps]), (("next", *s.key), rows[1:need])]}[s.rows]
        for key, value in parts:
            if s.shape is not None:
                value = value.reshape(steps, *s.shape)
            td.set(key, value.to(getattr(torch, s.dtype)) if s.dtype is not None else value)
    landed = set(td.keys(True, True))
    if "episode" not in landed:
        td.set("episode", torch.full((steps,), int(episode.id), dtype=torch.int64))
    if ("next", "done") not in landed and {("next", "terminated"), ("next", "truncated")} <= landed:
        td.set(("next", "done"), td.get(("next", "terminated")) | td.get(("next", "truncated")))
    return td


def _iterate_steps(dataset, streams, skip: int = 0) -> Iterator[TensorDict]:
    for episode in dataset.iterate_episodes(dataset.episode_indices[skip:]):
        yield _episode_steps(episode, streams)


def minari_to_tensordict(dataset, *, key_map: Mapping[str, NestedKey | None] | None = None) -> TensorDict:
    """Every step of a Minari dataset (or its directory) as one flat ``[N]`` TensorDict, episodes
    in order; ``key_map`` renames or drops streams (module docstring)."""
    dataset = open_minari(dataset)
    streams = _streams(dataset, key_map)
    return torch.cat(list(_iterate_steps(dataset, streams)), 0)


def minari_replay_buffer(dataset, *, key_map: Mapping[str, NestedKey | None] | None = None,
                         scratch_dir: str | os.PathLike | None = None, batch_size: int | None = None, sampler=None,
                         transform=None) -> TensorDictReplayBuffer:
    """A Minari dataset (or its directory) as a :class:`~torchrl.data.TensorDictReplayBuffer`.

    Its steps are stored episode after episode with their ``"episode"`` ids, so
    ``SliceSampler(traj_key="episode")`` samples whole-episode slices. The storage is a
    :class:`~torchrl.data.LazyMemmapStorage` in ``scratch_dir`` if given, else in memory.
    """
    dataset = open_minari(dataset)
    streams = _streams(dataset, key_map)
    capacity = max(1, int(dataset.total_steps))
    storage = LazyMemmapStorage(capacity, scratch_dir=scratch_dir) if scratch_dir is not None \
        else LazyTensorStorage(capacity)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size, transform=transform)
    with _quiet_torchrl():
        for steps in _iterate_steps(dataset, streams):
            rb.extend(steps)
    return rb


def import_minari(dataset, path: str | os.PathLike, *, key_map: Mapping[str, NestedKey | None] | None = None,
                  furniture: str | None = None, config: dict | None = None, overwrite: bool = False,
                  flush_every: int = 64) -> TensorDictReplayBuffer:
    """Write a Minari dataset into the dataset directory ``path``; returns :func:`load_dataset` of it.

    A dataset that :func:`export_minari` wrote comes back as the dataset it was exported from
    (its furniture and configuration from the export's record, the same rows and checksums);
    another needs ``furniture``, ``config`` and the dataset's keys (``key_map``). The directory
    follows :class:`~torchrl_test.data.DatasetWriter`'s rules: an interrupted import resumes, a
    finished one is reopened, another dataset there needs ``overwrite``.
    """
    dataset = open_minari(dataset)
    record = _record(dataset)
    source = (record or {}).get("dataset") or {}
    if source and source.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"the Minari dataset {dataset.id} was exported from a dataset of schema version "
                           f"{source.get('schema_version')}; this torchrl_test reads version {SCHEMA_VERSION}")
    furniture = furniture if furniture is not None else source.get("furniture")
    config = config if config is not None else source.get("config")
    if furniture is None or config is None:
        raise DatasetError(f"the Minari dataset {dataset.id} was not exported from a torchrl_test dataset: pass its "
                           "furniture= and config= (or read it with minari_replay_buffer)")
    streams = _streams(dataset, key_map)
    writer = DatasetWriter(path, furniture=furniture, config=config, capacity=max(1, int(dataset.total_steps)),
                           overwrite=overwrite)
    if not writer.complete:
        batch = []
        for steps in _iterate_steps(dataset, streams, skip=int(writer.counts["episodes"])):
            batch.append(steps)
            if len(batch) == flush_every:
                writer.append(torch.cat(batch, 0))
                batch = []
        if batch:
            writer.append(torch.cat(batch, 0))
        writer.finalize()
    return load_dataset(path)
