"""The cell steps as it did when its datasets were collected: the same bytes, key by key.

``data/recorded_rollouts.pt`` holds SHA-256 digests of every entry of closed-loop demonstrator
rollouts (the dataset's randomized demonstrator, camera noise on) on the square table and the
stool with the floating gripper and on the square table with the Jaco arm, each step digested
apart, and the checksum of a two-episode dataset collected with the shipped square-table
collection settings. A faster cell must reproduce them bit for bit: the physics is chaotic in
its contacts, so a last-bit change in a commanded pose shows up as another trajectory.
Floating-point results depend on the libraries' kernels, so the check runs where the file was
recorded (same mujoco, numpy and torch, same CPU capability) and is skipped elsewhere.

Re-record (only when the cell is meant to step otherwise, with the dataset schema versioned):
``python tests/envs/test_recorded_rollouts.py``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from torchrl_test.data import collect_dataset
from torchrl_test.data.dataset import read_manifest
from torchrl_test.data.heuristics import HeuristicConfig, HeuristicPolicy
from torchrl_test.envs import FurnitureEnv

RECORD = Path(__file__).parent / "data" / "recorded_rollouts.pt"
#: The shipped square-table collection's demonstrator (recipes/config/dataset/square_table.yaml).
HEURISTIC = dict(approach_noise=0.006, approach_angle_noise=0.052, perturb_prob=0.3, perturb_noise=0.006,
                 perturb_angle_noise=0.05, perturb_label="planned", reach_miss_prob=0.3)
#: (furniture, embodiment, policy steps) of each recorded rollout.
ROLLOUTS = (("square_table", "floating", 300), ("stool", "floating", 300), ("square_table", "jaco", 60))


def _platform() -> dict:
    return {"mujoco": mujoco.__version__, "numpy": np.__version__, "torch": torch.__version__.split("+")[0],
            "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def _step_digests(rollout) -> dict[str, list[str]]:
    """Per key (``/``-joined), the digest of each step's value."""
    out = {}
    for key in sorted(rollout.keys(True, True), key=str):
        value = rollout.get(key)
        name = "/".join(key) if isinstance(key, tuple) else key
        out[name] = [hashlib.sha256(value[t].contiguous().numpy().tobytes()).hexdigest()[:16]
                     for t in range(value.shape[0])]
    return out


def _rollout(furniture: str, embodiment: str, steps: int):
    env = FurnitureEnv(furniture, embodiment, seed=3, vision_noise=0.002)
    policy = HeuristicPolicy(furniture, seed=3, config=HeuristicConfig(**HEURISTIC), task_config=env.task.config)
    return env.rollout(steps, policy, break_when_any_done=True)


def record_now(tmp: Path) -> dict:
    rollouts = {f"{f}/{e}": _step_digests(_rollout(f, e, n)) for f, e, n in ROLLOUTS}
    collect_dataset(tmp / "dataset", furniture="square_table", num_episodes=2, seed=0, heuristic=HEURISTIC,
                    progress=False)
    return {"platform": _platform(), "rollouts": rollouts,
            "dataset_sha256": read_manifest(tmp / "dataset")["checksums"]["sha256"]}


@pytest.fixture(scope="module")
def record():
    record = torch.load(RECORD, weights_only=True)
    if record["platform"] != _platform():
        pytest.skip(f"recorded on {record['platform']}, this is {_platform()}: float results differ across kernels")
    return record


@pytest.mark.parametrize("furniture,embodiment,steps", ROLLOUTS)
def test_rollout_is_the_recorded_one(record, furniture, embodiment, steps):
    recorded = record["rollouts"][f"{furniture}/{embodiment}"]
    now = _step_digests(_rollout(furniture, embodiment, steps))
    assert sorted(now) == sorted(recorded), "another set of keys"
    # The first step where any entry differs, and which entries: where a change began.
    for t in range(max(len(v) for v in recorded.values())):
        differ = [k for k in recorded if (recorded[k][t:t + 1] != now[k][t:t + 1])]
        assert not differ, f"step {t}: {differ} differ from the recorded rollout"


def test_dataset_checksum_is_the_recorded_one(record, tmp_path):
    collect_dataset(tmp_path / "dataset", furniture="square_table", num_episodes=2, seed=0, heuristic=HEURISTIC,
                    progress=False)
    assert read_manifest(tmp_path / "dataset")["checksums"]["sha256"] == record["dataset_sha256"]


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        torch.save(record_now(Path(tmp)), RECORD)
    print(f"recorded {RECORD}")
