"""Policies that ship with the package: ``load_policy("pretrained:test")``.

A shipped policy is a policy checkpoint (``<name>.pt``) beside its manifest (``<name>.json``) in
``torchrl_test/methods/pretrained/``: the method and training seed, the dataset it was trained
on (its manifest's checksum, counts and collection config), the training record, the code
version that published it, the command that regenerates it, and the SHA-256 of the checkpoint's
bytes, which :func:`resolve_checkpoint` checks before anything reads the file.
``python -m recipes.pretrained`` writes both from a reproduction's checkpoint.

Examples:
    >>> pretrained_names()
    ['test']
    >>> manifest = pretrained_manifest("test")
    >>> manifest["method"], manifest["seed"], manifest["dataset"]["schema_version"]
    ('test', 0, 9)
    >>> resolve_checkpoint("pretrained:test").name
    'test.pt'
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

__all__ = ["PRETRAINED_DIR", "PRETRAINED_PREFIX", "file_sha256", "pretrained_manifest", "pretrained_names",
           "resolve_checkpoint"]

PRETRAINED_DIR = Path(__file__).with_name("pretrained")
PRETRAINED_PREFIX = "pretrained:"


def file_sha256(path: str | Path) -> str:
    """The SHA-256 hex digest of the file at ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def pretrained_names(directory: str | Path = PRETRAINED_DIR) -> list[str]:
    """The names of the shipped policies (those with a checkpoint and a manifest)."""
    directory = Path(directory)
    return sorted(p.stem for p in directory.glob("*.json") if p.with_suffix(".pt").is_file())


def pretrained_manifest(name: str, directory: str | Path = PRETRAINED_DIR) -> dict:
    """The manifest of the shipped policy ``name``; an unknown name raises a ``KeyError`` listing the known ones."""
    names = pretrained_names(directory)
    if name not in names:
        raise KeyError(f"no pretrained policy {name!r}; shipped: {names} (load one as 'pretrained:<name>')")
    return json.loads((Path(directory) / f"{name}.json").read_text())


def resolve_checkpoint(path: str | Path, directory: str | Path = PRETRAINED_DIR) -> Path:
    """The file a checkpoint argument names: ``"pretrained:<name>"`` is the shipped policy's
    checkpoint, checked against its manifest's SHA-256 (a modified or truncated file raises a
    ``ValueError`` naming it); any other path is returned as it is."""
    text = str(path)
    if not text.startswith(PRETRAINED_PREFIX):
        return Path(path)
    name = text[len(PRETRAINED_PREFIX):]
    manifest = pretrained_manifest(name, directory)
    checkpoint = Path(directory) / manifest["file"]
    if not checkpoint.is_file():
        raise FileNotFoundError(f"pretrained policy {name!r}: its checkpoint {checkpoint} is missing")
    digest = file_sha256(checkpoint)
    if digest != manifest["sha256"]:
        raise ValueError(f"pretrained policy {name!r}: {checkpoint} has SHA-256 {digest}, its manifest records "
                         f"{manifest['sha256']}: the file was changed; regenerate it with {manifest['command']}")
    return checkpoint
