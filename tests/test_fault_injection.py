"""Seeded fault injection: ``recipes.collect`` and ``recipes.train`` killed with SIGKILL at points a
seeded generator picks, rerun with the same command after each kill, end with what an
uninterrupted run of the same configuration gives: the same dataset bytes (no episode lost or
repeated), the same ``policy.pt`` and ``checkpoint.pt`` bytes, one log row per step with the
uninterrupted run's values. Two uninterrupted runs of one configuration give the same bytes too.

Each kill waits for progress of the process it kills (an episode that process committed; a
checkpoint that process wrote and then a seeded number of logged batches), then a seeded delay,
so every kill lands inside the work and every rerun resumes rather than starts over.
"""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_test.data import load_dataset, read_manifest
from torchrl_test.methods import read_checkpoint

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SEED = 35  # picks the kill points and delays
KILLS = 3  # of each command
EPISODES = 7
BATCHES, INTERVAL = 40, 4  # training length and checkpoint interval, in batches
TRAIN = ("device=cpu", "data.context_length=4", "data.batch_size=8", "models.test.embed_dim=16",
         "models.test.num_layers=1", "models.test.num_heads=2", "models.test.ensemble_size=2",
         "optim.warmup_steps=2", "progress=false", "logger.log_interval=1", f"train.num_batches={BATCHES}",
         f"checkpoint_interval={INTERVAL}")


def collect_command(path: Path) -> list[str]:
    return [sys.executable, "-m", "recipes.collect", f"dataset.path={path}", "dataset.num_segments=null",
            f"dataset.num_episodes={EPISODES}", "flush_every=1", "progress=false", "summary=false",
            f"hydra.run.dir={path}.hydra"]


def train_command(run_dir: Path, dataset: Path) -> list[str]:
    return [sys.executable, "-m", "recipes.train", f"run_dir={run_dir}", f"dataset.path={dataset}",
            "dataset.num_segments=null", f"dataset.num_episodes={EPISODES}", *TRAIN]


def _tail(log: Path) -> str:
    return log.read_text(errors="replace")[-3000:] if log.exists() else ""


def _start(command: list[str], log: Path) -> subprocess.Popen:
    with open(log, "ab") as out:
        return subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


def _finish(*runs: tuple[list[str], Path]) -> None:
    """Run the commands side by side to their end."""
    procs = [(_start(command, log), log) for command, log in runs]
    for proc, log in procs:
        assert proc.wait(timeout=900) == 0, f"{proc.args} failed:\n{_tail(log)}"


def _kill_when(command: list[str], log: Path, ready, delay: float) -> None:
    """Run ``command``; once ``ready()`` holds and ``delay`` seconds more have passed, SIGKILL it."""
    proc = _start(command, log)
    try:
        deadline = time.monotonic() + 900
        while not ready():
            assert proc.poll() is None, f"{proc.args} ended (rc {proc.returncode}) before its kill point:\n{_tail(log)}"
            assert time.monotonic() < deadline, f"{proc.args} made no progress in 900 s:\n{_tail(log)}"
            time.sleep(0.02)
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, f"{proc.args} finished before the kill:\n{_tail(log)}"


def _committed(path: Path) -> int:
    try:
        return json.loads((path / "manifest.json").read_text())["counts"]["episodes"]
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def collections(tmp_path_factory):
    """Two uninterrupted collections and one killed ``KILLS`` times, each rerun to its end."""
    root = tmp_path_factory.mktemp("fault_collect")
    a, b, killed = root / "a", root / "b", root / "killed"
    _finish((collect_command(a), root / "a.log"), (collect_command(b), root / "b.log"))
    rng = random.Random(SEED)
    kills = []
    for target in sorted(rng.sample(range(1, EPISODES - 2), KILLS)):
        goal = max(target, _committed(killed) + 1)  # at least one episode committed by this process
        assert goal < EPISODES, f"no episode left to kill the collection in (kills so far: {kills})"
        delay = rng.uniform(0.0, 0.5)
        _kill_when(collect_command(killed), root / "killed.log", lambda goal=goal: _committed(killed) >= goal, delay)
        manifest = read_manifest(killed)
        assert manifest["status"] == "collecting", manifest["status"]
        kills.append({"after_episodes": goal, "delay_s": round(delay, 3), "committed": manifest["counts"]["episodes"]})
    _finish((collect_command(killed), root / "killed.log"))
    print(f"\ncollection kills: {kills}")
    return {"a": a, "b": b, "killed": killed, "kills": kills}


def test_a_collection_killed_and_rerun_is_the_uninterrupted_dataset(collections):
    a, b, killed, kills = (collections[k] for k in ("a", "b", "killed", "kills"))
    reference = read_manifest(a)
    for path in (b, killed):
        manifest = read_manifest(path)
        assert manifest["status"] == "complete"
        assert manifest["checksums"] == reference["checksums"], path
        assert manifest["counts"] == reference["counts"], path
        assert manifest["storage"] == reference["storage"], path
    # every rerun resumed from the episodes committed when it was killed: none lost, none repeated
    sessions = read_manifest(killed)["sessions"]
    assert [s["start_episode"] for s in sessions] == [0, *(k["committed"] for k in kills)]
    assert all(0 < k["committed"] < EPISODES for k in kills)
    episodes = load_dataset(killed, verify=True)[:]["episode"]
    assert episodes.unique_consecutive().tolist() == list(range(EPISODES))
    assert torch.equal(episodes, load_dataset(a)[:]["episode"])
    # same configuration, same bytes: every file of the storage (the rows and their meta.json)
    files = _files(a / "data")
    assert any(name.endswith(".memmap") for name in files) and "meta.json" in files
    for path in (b, killed):
        other = _files(path / "data")
        assert other.keys() == files.keys(), path
        assert [name for name in files if other[name] != files[name]] == [], path
    assert not (killed / "collecting").exists()


def _identity(path: Path):
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return stat.st_ino, stat.st_mtime_ns


def _rows(path: Path) -> int:
    try:
        return len(path.read_text().splitlines())
    except FileNotFoundError:
        return 0


def _batches_done(checkpoint: Path) -> int:
    return int(torch.load(checkpoint, weights_only=True)["trainer"]["collector"]["batches_done"])


def test_a_training_killed_and_rerun_is_the_uninterrupted_run(collections, tmp_path):
    dataset = collections["a"]
    a, b, killed = tmp_path / "a", tmp_path / "b", tmp_path / "killed"
    _finish((train_command(a, dataset), tmp_path / "a.log"), (train_command(b, dataset), tmp_path / "b.log"))
    checkpoint, loss_log = killed / "checkpoint.pt", killed / "logs" / "test" / "scalars" / "loss.csv"
    rng = random.Random(SEED + 1)
    kills = []
    candidates = [k for k in range(INTERVAL + 1, BATCHES - 10) if k % INTERVAL]  # between two checkpoints
    for target in sorted(rng.sample(candidates, KILLS)):
        before = _identity(checkpoint)

        def ready(before=before, target=target):  # a checkpoint of this process, then target rows
            return _identity(checkpoint) not in (None, before) and _rows(loss_log) >= target

        delay = rng.uniform(0.0, 0.1)
        _kill_when(train_command(killed, dataset), tmp_path / "killed.log", ready, delay)
        assert not (killed / "policy.pt").exists()
        kills.append({"after_rows": target, "delay_s": round(delay, 3), "checkpoint_batches": _batches_done(checkpoint),
                      "rows": _rows(loss_log)})
    print(f"\ntraining kills: {kills}")
    assert all(k["checkpoint_batches"] < BATCHES for k in kills)
    assert any(k["rows"] > k["checkpoint_batches"] for k in kills), "no kill left rows past its checkpoint"
    _finish((train_command(killed, dataset), tmp_path / "killed.log"))

    # one row per step, the uninterrupted run's rows (steps and values) in every log
    scalars = a / "logs" / "test" / "scalars"
    logs = sorted(p.relative_to(scalars) for p in scalars.rglob("*.csv"))
    assert Path("loss.csv") in logs
    for name in logs:
        rows = (scalars / name).read_text().splitlines()
        steps = [r.split(",")[0] for r in rows]
        assert len(steps) == len(set(steps)) == BATCHES, name
        for run in (b, killed):
            assert (run / "logs" / "test" / "scalars" / name).read_text().splitlines() == rows, (run, name)
    # the same weights, and the same files byte for byte
    weights = read_checkpoint(a / "policy.pt")["state_dict"]
    for run in (b, killed):
        other = read_checkpoint(run / "policy.pt")["state_dict"]
        assert other.keys() == weights.keys() and all(torch.equal(other[k], weights[k]) for k in weights), run
        for name in ("policy.pt", "checkpoint.pt", "run.json"):
            assert (run / name).read_bytes() == (a / name).read_bytes(), (run, name)
