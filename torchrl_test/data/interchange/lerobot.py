"""The offline dataset in LeRobot's dataset layout (v3.0), written with ``pyarrow``.

``lerobot`` itself cannot install beside the pinned torch (it needs ``torch<2.11``), and the
standalone ``lerobot-dataset`` reader imports ``torchvision``, whose registry wheels are CUDA
builds that do not load beside the CPU torch; so :func:`export_lerobot` writes the layout that
``lerobot-dataset`` 0.4.4 writes and reads, file for file::

    meta/info.json                                  codebase_version "v3.0", fps, features, counts, paths
    meta/stats.json                                 min, max, mean, std, count, q01..q99 per feature
    meta/tasks.parquet                              task strings (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: tasks, length, file and row
                                                    ranges, per-episode stats ("stats/<feature>/<stat>")
    data/chunk-000/file-000.parquet                 one row per frame, files of ~100 MB, whole episodes
    meta/torchrl_test.json                          this export's key map and per-step shapes

A frame is a step: each entry becomes the feature of its dotted name (``"observation.proprio"``,
``"action"``, ``"skill"``, ``"next.reward"``, ``"next.done"``: LeRobot's own names where it has
them), plus LeRobot's ``timestamp`` (``frame_index / fps``: a step is one commanded move, not a
fixed time), ``frame_index``, ``episode_index``, ``index`` and ``task_index``. The tasks are the
skills (:data:`~torchrl_test.skills.SKILL_NAMES`, ``task_index`` = the ``"skill"`` label), so a
language-conditioned LeRobot policy reads the skill as its instruction. Not carried: TorchRL's
``"index"``, and each ``("next", *K)`` whose value is ``K`` of the following frame (LeRobot keeps
one row per frame; the value after an episode's last step is the one lost). Features are
``Value`` columns (one number), fixed-size lists (vectors) or nested lists (``Array2D``..
``Array5D``, the tactile images), with the Hugging Face ``datasets`` schema in the files' metadata.

:func:`load_lerobot` reads such a directory back into a TensorDict with pyarrow. Needs
``pyarrow``: ``pip install 'torchrl_test[lerobot]'``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import NestedKey, TensorDict, TensorDictBase

from torchrl_test.data.dataset import DatasetError
from torchrl_test.data.interchange.common import (
    ExportDirectory,
    episode_ranges,
    key_name,
    name_key,
    next_twins,
    source_steps,
)
from torchrl_test.envs.observations import LAYOUTS
from torchrl_test.skills import SKILL_NAMES

__all__ = ["CODEBASE_VERSION", "export_lerobot", "load_lerobot"]

INSTALL_HINT = "pip install 'torchrl_test[lerobot]'"
CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
RECORD_PATH = "meta/torchrl_test.json"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
#: The features LeRobot adds to every frame.
DEFAULT_FEATURES = {name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in (
    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
    ("task_index", "int64"))}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_ARRAY_TYPES = {2: "Array2D", 3: "Array3D", 4: "Array4D", 5: "Array5D"}
_EPISODES_PER_WRITE = 100


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # the optional extra is missing
        raise ImportError(f"the LeRobot layout needs the pyarrow package: {INSTALL_HINT}") from e
    return pa, pq


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _lerobot_shape(shape: tuple[int, ...]) -> list[int]:
    return list(shape) if shape else [1]


def _names(key: tuple[str, ...], shape: tuple[int, ...]) -> list[str] | None:
    """Per-entry names of a vector observation (its named fields), else ``None``."""
    layout = LAYOUTS.get(key[1]) if len(key) == 2 and key[0] == "observation" else None
    if layout is None or shape != (layout.dim,):
        return None
    return [f.name if f.size == 1 else f"{f.name}.{i}" for f in layout.fields for i in range(f.size)]


def _hf_feature(feature: Mapping) -> dict:
    """The Hugging Face ``datasets`` feature LeRobot reads ``feature`` as (``datasets`` 4.x JSON)."""
    shape, value = feature["shape"], {"dtype": feature["dtype"], "_type": "Value"}
    if list(shape) == [1]:
        return value
    if len(shape) == 1:
        return {"feature": value, "length": shape[0], "_type": "List"}
    return {"shape": list(shape), "dtype": feature["dtype"], "_type": _ARRAY_TYPES[len(shape)]}


def _column(pa, array: np.ndarray, shape: list[int]):
    """The arrow column of ``array`` ``[N, *shape]``: values, a fixed-size list, or nested lists."""
    n = array.shape[0]
    if shape == [1]:
        return pa.array(array.reshape(n))
    column = pa.array(np.ascontiguousarray(array).reshape(-1))
    if len(shape) == 1:  # datasets' List(length=n)
        return pa.FixedSizeListArray.from_arrays(column, type=pa.list_(column.type, shape[0]))
    count = n * int(np.prod(shape))
    for size in reversed(shape):  # datasets' ArrayND storage: lists of lists, sizes unfixed
        count //= size
        column = pa.ListArray.from_arrays(pa.array(np.arange(count + 1, dtype=np.int32) * size), column,
                                          type=pa.list_(column.type))
    return column


def _numpy(column, shape: list[int]) -> np.ndarray:
    """The inverse of :func:`_column` for one (chunked) column."""
    import pyarrow as pa

    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(column)
    while pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or \
            pa.types.is_large_list(column.type):
        column = column.flatten()
    return column.to_numpy(zero_copy_only=False).reshape(n, *shape)


def _episode_stats(arrays: Mapping[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's per-episode statistics of each feature over its frames."""
    stats = {}
    for name, array in arrays.items():
        x = array.astype(np.float64)
        keep = x.ndim == 1  # one number per frame: LeRobot keeps a dimension of one
        stats[name] = {"min": x.min(0, keepdims=keep), "max": x.max(0, keepdims=keep),
                       "mean": x.mean(0, keepdims=keep), "std": x.std(0, keepdims=keep),
                       "count": np.array([x.shape[0]])}
        for q in QUANTILES:
            stats[name][f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0, keepdims=keep)
    return stats


class _DatasetStats:
    """The dataset's statistics from episode ones, count-weighted as LeRobot aggregates them."""

    def __init__(self):
        self.sums: dict[str, dict] = {}

    def add(self, stats: Mapping[str, Mapping[str, np.ndarray]]) -> None:
        for name, s in stats.items():
            count = float(s["count"][0])
            weighted = {"mean": s["mean"], "square": s["std"] ** 2 + s["mean"] ** 2,
                        **{k: v for k, v in s.items() if k.startswith("q")}}
            acc = self.sums.get(name)
            if acc is None:
                self.sums[name] = {"min": s["min"], "max": s["max"], "count": count,
                                   **{k: count * v for k, v in weighted.items()}}
                continue
            acc["min"], acc["max"] = np.minimum(acc["min"], s["min"]), np.maximum(acc["max"], s["max"])
            acc["count"] += count
            for k, v in weighted.items():
                acc[k] = acc[k] + count * v

    def result(self) -> dict[str, dict[str, list]]:
        out = {}
        for name, acc in self.sums.items():
            n = acc["count"]
            mean = acc["mean"] / n
            stats = {"min": acc["min"], "max": acc["max"], "mean": mean,
                     "std": np.sqrt(np.maximum(acc["square"] / n - mean ** 2, 0.0)), "count": np.array([int(n)]),
                     **{k: v / n for k, v in acc.items() if k.startswith("q")}}
            out[name] = {k: v.tolist() for k, v in stats.items()}
        return out


class _FileSeries:
    """Parquet files of whole groups of rows, a new file once one reaches ``limit_mb``."""

    def __init__(self, root: Path, pattern: str, limit_mb: float, chunks_size: int):
        self.root, self.pattern, self.limit, self.chunks_size = root, pattern, limit_mb * 2**20, chunks_size
        self.chunk = self.file = 0
        self.writer = None
        self.bytes = 0

    def place(self, nbytes: int) -> tuple[int, int]:
        """The ``(chunk, file)`` index the next ``nbytes`` go to (a new file past the limit)."""
        if self.writer is not None and self.bytes + nbytes > self.limit:
            self.close()
            self.chunk, self.file = (self.chunk + 1, 0) if self.file == self.chunks_size - 1 else \
                (self.chunk, self.file + 1)
        return self.chunk, self.file

    def write(self, table) -> None:
        """Append ``table`` to the file :meth:`place` chose."""
        _, pq = _pyarrow()
        if self.writer is None:
            path = self.root / self.pattern.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
            self.bytes = 0
        self.writer.write_table(table)
        self.bytes += table.nbytes

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _features(steps: TensorDictBase, ranges) -> dict[str, dict]:
    """LeRobot feature name -> ``{"key", "shape", "dtype", "names"}`` of each carried entry."""
    twins = next_twins(steps, ranges)
    features = {}
    for key in sorted(k if isinstance(k, tuple) else (k,) for k in steps.keys(True, True)):
        if key[0] == "next" and twins.get(key[1:]):
            continue  # the following frame holds it
        value = steps.get(key)
        if value.dtype not in (torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64,
                               torch.float16, torch.float32, torch.float64):
            raise DatasetError(f"{key} is of dtype {value.dtype}, which a LeRobot feature cannot hold")
        if len(value.shape) - 1 > 5:
            raise DatasetError(f"{key} has {len(value.shape) - 1} dimensions per step; LeRobot features have at most 5")
        name = key_name(key)
        if name in DEFAULT_FEATURES or "/" in name:
            raise DatasetError(f"{key}: its LeRobot feature name {name!r} is reserved or holds a '/'")
        shape = tuple(value.shape[1:])
        features[name] = {"key": list(key), "shape": list(shape), "dtype": _dtype_name(value.dtype),
                          "names": _names(key, shape)}
    return features


def export_lerobot(source, path: str | os.PathLike, *, fps: int = 10, robot_type: str | None = None,
                   episode_key: NestedKey = "episode", task: str = "assemble one furniture leg",
                   overwrite: bool = False, data_files_size_in_mb: float = 100, chunks_size: int = 1000) -> Path:
    """Write ``source`` in LeRobot's v3.0 layout into the directory ``path``; returns ``path``.

    Args:
        source: a dataset directory, a replay buffer or a flat ``[N]`` TensorDict of steps.
        path: the export's directory (LeRobot's ``root``): missing, empty, or a previous
            LeRobot export (with ``overwrite``).
        fps: the frame rate recorded in ``info.json`` (``timestamp = frame_index / fps``).
        robot_type: ``info.json``'s ``robot_type``.
        episode_key: the entry whose runs of equal ids are the episodes.
        task: every frame's task when the steps have no ``"skill"`` labels.
        overwrite: replace a previous LeRobot export at ``path``.
        data_files_size_in_mb, chunks_size: LeRobot's file size and files per chunk.

    Raises:
        DatasetError: a bad argument or an entry LeRobot cannot hold (named in the message),
        before anything is written. FileExistsError: ``path`` holds something else.
    """
    pa, _ = _pyarrow()
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise DatasetError(f"fps must be a positive integer (LeRobot's frame rate), got {fps!r}")
    steps, manifest = source_steps(source)
    ranges = episode_ranges(steps, episode_key)
    features = _features(steps, ranges)
    skills = steps.get("skill") if "skill" in steps.keys() else None
    if skills is not None and (skills.dtype != torch.int64 or skills.shape[1:] != () or
                               not bool(((skills >= 0) & (skills < len(SKILL_NAMES))).all())):
        raise DatasetError(f"'skill' must hold int64 labels in [0, {len(SKILL_NAMES)}) to name LeRobot's tasks")
    tasks = list(SKILL_NAMES) if skills is not None else [task]
    info_features = {name: {"dtype": f["dtype"], "shape": _lerobot_shape(tuple(f["shape"])), "names": f["names"]}
                     for name, f in features.items()} | DEFAULT_FEATURES
    hf_schema = {"huggingface": json.dumps({"info": {"features": {n: _hf_feature(f) for n, f in info_features.items()}}})}
    target = ExportDirectory(path, marker=INFO_PATH, overwrite=overwrite, what="LeRobot dataset")
    tmp = target.temporary()
    try:
        data = _FileSeries(tmp, DATA_PATH, data_files_size_in_mb, chunks_size)
        meta = _FileSeries(tmp, EPISODES_PATH, data_files_size_in_mb, chunks_size)
        totals, rows = _DatasetStats(), []
        for episode_index, (start, stop) in enumerate(ranges):
            episode = steps[start:stop]
            length = stop - start
            frame = np.arange(length, dtype=np.int64)
            arrays = {name: episode.get(tuple(f["key"])).numpy() for name, f in features.items()}
            task_index = skills[start:stop].numpy() if skills is not None else np.zeros(length, np.int64)
            arrays.update(timestamp=(frame / fps).astype(np.float32), frame_index=frame,
                          episode_index=np.full(length, episode_index, np.int64),
                          index=np.arange(start, stop, dtype=np.int64), task_index=task_index)
            table = pa.table({n: _column(pa, arrays[n], info_features[n]["shape"]) for n in info_features})
            chunk, file = data.place(table.nbytes)
            data.write(table.replace_schema_metadata(hf_schema))
            stats = _episode_stats(arrays)
            totals.add(stats)
            row = {"episode_index": episode_index, "tasks": [tasks[i] for i in sorted(set(task_index.tolist()))],
                   "length": length, "data/chunk_index": chunk, "data/file_index": file,
                   "dataset_from_index": start, "dataset_to_index": stop}
            row.update({f"stats/{n}/{k}": v.tolist() for n, s in stats.items() for k, v in s.items()})
            rows.append(row)
            if len(rows) == _EPISODES_PER_WRITE or episode_index == len(ranges) - 1:
                _write_episode_rows(pa, meta, rows)
                rows = []
        data.close()
        meta.close()
        _write_tasks(tmp / TASKS_PATH, tasks)
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(ranges),
                "total_frames": steps.shape[0], "total_tasks": len(tasks), "chunks_size": chunks_size,
                "data_files_size_in_mb": data_files_size_in_mb, "video_files_size_in_mb": 200, "fps": fps,
                "splits": {"train": f"0:{len(ranges)}"}, "data_path": DATA_PATH, "video_path": None,
                "features": info_features}
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
        (tmp / STATS_PATH).write_text(json.dumps(totals.result(), indent=4))
        twins = sorted(key_name(("next", *k)) for k, same in next_twins(steps, ranges).items() if same)
        record = {"format": "torchrl_test.lerobot_export", "version": 1,
                  "features": {n: {"key": f["key"], "shape": f["shape"]} for n, f in features.items()},
                  "not_carried": {"index": "TorchRL's replay-buffer index",
                                  **{t: "the following frame's entry" for t in twins}},
                  "dataset": None if manifest is None else {
                      "furniture": manifest["furniture"], "schema_version": manifest["schema_version"],
                      "sha256": manifest["checksums"]["sha256"]}}
        (tmp / RECORD_PATH).write_text(json.dumps(record, indent=4))
        return target.commit()
    except BaseException:
        target.discard()
        raise


def _write_episode_rows(pa, meta: _FileSeries, rows: list[dict]) -> None:
    """Episode rows into ``meta/episodes/``, each with the file it is in."""
    table = pa.Table.from_pylist(rows)
    chunk, file = meta.place(table.nbytes)
    meta.write(table.append_column("meta/episodes/chunk_index", pa.array([chunk] * len(rows), pa.int64()))
               .append_column("meta/episodes/file_index", pa.array([file] * len(rows), pa.int64())))


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes LeRobot's ``DataFrame({"task_index": ...}, index=tasks)``."""
    pa, pq = _pyarrow()
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def load_lerobot(path: str | os.PathLike, *, key_map: Mapping[str, NestedKey | None] | None = None) -> TensorDict:
    """The frames of a LeRobot v3.0 dataset directory as a flat ``[N]`` TensorDict.

    Each feature lands under ``key_map[name]`` (``None`` drops it); by default, an export's
    recorded key and per-step shape, or else the nested key of its dotted name. A
    :func:`export_lerobot` export comes back as the entries it carried (LeRobot's own frame
    columns are left out unless ``key_map`` names them). Video features are not decoded.
    """
    _pyarrow()
    import pyarrow.dataset as pads

    path = Path(path)
    if not (path / INFO_PATH).exists():
        raise DatasetError(f"{path} is not a LeRobot dataset directory: no {INFO_PATH}")
    info = json.loads((path / INFO_PATH).read_text())
    if not str(info.get("codebase_version", "")).startswith("v3."):
        raise DatasetError(f"{path / INFO_PATH}: codebase_version {info.get('codebase_version')!r}; this reader "
                           f"reads {CODEBASE_VERSION}")
    record = json.loads((path / RECORD_PATH).read_text()) if (path / RECORD_PATH).exists() else None
    features = info["features"]
    if record is not None:
        columns = {n: (tuple(f["key"]), f["shape"]) for n, f in record["features"].items()}
    else:
        columns = {n: (name_key(n), list(f["shape"]) if list(f["shape"]) != [1] else [])
                   for n, f in features.items() if f["dtype"] not in ("video", "image", "string")}
    unknown = sorted(set(key_map or {}) - set(features))
    if unknown:
        raise DatasetError(f"key_map names {unknown}, which {path} does not have; its features: {sorted(features)}")
    for name, key in (key_map or {}).items():
        if key is None:
            columns.pop(name, None)
        elif features[name]["dtype"] in ("video", "image", "string"):
            raise DatasetError(f"feature {name!r} is a {features[name]['dtype']}: this reader reads numbers only")
        else:
            shape = columns.get(name, (None, list(features[name]["shape"])))[1]
            columns[name] = ((key,) if isinstance(key, str) else tuple(key), shape)
    files = sorted((path / "data").glob("*/*.parquet"))
    if not files:
        raise DatasetError(f"{path / 'data'} holds no parquet files")
    table = pads.dataset([str(f) for f in files], format="parquet").to_table(columns=list(columns))
    td = TensorDict({}, [table.num_rows])
    for name, (key, shape) in columns.items():
        array = _numpy(table.column(name), list(shape))
        td.set(key, torch.from_numpy(np.array(array)))
    return td
