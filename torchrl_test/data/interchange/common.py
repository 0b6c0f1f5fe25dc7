"""What the exports share: the source's steps and episodes, key names, the output directory.

A source is a dataset directory (read with :func:`~torchrl_test.data.load_dataset`, checksums
verified), a replay buffer or a flat ``[N]`` TensorDict whose episodes are contiguous runs of
one ``"episode"`` id. An export is written into a temporary directory beside its target and
renamed onto it once complete and flushed to disk, so a reader never finds half an export.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"episode": torch.tensor([4, 4, 7]), "next": {"x": torch.zeros(3)}}, [3])
    >>> episode_ranges(td)
    [(0, 2), (2, 3)]
    >>> key_name(("next", "x")), name_key("next.x")
    ('next.x', ('next', 'x'))
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_test._atomic import fsync_tree
from torchrl_test.data.dataset import DatasetError, load_dataset, read_manifest

__all__ = ["episode_ranges", "key_name", "name_key", "next_twins", "source_steps", "ExportDirectory"]

#: TorchRL's replay-buffer index: a buffer sets it on writing, so no export carries it.
BUFFER_INDEX = "index"


def key_name(key: NestedKey) -> str:
    """The dotted name of ``key`` (the notation of the dataset's manifest)."""
    return key if isinstance(key, str) else ".".join(key)


def name_key(name: str) -> tuple[str, ...]:
    """The nested key of a dotted name (the inverse of :func:`key_name`)."""
    return tuple(name.split("."))


def source_steps(source) -> tuple[TensorDictBase, dict | None]:
    """The flat ``[N]`` steps of ``source`` without :data:`BUFFER_INDEX`, and its manifest
    (``None`` unless ``source`` is a dataset directory)."""
    manifest = None
    if isinstance(source, (str, os.PathLike)):
        manifest = read_manifest(source)
        steps = load_dataset(source)[:]
    elif isinstance(source, ReplayBuffer):
        steps = source[:]
    elif isinstance(source, TensorDictBase):
        steps = source
    else:
        raise TypeError(f"source must be a dataset directory, a replay buffer or a TensorDict, "
                        f"got {type(source).__name__}")
    if steps.batch_dims != 1 or steps.shape[0] == 0:
        raise DatasetError(f"source must hold a flat, non-empty [N] batch of steps, got batch size {tuple(steps.shape)}")
    return steps.exclude(BUFFER_INDEX), manifest


def episode_ranges(steps: TensorDictBase, episode_key: NestedKey = "episode") -> list[tuple[int, int]]:
    """``(start, stop)`` of each episode: the runs of equal ``episode_key`` ids, in storage order.

    Raises :class:`~torchrl_test.data.DatasetError` if the key is missing or an episode's
    steps are not contiguous.
    """
    if episode_key not in steps.keys(True, True):
        raise DatasetError(f"the steps have no {episode_key!r} entry to split them into episodes "
                           f"(episode_key={episode_key!r})")
    ids = steps.get(episode_key).reshape(steps.shape[0], -1)[:, 0]
    starts = torch.ones(ids.shape[0], dtype=torch.bool)
    starts[1:] = ids[1:] != ids[:-1]
    bounds = [*starts.nonzero().flatten().tolist(), ids.shape[0]]
    ranges = list(zip(bounds[:-1], bounds[1:], strict=True))
    if len(ranges) != len(ids[starts].unique()):
        raise DatasetError(f"the steps of an episode are not contiguous: an {episode_key!r} id appears in more "
                           "than one run of steps")
    return ranges


def next_twins(steps: TensorDictBase, ranges: list[tuple[int, int]]) -> dict[tuple[str, ...], bool]:
    """For each key ``K`` whose ``("next", *K)`` entry is also stored: whether, within every
    episode, ``("next", *K)`` at step ``t`` equals ``K`` at step ``t + 1`` (so one stream of
    ``T + 1`` rows holds both)."""
    keys = {k if isinstance(k, tuple) else (k,) for k in steps.keys(True, True)}
    inner = torch.ones(steps.shape[0], dtype=torch.bool)
    inner[[stop - 1 for _, stop in ranges]] = False  # each episode's last step has no step after it
    inner = inner[:-1]
    twins = {}
    for key in sorted(keys):
        if key[0] == "next" or ("next", *key) not in keys:
            continue
        now, after = steps.get(key), steps.get(("next", *key))
        twins[key] = now.shape == after.shape and now.dtype == after.dtype and bool(
            torch.equal(after[:-1][inner], now[1:][inner]))
    return twins


class ExportDirectory:
    """The target directory of an export, checked before anything is written.

    ``path`` must be missing, empty, or (with ``overwrite``) a previous export of the same kind,
    recognized by its ``marker`` file; anything else is refused. :meth:`temporary` gives the
    directory to write into; :meth:`commit` flushes it and renames it onto ``path``.
    """

    def __init__(self, path: str | os.PathLike, *, marker: str, overwrite: bool = False, what: str = "export"):
        self.path = Path(path)
        self.marker = marker
        self.replace = False
        if self.path.exists():
            if not self.path.is_dir():
                raise FileExistsError(f"{self.path} exists and is a file, not a {what} directory")
            if any(self.path.iterdir()):
                if not (self.path / marker).exists():
                    raise FileExistsError(f"{self.path} is a non-empty directory without {marker}: refusing to write "
                                          f"a {what} there, even with overwrite (choose an empty or new directory)")
                if not overwrite:
                    raise FileExistsError(f"{self.path} already holds a {what}: pass overwrite=True to replace it")
                self.replace = True
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")

    def temporary(self) -> Path:
        """A fresh, empty directory beside ``path`` to write the export into."""
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp.mkdir(parents=True)
        return self._tmp

    def commit(self) -> Path:
        """Flush the temporary directory to disk and put it in ``path``'s place."""
        fsync_tree(self._tmp)
        old = self.path.with_name(f".{self.path.name}.{os.getpid()}.replaced")
        if self.path.exists():
            os.replace(self.path, old)
        os.replace(self._tmp, self.path)
        shutil.rmtree(old, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        """Remove the temporary directory (after a failed write)."""
        shutil.rmtree(self._tmp, ignore_errors=True)
