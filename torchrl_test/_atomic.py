"""Atomic, durable file writes: a reader sees the old file or the new one, never a partial one.

Every writer of the package (dataset manifests, results, checkpoints) goes through
:func:`write_atomically`: it writes a temporary file named after the process beside ``path``,
so two processes writing the same file never share a temporary, flushes it to disk, renames it
over ``path`` and flushes the directory, so a crash at any point leaves the old file or the new
one. A temporary that a killed process left behind is removed by the next write of the same
file. :func:`save_torch_atomically` writes a ``torch.save`` archive whose bytes depend only on
its content (not on the temporary's name), so the same objects give the same file.
:func:`fsync_tree` flushes the files a directory holds (a memmap storage's rows) before a
manifest that declares them is written.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable
from pathlib import Path

import torch

__all__ = ["fsync_tree", "save_torch_atomically", "write_atomically", "write_json_atomically"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_temporaries(path: Path) -> None:
    for tmp in path.parent.glob(f"{path.name}.*.tmp"):
        pid = tmp.name[len(path.name) + 1:-len(".tmp")]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    except OSError:  # a file system without directory fsync
        pass
    finally:
        os.close(fd)


def fsync_tree(root: str | Path) -> None:
    """Flush every file under the directory ``root`` to disk, then every directory's entries
    (the deepest first, ``root``'s parent last), so that the files and their names survive a
    crash. Memory-mapped files included: their written pages are the file's page cache, which an
    ``fsync`` of the file writes out (as ``msync`` would). Another writer's temporaries
    (``*.tmp``) are left to that writer."""
    root = Path(root)
    directories = []
    for directory, _, files in os.walk(root):
        directory = Path(directory)
        directories.append(directory)
        for name in sorted(files):
            if not name.endswith(".tmp"):
                _fsync(directory / name)
    for directory in reversed(directories):
        _fsync(directory, directory=True)
    _fsync(root.parent, directory=True)


def write_atomically(path: str | Path, write: Callable[[Path], None]) -> None:
    """Write ``path`` by calling ``write(tmp)`` on a per-process temporary file, flushing it to
    disk and renaming it over ``path``; the temporary is removed if ``write`` fails."""
    path = Path(path)
    _remove_stale_temporaries(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync(path.parent, directory=True)


def save_torch_atomically(path: str | Path, obj) -> None:
    """``torch.save(obj)`` at ``path``, atomically and durably; the same ``obj`` gives the same bytes."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    write_atomically(path, lambda tmp: Path(tmp).write_bytes(buffer.getvalue()))


def write_json_atomically(path: str | Path, obj, *, default: Callable | None = None) -> None:
    """``obj`` as indented JSON at ``path``, atomically and durably."""
    write_atomically(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1, default=default)))
