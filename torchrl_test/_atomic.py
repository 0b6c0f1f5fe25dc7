"""Atomic file writes: a reader sees the old file or the new one, never a partial one.

Every writer of the package (dataset manifests, results, checkpoints) goes through
:func:`write_atomically`: it writes a temporary file named after the process beside ``path``,
so two processes writing the same file never share a temporary, then renames it over ``path``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

__all__ = ["write_atomically", "write_json_atomically"]


def write_atomically(path: str | Path, write: Callable[[Path], None]) -> None:
    """Write ``path`` by calling ``write(tmp)`` on a per-process temporary file, then renaming it."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


def write_json_atomically(path: str | Path, obj, *, default: Callable | None = None) -> None:
    """``obj`` as indented JSON at ``path``, flushed to disk before the rename."""

    def write(tmp: Path) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, default=default)
            f.flush()
            os.fsync(f.fileno())

    write_atomically(path, write)
