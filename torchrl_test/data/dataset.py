"""The offline dataset on disk: a memmap replay buffer and its manifest.

A dataset directory holds::

    manifest.json      format, schema version and schema (key -> per-step shape, dtype),
                       counts, seeds and configuration, software versions, files, checksums
    data/              the LazyMemmapStorage of the TensorDictReplayBuffer (one .memmap per key)
    collecting/        only while a collection runs: the storage being written

The manifest is the single source of truth: it is replaced atomically after each committed
batch of episodes, once the storage it declares is flushed to disk (every file and directory
fsynced), so after any interruption, a power loss included, the storage holds exactly the
committed rows plus, possibly, rows of a partial batch that a resume overwrites. A finished collection copies the
committed rows into ``data/`` at their exact size, records their checksums and only then marks
the manifest ``"complete"``.

Every step is one row. Keys (shapes are per step): ``("observation", "proprio" [17] | "vision"
[28] | "tactile" [2, 4, 9, 7])`` and the same under ``"next"``; ``"action"`` [7];
``("state", "leg_pose" [7] | "top_pose" [7] | "thread_depth" [1] | "achieved" [16])`` and under
``"next"``; ``"skill"``, ``"next_skill"``, ``"segment"``, ``"episode"``, ``"timestep"``,
``"furniture"`` (int64 []); ``"goal"`` [16] (the segment's goal ``g_t``); ``"task_goal"`` [16];
``"return_to_go"`` [1]; under ``"next"``: ``"reward"``, ``"task_reward"`` [1], ``"skill_done"``,
``"success"``, ``"done"``, ``"terminated"``, ``"truncated"``, ``"diverged"`` (bool [1]),
``"safety"`` (int64 [1]), ``"timestep"``; and TorchRL's ``"index"``.

Examples:
    >>> import tempfile
    >>> from torchrl_test.data import collect_dataset, load_dataset, read_manifest
    >>> path = tempfile.mkdtemp() + "/demo"
    >>> _ = collect_dataset(path, num_episodes=1, seed=0, progress=False)
    >>> rb = load_dataset(path, furniture="square_table", batch_size=4)
    >>> rb.sample()["goal"].shape
    torch.Size([4, 16])
    >>> read_manifest(path)["counts"]["episodes"]
    1
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.metadata
import json
import logging
import math
import platform
import shutil
import warnings
import zlib
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from torchrl_test._atomic import fsync_tree, write_json_atomically
from torchrl_test.envs.furniture import FurnitureSpec, Hole, furniture_names, get_furniture
from torchrl_test.skills import SKILL_NAMES

__all__ = ["DatasetError", "SCHEMA_VERSION", "SIMULATION_PACKAGES", "REQUIRED_KEYS", "FURNITURE_IDS", "furniture_id",
           "resolve_furniture", "spec_to_dict", "spec_from_dict", "dataset_furniture",
           "read_manifest", "load_dataset", "dataset_checksum", "simulation_versions", "DatasetWriter"]

FORMAT = "torchrl_test.offline_dataset"
#: Bumped whenever what a key means changes. 2: ``("observation", "vision")`` holds the target
#: hole's pose where version 1 held the top's (a model trained on one cannot act on the other).
#: 3: ``vision`` ends with the hole's position relative to the tool (19 numbers, was 16).
#: 4: then the tracked leg's tip and axis in the hole frame (25). 5: then the tracked tip's offset
#: to the hole in the world frame (28). 6: ``proprio`` ends with the wrist's twist (17, was 16).
#: 7: an adjust ends with the open fingers back around the bar; the regrasp's close is screw's
#: first step (``skill`` and ``skill_done`` labels), and the leg carries side tags (``vision``).
#: 8: ``vision`` starts with the leg's estimated position relative to the tool (was the world's),
#: and its entries 22-25 hold the world-frame turn of the tracked leg's axis onto the hole's
#: (were the axis in the hole frame). 9: the reward is ``-1 - d + 1[beta]`` (time penalty and
#: arrival bonus 1, were 0.1 and 5) and ``return_to_go`` sums it to the segment's end (was the
#: episode's).
SCHEMA_VERSION = 9
MANIFEST = "manifest.json"
DATA_DIR = "data"
COLLECT_DIR = "collecting"
_CHUNK = 4096
#: The packages whose release decides which episodes a seed gives: mujoco 4.0.1 and 4.1.0 step
#: the same seeded collection into different contacts (docs/results.rst, "The pinned simulator").
SIMULATION_PACKAGES = ("mujoco", "dm-control")

#: Keys every dataset has (the downstream stages read them), in the manifest's "a.b" notation.
REQUIRED_KEYS: tuple[str, ...] = (
    "observation.proprio", "observation.vision", "observation.tactile", "action",
    "state.achieved", "skill", "next_skill", "segment", "episode", "timestep", "furniture", "goal",
    "return_to_go", "next.state.achieved", "next.reward", "next.skill_done", "next.success", "next.done",
    "next.terminated", "next.truncated",
)

#: Stable ids of the built-in furniture in the ``"furniture"`` key.
FURNITURE_IDS = {"square_table": 0, "stool": 1}

_MANIFEST_FIELDS = ("format", "schema_version", "status", "furniture", "config", "counts", "storage")


class DatasetError(ValueError):
    """A dataset directory that cannot be read or written as asked; the message names the file or key."""


#: How a user's piece becomes nameable (the end of every unknown-furniture error).
REGISTER_HINT = ("register a piece with torchrl_test.envs.register_furniture(FurnitureSpec(...)) in a module of "
                 "yours, and name that module on a recipe's command line (furniture_module=my_pieces) so it is "
                 "imported before any furniture name is read")


def resolve_furniture(furniture: str | FurnitureSpec, *, field: str = "furniture") -> FurnitureSpec:
    """The :class:`~torchrl_test.envs.furniture.FurnitureSpec` that ``furniture`` names (a spec
    passes through), read from the registry; an unknown name raises a ``ValueError`` that lists
    the registered pieces and says how to register one, anything else a ``TypeError`` naming
    ``field``.

    Examples:
        >>> resolve_furniture("stool").name
        'stool'
        >>> try:
        ...     resolve_furniture("chair")
        ... except ValueError as e:
        ...     print(str(e).startswith("unknown furniture 'chair'; registered furniture: ["), "furniture_module=" in str(e))
        True True
    """
    if isinstance(furniture, FurnitureSpec):
        return furniture
    if not isinstance(furniture, str):
        raise TypeError(f"{field} must be a furniture name or a FurnitureSpec, got {furniture!r} "
                        f"({type(furniture).__name__})")
    if furniture not in furniture_names():
        raise ValueError(f"unknown furniture {furniture!r}; registered furniture: {furniture_names()}. To use "
                         f"another piece, {REGISTER_HINT}")
    return get_furniture(furniture)


def spec_to_dict(spec: FurnitureSpec) -> dict:
    """``spec`` as a JSON-ready dict of its fields (:func:`dataclasses.asdict`; holes as dicts);
    :func:`spec_from_dict` rebuilds it.

    Examples:
        >>> from torchrl_test.envs.furniture import get_furniture
        >>> d = spec_to_dict(get_furniture("stool"))
        >>> d["name"], sorted(d["holes"][0])
        ('stool', ['tilt', 'tilt_direction', 'x', 'y'])
        >>> spec_from_dict(json.loads(json.dumps(d))) == get_furniture("stool")
        True
    """
    if not isinstance(spec, FurnitureSpec):
        raise TypeError(f"spec_to_dict expects a FurnitureSpec, got {type(spec).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(spec)))


def _fields_of(cls, data: Mapping, where: str) -> dict:
    if not isinstance(data, Mapping):
        raise TypeError(f"{where} must be a dict of {cls.__name__} fields, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{where}: {cls.__name__} has no field {unknown[0]!r} (fields: {names})")
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in data
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"{where}: the {cls.__name__} field {missing[0]!r} is missing")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}


def spec_from_dict(data: Mapping) -> FurnitureSpec:
    """The :class:`~torchrl_test.envs.furniture.FurnitureSpec` of a :func:`spec_to_dict` dict (as a
    JSON file reads it back: lists for tuples), validated; an unknown or missing field raises a
    ``ValueError`` naming it.

    Examples:
        >>> spec_from_dict({"name": "x"})
        Traceback (most recent call last):
        ...
        ValueError: furniture spec: the FurnitureSpec field 'top_size' is missing
    """
    fields = _fields_of(FurnitureSpec, data, "furniture spec")
    if "holes" in fields:
        fields["holes"] = tuple(Hole(**_fields_of(Hole, h, f"furniture spec holes[{i}]")) if isinstance(h, Mapping)
                                else h for i, h in enumerate(fields["holes"]))
    return FurnitureSpec(**fields)


def _spec_identity(spec_dict: Mapping) -> dict:
    """The fields of a :func:`spec_to_dict` dict that tell two pieces apart (those a spec compares)."""
    compared = {f.name for f in dataclasses.fields(FurnitureSpec) if f.compare}
    return {k: v for k, v in spec_dict.items() if k in compared}


def dataset_furniture(manifest: Mapping) -> FurnitureSpec | list[FurnitureSpec]:
    """The piece a dataset holds, from its manifest (:func:`read_manifest`): a built-in by its name,
    any other piece as its recorded spec (so it need not be registered to be read), else the
    registered spec of that name; the list of its pieces for a dataset of several.

    Examples:
        >>> dataset_furniture({"furniture": "square_table"}).name
        'square_table'
    """
    name, recorded = manifest["furniture"], manifest.get("furniture_spec")
    if isinstance(name, list):
        return [dataset_furniture({"furniture": n, "furniture_spec": r})
                for n, r in zip(name, recorded or [None] * len(name), strict=True)]
    if recorded is not None and name not in FURNITURE_IDS:
        return spec_from_dict(recorded)
    return resolve_furniture(name)


def furniture_id(name: str | FurnitureSpec) -> int:
    """The int64 id stored in ``"furniture"`` (of a name or a spec's name): fixed for built-ins, a
    stable hash otherwise.

    Examples:
        >>> furniture_id("square_table"), furniture_id("stool")
        (0, 1)
    """
    if isinstance(name, FurnitureSpec):
        name = name.name
    if name in FURNITURE_IDS:
        return FURNITURE_IDS[name]
    return 2 + zlib.crc32(name.encode()) % (2**31)


def _key_name(key) -> str:
    return key if isinstance(key, str) else ".".join(key)


def _leaves(td: TensorDictBase):
    return sorted(((_key_name(k), v) for k, v in td.items(include_nested=True, leaves_only=True)),
                  key=lambda kv: kv[0])


def _schema_of(td: TensorDictBase) -> dict:
    return {name: {"shape": list(v.shape[1:]), "dtype": str(v.dtype).replace("torch.", "")}
            for name, v in _leaves(td)}


def dataset_checksum(td: TensorDictBase, rows: int | None = None) -> tuple[str, dict[str, str]]:
    """SHA-256 of the first ``rows`` rows of every leaf (read in chunks), and of all of them.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"a": torch.arange(3)}, [3])
        >>> total, per_key = dataset_checksum(td)
        >>> total == dataset_checksum(td.clone())[0], sorted(per_key)
        (True, ['a'])
    """
    rows = td.shape[0] if rows is None else rows
    per_key = {}
    for name, value in _leaves(td):
        h = hashlib.sha256(f"{name}:{value.dtype}:{list(value.shape[1:])}".encode())
        for start in range(0, rows, _CHUNK):
            h.update(value[start:min(rows, start + _CHUNK)].contiguous().numpy().tobytes())
        per_key[name] = h.hexdigest()
    total = hashlib.sha256("".join(f"{k}={v};" for k, v in sorted(per_key.items())).encode()).hexdigest()
    return total, per_key


def simulation_versions(manifest: dict | None = None) -> dict[str, str]:
    """The releases of :data:`SIMULATION_PACKAGES` installed (or recorded in ``manifest``; ``{}``
    for a manifest that recorded none).

    Examples:
        >>> sorted(simulation_versions())
        ['dm-control', 'mujoco']
        >>> simulation_versions({"versions": {"mujoco": "4.0.1", "dm-control": "1.0.52", "torch": "2.13.0"}})
        {'mujoco': '4.0.1', 'dm-control': '1.0.52'}
    """
    versions = software_versions() if manifest is None else manifest.get("versions", {})
    return {k: versions[k] for k in SIMULATION_PACKAGES if k in versions}


def _named(versions: dict[str, str]) -> str:
    return ", ".join(f"{k} {v}" for k, v in versions.items())


def software_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for package in ("torchrl_test", "torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            out[package] = "unknown"
    return out


@contextlib.contextmanager
def _quiet_torchrl():
    # LazyMemmapStorage logs an INFO line when it allocates; keep progress output clean.
    logger = logging.getLogger("torchrl")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


def read_manifest(path: str | Path) -> dict:
    """The validated manifest of the dataset directory ``path``.

    Raises :class:`FileNotFoundError` for a missing directory and :class:`DatasetError` for a
    directory without a manifest, a corrupt one, or one of another schema version.

    Examples:
        >>> import tempfile
        >>> try:
        ...     read_manifest(tempfile.mkdtemp())
        ... except DatasetError as e:
        ...     print(str(e).split(":")[-1].strip())
        no manifest.json (create one with recipes/collect.py)
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {path}: the directory does not exist")
    if not path.is_dir():
        raise DatasetError(f"{path} is not a dataset directory: it is a file")
    file = path / MANIFEST
    if not file.exists():
        raise DatasetError(f"{path} is not a dataset directory: no {MANIFEST} (create one with recipes/collect.py)")
    try:
        manifest = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"corrupt manifest {file}: {e}") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"corrupt manifest {file}: expected a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != FORMAT:
        raise DatasetError(f"corrupt manifest {file}: 'format' is {manifest.get('format')!r}, expected {FORMAT!r}")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{file}: dataset schema version {version!r}, this torchrl_test reads version {SCHEMA_VERSION}; "
            "collect it again with recipes/collect.py")
    for name in _MANIFEST_FIELDS:
        if name not in manifest:
            raise DatasetError(f"corrupt manifest {file}: missing field {name!r}")
    return manifest


def _memmap_file(root: Path, name: str) -> Path:
    return root.joinpath(*name.split(".")).with_suffix(".memmap")


def _check_files(root: Path, schema: dict, rows: int) -> None:
    for name, info in schema.items():
        file = _memmap_file(root, name)
        if not file.exists():
            raise DatasetError(f"dataset file {file} of key {name!r} is missing")
        itemsize = torch.empty((), dtype=getattr(torch, info["dtype"])).element_size()
        expected = rows * math.prod(info["shape"]) * itemsize
        size = file.stat().st_size
        if size < expected:
            raise DatasetError(f"dataset file {file} of key {name!r} is truncated: {size} bytes, expected {expected}")


def _open_storage(root: Path, rows: int, capacity: int) -> LazyMemmapStorage:
    # The storage's own length must be the committed row count; readers of a finished dataset
    # find it so and write nothing (several processes may load one dataset at once).
    meta_path, meta = root / "storage_metadata.json", {"metadata": {}, "is_pytree": False, "len": rows}
    try:
        current = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        current = None
    if current != meta:
        write_json_atomically(meta_path, meta)
    storage = LazyMemmapStorage(capacity, scratch_dir=root, existsok=True)
    try:
        storage.loads(root)
    except (OSError, RuntimeError, ValueError, KeyError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot open the memmap storage in {root}: {type(e).__name__}: {e}") from e
    return storage


def load_dataset(path: str | Path, furniture: str | FurnitureSpec | None = None, *, batch_size: int | None = None, sampler=None,
                 transform=None, verify: bool = True) -> TensorDictReplayBuffer:
    """The dataset at ``path`` as a :class:`~torchrl.data.TensorDictReplayBuffer` ready for sampling.

    The buffer reads the dataset's memmap files in place (nothing is loaded into RAM); do not
    ``extend`` it, which would overwrite them. ``rb[:]`` is the whole flat ``[N]`` dataset.

    Args:
        path: dataset directory written by :func:`~torchrl_test.data.collect.collect_dataset`.
        furniture: if given, the furniture the dataset must hold (a name or a spec; a spec must
            also equal the one the dataset records, when it records one).
        batch_size, sampler, transform: passed to the replay buffer (default sampler:
            :class:`~torchrl.data.replay_buffers.RandomSampler`; see
            :class:`~torchrl_test.data.samplers.ContextWindowSampler` for windows).
        verify: recompute the checksums recorded in the manifest.

    Raises:
        FileNotFoundError: no such directory. DatasetError: not a dataset, corrupt manifest,
        unfinished collection, other schema version or furniture, missing or truncated files,
        checksum mismatch.

    Examples:
        >>> import tempfile
        >>> from torchrl_test.data import collect_dataset
        >>> path = tempfile.mkdtemp() + "/demo"
        >>> _ = collect_dataset(path, num_episodes=1, seed=0, progress=False)
        >>> try:
        ...     load_dataset(path, furniture="stool")
        ... except DatasetError as e:
        ...     print("holds 'square_table'" in str(e))
        True
    """
    path = Path(path)
    manifest = read_manifest(path)
    file = path / MANIFEST
    if manifest["status"] != "complete":
        c = manifest["counts"]
        raise DatasetError(f"{file}: the collection is unfinished ({c.get('episodes')} episodes committed); "
                           "rerun recipes/collect.py with the same configuration to resume it")
    if furniture is not None:
        name = furniture.name if isinstance(furniture, FurnitureSpec) else furniture
        if manifest["furniture"] != name:
            raise DatasetError(f"{file}: the dataset holds {manifest['furniture']!r}, not the requested {name!r}")
        recorded = manifest.get("furniture_spec")
        if isinstance(furniture, FurnitureSpec) and recorded is not None and \
                _spec_identity(recorded) != _spec_identity(spec_to_dict(furniture)):
            raise DatasetError(f"{file}: the dataset holds another piece named {name!r} (its furniture_spec differs "
                               "from the requested spec)")
    schema = manifest.get("schema") or {}
    for key in REQUIRED_KEYS:
        if key not in schema:
            raise DatasetError(f"{file}: the schema has no key {key!r}")
    storage_info = manifest["storage"]
    root = path / storage_info.get("dir", DATA_DIR)
    rows = int(storage_info.get("rows", -1))
    if not root.is_dir():
        raise DatasetError(f"dataset storage directory {root} is missing")
    if rows < 1:
        raise DatasetError(f"{file}: storage 'rows' is {rows}")
    _check_files(root, schema, rows)
    storage = _open_storage(root, rows, rows)
    data = storage[:]
    found = _schema_of(data)
    for name, info in schema.items():
        if found.get(name) != info:
            raise DatasetError(f"{root}: key {name!r} is {found.get(name)} on disk, the manifest says {info}")
    if verify:
        _, per_key = dataset_checksum(data, rows)
        expected = manifest.get("checksums", {}).get("keys", {})
        for name, digest in per_key.items():
            if expected.get(name) != digest:
                raise DatasetError(f"{_memmap_file(root, name)}: checksum of key {name!r} does not match {file}")
    return TensorDictReplayBuffer(storage=storage, sampler=sampler if sampler is not None else RandomSampler(),
                                  batch_size=batch_size, transform=transform)


_TARGETS = ("num_segments", "num_episodes")


def _target_grows(stored: dict, config: dict) -> bool:
    """``config`` is ``stored`` with a larger collection target (the same one of :data:`_TARGETS`)."""
    rest = [k for k in set(stored) | set(config) if k not in _TARGETS]
    if any(stored.get(k) != config.get(k) for k in rest):
        return False
    for key, other in (_TARGETS, _TARGETS[::-1]):
        if stored.get(key) is not None and config.get(key) is not None:
            return stored.get(other) is None and config.get(other) is None and int(config[key]) > int(stored[key])
    return False


def _sorted_keys(td: TensorDictBase) -> TensorDict:
    """``td`` with its keys in sorted order at every level, whatever order it was built or loaded in."""
    out = TensorDict({}, batch_size=td.batch_size)
    for key in sorted(td.keys()):
        value = td.get(key)
        out.set(key, _sorted_keys(value) if isinstance(value, TensorDictBase) else value)
    return out


def _copy_rows(source, rows: int, capacity: int, root: Path) -> TensorDictReplayBuffer:
    """The first ``rows`` rows of ``source`` in a new memmap storage of ``capacity`` rows in ``root``,
    its keys in sorted order: the same rows give the same files, however ``source`` was opened."""
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(capacity, scratch_dir=root))
    with _quiet_torchrl():
        for start in range(0, rows, _CHUNK):
            rb.extend(_sorted_keys(source[start:min(rows, start + _CHUNK)].exclude("index")))
    return rb


def _empty_counts() -> dict:
    return {"episodes": 0, "steps": 0, "segments": 0, "successes": 0,
            "segments_terminated": 0, "segments_per_skill": dict.fromkeys(SKILL_NAMES, 0),
            "steps_per_skill": dict.fromkeys(SKILL_NAMES, 0)}


def _with_defaults(config: dict, defaults: dict) -> dict:
    """``config`` with the keys it lacks taken from ``defaults``, recursively."""
    out = dict(config)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = _with_defaults(out[key], value)
    return out


class DatasetWriter:
    """Writes episodes into a dataset directory with atomic commits; resumes an unfinished one.

    Opening a directory: a missing or empty one starts a collection; one whose manifest has the
    same ``furniture`` (its name and, for a piece other than the built-ins, its recorded spec) and
    ``config`` resumes it (rows past the last commit are dropped) or, if
    complete, is left as is (:attr:`complete`); one whose ``config`` differs only by a larger
    target (``num_segments`` or ``num_episodes``) is extended: its committed rows are kept and
    the collection goes on from its next episode (a complete one is checked against its
    checksums first, and stays complete until the extension's first commit); anything else
    raises :class:`FileExistsError` unless ``overwrite=True`` (which still never deletes a
    non-empty directory that has no manifest). The manifest records the software versions: an
    unfinished collection is neither resumed nor extended under another release of
    :data:`SIMULATION_PACKAGES` (the episodes would come from two simulations), and a complete
    one reused under another release warns.

    Args:
        path: dataset directory.
        furniture: the piece: a name, recorded as ``"furniture"``, or a
            :class:`~torchrl_test.envs.furniture.FurnitureSpec`, recorded as its name and its
            fields (``"furniture_spec"``, :func:`spec_to_dict`; :func:`dataset_furniture` reads it back);
            or a list of specs, recorded as the lists of their names and fields.
        config: the collection's configuration (JSON-serializable); it identifies the dataset.
        capacity: maximum number of rows the collection may write.
        overwrite: replace an existing dataset.
        defaults: the configuration's default values (nested like ``config``). A key that a
            stored manifest lacks counts as this default: an option added to the collection later,
            whose default reproduces the old behaviour, does not orphan datasets written before it.

    Examples:
        >>> import tempfile
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> from torchrl_test.data.episodes import label_episode
        >>> path = tempfile.mkdtemp() + "/demo"
        >>> writer = DatasetWriter(path, furniture="square_table", config={"seed": 0}, capacity=100)
        >>> td = synthetic_trajectories(1, seed=0)
        >>> td["furniture"] = td["episode"] * 0
        >>> writer.append(td)
        >>> writer.counts["episodes"], len(writer.finalize(verify=False))
        (1, 26)
    """

    def __init__(self, path: str | Path, *, furniture: str | FurnitureSpec, config: dict, capacity: int,
                 overwrite: bool = False, defaults: dict | None = None):
        self.path = Path(path)
        self.config = json.loads(json.dumps(config))  # as it reads back from JSON
        self.defaults = json.loads(json.dumps(defaults or {}))
        if isinstance(furniture, FurnitureSpec):
            self.furniture, self.furniture_spec = furniture.name, spec_to_dict(furniture)
        elif isinstance(furniture, str):
            self.furniture, self.furniture_spec = furniture, None
        elif isinstance(furniture, (list, tuple)) and furniture and all(isinstance(f, FurnitureSpec) for f in furniture):
            self.furniture, self.furniture_spec = [f.name for f in furniture], [spec_to_dict(f) for f in furniture]
        else:
            raise TypeError(f"DatasetWriter: furniture must be a name, a FurnitureSpec or a list of FurnitureSpec, "
                            f"got {furniture!r}")
        furniture = self.furniture
        names = furniture if isinstance(furniture, list) else [furniture]
        self.capacity = int(capacity)
        self.complete = False
        self.rb: TensorDictReplayBuffer | None = None
        manifest = self._existing(overwrite)
        if manifest is None:
            self.path.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(self.path / COLLECT_DIR, ignore_errors=True)
            shutil.rmtree(self.path / DATA_DIR, ignore_errors=True)
            self.manifest = {
                "format": FORMAT, "schema_version": SCHEMA_VERSION, "status": "collecting",
                "furniture": furniture, "furniture_ids": {name: furniture_id(name) for name in names},
                **({"furniture_spec": self.furniture_spec} if self.furniture_spec is not None else {}),
                "config": self.config, "seeds": {"seed": self.config.get("seed"),
                                                 "episode_seed": "SeedSequence([seed, episode])"},
                "counts": _empty_counts(), "schema": None,
                "storage": {"dir": COLLECT_DIR, "rows": 0, "capacity": self.capacity},
                "versions": software_versions(),
            }
            self._commit()
            return
        self.manifest = manifest
        recorded, running = simulation_versions(manifest), simulation_versions()
        # _existing let the configuration differ only by a larger target
        extend = _with_defaults(manifest["config"], self.defaults) != self.config
        if manifest["status"] == "complete" and not extend:
            self.complete = True
            if recorded and recorded != running:
                warnings.warn(f"{self.path} was collected under {_named(recorded)}, this run has {_named(running)}: "
                              "it is reused as it is, but collecting it again here would give other episodes",
                              stacklevel=3)
            return
        if recorded and recorded != running:
            raise DatasetError(f"{self.path / MANIFEST}: the collection so far ran under {_named(recorded)}, this run "
                               f"has {_named(running)}; resuming would mix two simulations in one dataset. Finish it "
                               "under those versions, or collect it again (overwrite=True)")
        if extend:
            self._reopen()
        shutil.rmtree(self.path / DATA_DIR, ignore_errors=True)  # a finalize that was interrupted
        rows = int(manifest["counts"]["steps"])
        root = self.path / COLLECT_DIR
        if rows == 0:
            shutil.rmtree(root, ignore_errors=True)
            return
        _check_files(root, manifest["schema"], rows)
        storage = _open_storage(root, rows, self.capacity)
        self.rb = TensorDictReplayBuffer(storage=storage)
        self.rb.writer.load_state_dict({"_cursor": rows, "_write_count": rows})

    def _existing(self, overwrite: bool) -> dict | None:
        path = self.path
        if not path.exists() or (path.is_dir() and not any(path.iterdir())):
            return None
        if not path.is_dir():
            raise FileExistsError(f"{path} exists and is a file, not a dataset directory")
        if not (path / MANIFEST).exists():
            raise FileExistsError(f"{path} is a non-empty directory without {MANIFEST}: refusing to write a "
                                  "dataset there (choose an empty or new directory)")
        try:
            manifest = read_manifest(path)
        except DatasetError:
            if overwrite:
                return self._wipe()
            raise
        stored = _with_defaults(manifest["config"], self.defaults)
        piece = manifest["furniture"] == self.furniture and self._same_spec(manifest)
        same = piece and (stored == self.config or _target_grows(stored, self.config))
        if same and not overwrite:
            if self.furniture_spec is not None:
                manifest.setdefault("furniture_spec", self.furniture_spec)
            return manifest
        if overwrite:
            return self._wipe()
        differ = sorted(k for k in set(stored) | set(self.config) if stored.get(k) != self.config.get(k))
        if manifest["furniture"] != self.furniture:
            differ.insert(0, "furniture")
        elif not piece:
            differ.insert(0, "furniture_spec")
        hint = " (a dataset is extended to a larger target, never cut)" if set(differ) <= set(_TARGETS) else ""
        raise FileExistsError(f"{path / MANIFEST} holds a dataset of another configuration (differs in {differ}"
                              f"{hint}); pass overwrite=True to replace it, or choose another directory")

    def _same_spec(self, manifest: dict) -> bool:
        """Whether the stored piece is this one: a built-in by its name, any other by its recorded
        spec as well (when both record one; the description aside)."""
        recorded = manifest.get("furniture_spec")
        if isinstance(self.furniture, list):
            return (isinstance(recorded, list) and len(recorded) == len(self.furniture_spec)
                    and all(_spec_identity(a) == _spec_identity(b) for a, b in zip(recorded, self.furniture_spec,
                                                                                     strict=True)))
        if self.furniture in FURNITURE_IDS or recorded is None or self.furniture_spec is None:
            return True
        return _spec_identity(recorded) == _spec_identity(self.furniture_spec)

    def _reopen(self) -> None:
        """Turn the stored dataset into an unfinished collection of this larger target.

        A complete one's rows are verified and copied into ``collecting/`` before the manifest
        changes: an interruption before that commit leaves the complete dataset as it was.
        """
        manifest = self.manifest
        rows = int(manifest["counts"]["steps"])
        previous = {"config": manifest["config"], "episodes": manifest["counts"]["episodes"]}
        if manifest["status"] == "complete":
            source = load_dataset(self.path, verify=True).storage
            previous["sha256"] = manifest["checksums"]["sha256"]
            shutil.rmtree(self.path / COLLECT_DIR, ignore_errors=True)
            _copy_rows(source, rows, self.capacity, self.path / COLLECT_DIR)
            for name in ("success_rate", "mean_steps"):
                manifest["counts"].pop(name, None)
            manifest.pop("checksums", None)
        manifest.setdefault("extended_from", []).append(previous)
        manifest.update(status="collecting", config=self.config,
                        storage={"dir": COLLECT_DIR, "rows": rows, "capacity": self.capacity})
        self._commit()

    def _wipe(self) -> None:
        for name in (COLLECT_DIR, DATA_DIR):
            shutil.rmtree(self.path / name, ignore_errors=True)
        (self.path / MANIFEST).unlink()
        return None

    def _commit(self) -> None:
        """Replace the manifest, once the storage directory it names is on disk."""
        fsync_tree(self.path / self.manifest["storage"]["dir"])
        write_json_atomically(self.path / MANIFEST, self.manifest)

    @property
    def counts(self) -> dict:
        """The committed counts (episodes, steps, segments, successes, per skill)."""
        return self.manifest["counts"]

    def append(self, episodes: TensorDictBase) -> None:
        """Write whole episodes (a flat ``[N]`` TensorDict) and commit them."""
        if self.complete:
            raise DatasetError(f"{self.path / MANIFEST}: the dataset is complete; it cannot be extended")
        schema = _schema_of(episodes.exclude("index"))
        if self.manifest["schema"] is None:
            missing = [k for k in REQUIRED_KEYS if k not in schema]
            if missing:
                raise KeyError(f"DatasetWriter.append: the episodes have no {missing} entries")
            self.manifest["schema"] = {**schema, "index": {"shape": [], "dtype": "int64"}}
        elif {**schema, "index": self.manifest["schema"]["index"]} != self.manifest["schema"]:
            raise DatasetError(f"DatasetWriter.append: the episodes' keys, shapes or dtypes differ from the "
                               f"schema in {self.path / MANIFEST}")
        c = self.manifest["counts"]
        if c["steps"] + episodes.shape[0] > self.capacity:
            raise DatasetError(f"{self.path}: {c['steps'] + episodes.shape[0]} rows exceed the capacity {self.capacity}")
        if self.rb is None:
            self.rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(self.capacity,
                                                                       scratch_dir=self.path / COLLECT_DIR))
        with _quiet_torchrl():
            self.rb.extend(episodes)
        episode, segment, skill = episodes["episode"], episodes["segment"], episodes["skill"]
        ends = torch.ones_like(episode, dtype=torch.bool)
        ends[:-1] = episode[1:] != episode[:-1]
        seg_ends = torch.ones_like(ends)
        seg_ends[:-1] = segment[1:] != segment[:-1]
        c["episodes"] += int(ends.sum())
        c["steps"] += episodes.shape[0]
        c["segments"] += int(seg_ends.sum())
        c["successes"] += int(episodes["next", "success"].reshape(-1)[ends].sum())
        c["segments_terminated"] += int(episodes["next", "skill_done"].reshape(-1)[seg_ends].sum())
        for z, name in enumerate(SKILL_NAMES):
            c["segments_per_skill"][name] += int((skill[seg_ends] == z).sum())
            c["steps_per_skill"][name] += int((skill == z).sum())
        self.manifest["storage"]["rows"] = c["steps"]
        self._commit()

    def finalize(self, verify: bool = True) -> TensorDictReplayBuffer:
        """Copy the committed rows to ``data/`` at their exact size, checksum them, mark complete."""
        if self.complete:
            return self.open(verify=verify)
        rows = int(self.counts["steps"])
        if rows == 0 or self.rb is None:
            raise DatasetError(f"{self.path}: nothing was collected; cannot finalize an empty dataset")
        final = _copy_rows(self.rb.storage[:rows], rows, rows, self.path / DATA_DIR)
        final.storage.dumps(self.path / DATA_DIR)
        total, per_key = dataset_checksum(final.storage[:], rows)
        root = self.path / DATA_DIR
        c = self.counts
        c["success_rate"] = c["successes"] / max(1, c["episodes"])
        c["mean_steps"] = c["steps"] / max(1, c["episodes"])
        self.manifest.update(status="complete", checksums={"sha256": total, "keys": per_key})
        self.manifest["storage"] = {
            "dir": DATA_DIR, "rows": rows, "capacity": rows,
            "files": {name: {"file": str(_memmap_file(root, name).relative_to(self.path)),
                             "bytes": _memmap_file(root, name).stat().st_size} for name in per_key},
            "bytes": sum(_memmap_file(root, name).stat().st_size for name in per_key),
        }
        self._commit()
        self.complete = True
        self.rb = None
        shutil.rmtree(self.path / COLLECT_DIR, ignore_errors=True)
        return self.open(verify=False)

    def open(self, verify: bool = False) -> TensorDictReplayBuffer:
        """The finished dataset (see :func:`load_dataset`)."""
        return load_dataset(self.path, verify=verify)
