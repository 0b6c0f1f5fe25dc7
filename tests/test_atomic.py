"""Atomic, durable writes: same content same bytes, no temporary left behind."""

import os
import subprocess
import sys

import pytest
import torch

from torchrl_test._atomic import save_torch_atomically, write_atomically


def test_the_same_objects_give_the_same_bytes_whatever_the_temporary(tmp_path):
    obj = {"w": torch.arange(6.0).reshape(2, 3), "meta": {"seed": 0}}
    save_torch_atomically(tmp_path / "a.pt", obj)
    save_torch_atomically(tmp_path / "b.pt", obj)
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    assert torch.equal(torch.load(tmp_path / "a.pt", weights_only=True)["w"], obj["w"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pt", "b.pt"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("old")

    def fail(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomically(path, fail)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_a_dead_writers_temporary_is_removed_by_the_next_write(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f"x.pt.{int(dead.stdout)}.tmp"
    stale.write_bytes(b"partial")
    other = tmp_path / f"x.pt.{os.getppid()}.tmp"  # a live process's temporary is left alone
    other.write_bytes(b"in progress")
    save_torch_atomically(tmp_path / "x.pt", {"a": 1})
    assert not stale.exists() and other.exists()
