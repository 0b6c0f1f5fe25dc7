"""The goal distance and reward: one formula, on tensors (relabeling, training) and on NumPy
arrays (the cell's per-step reward)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_test.skills import GOAL_DIM, GOAL_FIELDS, Skill, goal_distance, goal_reward


def _states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 0.05, (n, GOAL_DIM))
    for field in ("ee_quat", "leg_quat"):
        start, stop = GOAL_FIELDS[field]
        q = rng.normal(size=(n, 4))
        x[:, start:stop] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return x


@pytest.mark.parametrize("skill", list(Skill))
def test_numpy_distance_is_the_tensor_distance(skill):
    s, g = _states(200, 0), _states(200, 1)
    g[:50] = s[:50]  # at the goal: the arccos at its clamp
    for a, b in zip(s, g, strict=True):
        on_arrays = goal_distance(a, b, skill)
        on_tensors = goal_distance(torch.from_numpy(a), torch.from_numpy(b), skill)
        assert isinstance(on_arrays, np.floating | np.ndarray) and not torch.is_tensor(on_arrays)
        assert float(on_arrays) == pytest.approx(float(on_tensors), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("skill", list(Skill))
def test_numpy_reward_rounds_to_the_tensor_reward(skill):
    """The env stores the reward as float32: the array and tensor rewards agree to those bits."""
    s, g = _states(200, 2), _states(200, 3)
    for i, (a, b) in enumerate(zip(s, g, strict=True)):
        reached = bool(i % 2)
        r_np = goal_reward(a, b, skill, reached=np.asarray(reached))
        r_t = goal_reward(torch.from_numpy(a), torch.from_numpy(b), skill, reached=torch.tensor(reached))
        assert np.float32(r_np) == np.float32(float(r_t))


def test_numpy_and_tensor_inputs_do_not_mix_silently():
    """A tensor with an array computes on tensors (as the relabeling does), the result a tensor."""
    a, b = _states(1, 4)[0], _states(1, 5)[0]
    assert torch.is_tensor(goal_distance(torch.from_numpy(a), b, Skill.REACH))
    with pytest.raises(ValueError, match="size 16"):
        goal_distance(a[:15], b, Skill.REACH)
