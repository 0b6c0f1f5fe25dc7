"""The shipped policy acts as it did when its evaluations were run: the same actions, bit for bit.

``data/shipped_policy_actions.pt`` holds what ``load_policy("pretrained:test")`` did on
``FurnitureEnv("square_table", seed=0)`` from ``initial_state_list("square_table", 3, 999)``
(:func:`~torchrl_test.evaluation.evaluate_policy`, one torch thread, as ``recipes.evaluate``
runs): every step's action, skill and reward-to-go, a digest of the observations the policy
read, and the first episode's inputs step by step. A faster inference path must give these
actions ``torch.equal``. Floating-point results depend on the CPU's kernels, so the check runs
where the file was recorded (same torch version and CPU capability) and is skipped elsewhere.

Re-record (only when the policy is meant to act otherwise): ``python tests/modules/test_shipped_policy_actions.py``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_test.evaluation import evaluate_policy, initial_state_list
from torchrl_test.methods import load_policy

RECORD = Path(__file__).parent / "data" / "shipped_policy_actions.pt"
STATES = ("square_table", 3, 999)


def _platform() -> tuple[str, str]:
    return torch.__version__.split("+")[0], torch.backends.cpu.get_cpu_capability()


def _digest(tensors) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()


def _key(name: str):
    return tuple(name.split("/")) if "/" in name else name


def _rollouts(policy, keys) -> list:
    episodes = evaluate_policy(policy, STATES[0], initial_state_list(*STATES), progress=False, keep_keys=keys)
    return [e["rollout"] for e in episodes]


@pytest.fixture(scope="module")
def record():
    record = torch.load(RECORD, weights_only=True)
    if (record["torch"], record["cpu_capability"]) != _platform():
        pytest.skip(f"recorded with torch {record['torch']} on {record['cpu_capability']}, this is "
                    f"torch {_platform()[0]} on {_platform()[1]}: float results differ across kernels")
    threads = torch.get_num_threads()
    torch.set_num_threads(record["threads"])
    yield record
    torch.set_num_threads(threads)


def test_replayed_inputs_give_the_recorded_actions(record):
    """The first episode's recorded inputs, fed step by step: independent of the env's code."""
    policy = load_policy("pretrained:test")
    replay = {_key(k): v for k, v in record["replay"].items()}
    steps = record["steps"][0]
    with torch.no_grad():
        for t in range(steps):
            out = policy(TensorDict({k: v[t] for k, v in replay.items()}, batch_size=[]))
            assert torch.equal(out["action"], record["action"][t]), f"step {t}: another action"
            assert torch.equal(out["skill"], record["skill"][t]) and torch.equal(out["return_to_go"],
                                                                                 record["return_to_go"][t])


def test_rollouts_give_the_recorded_actions(record):
    policy = load_policy("pretrained:test")
    inputs = [*policy.in_keys, policy.skill_done_key]
    rollouts = _rollouts(policy, list(dict.fromkeys([*inputs, "action", "skill", "return_to_go"])))
    observations = [r.select(*inputs) for r in rollouts]
    digest = _digest([o.get(k) for o in observations for k in sorted(o.keys(True, True), key=str)])
    assert digest == record["observation_digest"], (
        "the env gave other observations than when the actions were recorded (a change in envs/, not "
        "in the policy): the actions cannot be compared")
    assert [r.shape[0] for r in rollouts] == record["steps"]
    for name in ("action", "skill", "return_to_go"):
        assert torch.equal(torch.cat([r[name] for r in rollouts]), record[name]), name


def _record() -> None:
    torch.set_num_threads(1)
    policy = load_policy("pretrained:test")
    inputs = [*policy.in_keys, policy.skill_done_key]
    rollouts = _rollouts(policy, list(dict.fromkeys([*inputs, "action", "skill", "return_to_go"])))
    observations = [r.select(*inputs) for r in rollouts]
    torch.save({
        "torch": _platform()[0], "cpu_capability": _platform()[1], "threads": 1,
        "steps": [r.shape[0] for r in rollouts],
        **{name: torch.cat([r[name] for r in rollouts]) for name in ("action", "skill", "return_to_go")},
        "observation_digest": _digest([o.get(k) for o in observations for k in sorted(o.keys(True, True), key=str)]),
        "replay": {k if isinstance(k, str) else "/".join(k): rollouts[0].get(k).clone() for k in inputs},
    }, RECORD)


if __name__ == "__main__":
    _record()
