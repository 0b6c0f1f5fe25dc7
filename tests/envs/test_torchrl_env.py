import functools

import dm_env
import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

import torchrl_test.envs.dm_env as furniture_dm_env
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureDmEnv, FurnitureEnv


@pytest.mark.parametrize("embodiment", ["floating", "jaco"])
@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_check_env_specs(furniture, embodiment):
    check_env_specs(FurnitureEnv(furniture, embodiment, seed=0), seed=0)


def test_pixels_observation():
    env = FurnitureEnv("square_table", pixels=True, pixels_size=(48, 64), seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    pixels = td["observation", "pixels"]
    assert pixels.shape == (3, 48, 64) and pixels.dtype == torch.uint8 and pixels.float().std() > 1


def test_serial_and_parallel_envs():
    serial = SerialEnv(2, functools.partial(FurnitureEnv, "stool", seed=0))
    check_env_specs(serial, seed=0)
    serial.close()
    parallel = ParallelEnv(2, functools.partial(FurnitureEnv, "square_table", seed=0), mp_start_method="fork")
    check_env_specs(parallel, seed=0)
    td = parallel.rollout(2)
    assert td["next", "observation", "tactile"].shape == (2, 2, 2, 4, 9, 7)
    parallel.close()


def _stream(seed):
    env = FurnitureEnv("square_table", vision_noise=0.002, seed=seed)
    return env.rollout(12, HeuristicPolicy("square_table", seed=seed))


def test_same_seed_same_stream_different_seed_differs():
    a, b, c = _stream(3), _stream(3), _stream(4)
    for key in (("next", "observation", "proprio"), ("next", "observation", "vision"), ("next", "observation", "tactile")):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert not torch.equal(a["next", "observation", "vision"], c["next", "observation", "vision"])


def test_observations_never_hold_the_privileged_state():
    td = FurnitureEnv("square_table", seed=0).reset()
    assert set(td["observation"].keys()) == {"proprio", "vision", "tactile"}
    assert set(td["state"].keys()) == {"leg_pose", "top_pose", "thread_depth", "achieved"}


@pytest.mark.parametrize("embodiment", ["floating", "jaco"])
def test_proprio_ends_with_the_wrist_twist_that_a_turn_changes(embodiment):
    env = FurnitureEnv("square_table", embodiment=embodiment, seed=0)
    td = env.reset()
    before = float(td["observation", "proprio"][-1])
    assert before == pytest.approx(env.task.cell.wrist_twist, abs=1e-5)
    action = torch.zeros(7)
    action[5], action[6] = 0.2, -1.0  # turn 18 degrees about world z, gripper open
    td = env.step(td.set("action", action).set("skill", torch.tensor(0)))
    after = float(td["next", "observation", "proprio"][-1])
    assert after == pytest.approx(env.task.cell.wrist_twist, abs=1e-5)
    assert after - before == pytest.approx(np.radians(18), abs=np.radians(3))


@pytest.mark.parametrize(
    "action, skill, match",
    [
        (torch.full((7,), float("nan")), 0, "NaN"),
        (torch.zeros(6), 0, "shape"),
        (torch.zeros(7), 9, "unknown skill"),
    ],
)
def test_bad_actions_are_rejected_before_physics(action, skill, match):
    env = FurnitureEnv("square_table", seed=0)
    td = env.reset()
    time = env.task.cell.data.time
    with pytest.raises(ValueError, match=match):
        env.step(td.set("action", action).set("skill", torch.tensor(skill)))
    assert env.task.cell.data.time == time


def test_max_steps_truncates():
    env = FurnitureEnv("square_table", max_steps=3, seed=0)
    td = env.rollout(10)
    assert td.shape[0] == 3 and bool(td["next", "truncated"][-1])


def test_fixed_initial_states_are_replayed():
    env = FurnitureEnv("square_table", seed=0)
    states = [env.task.sample_initial_state(np.random.default_rng(i)) for i in range(2)]
    a = FurnitureEnv("square_table", initial_states=states, seed=1).reset()
    b = FurnitureEnv("square_table", initial_states=states, seed=2).reset()
    torch.testing.assert_close(a["state", "top_pose"], b["state", "top_pose"])


def test_gymnasium_registration():
    import torchrl_test.envs  # noqa: F401

    env = gymnasium.make("torchrl_test/OneLeg-Stool-v0")
    obs, info = env.reset(seed=0)
    assert obs["tactile"].shape == (2, 4, 9, 7) and info["state"]["leg_pose"].shape == (7,)
    obs, reward, terminated, truncated, info = env.step({"action": np.zeros(7, np.float32), "skill": 0})
    assert np.isfinite(reward) and not terminated


def test_dm_env_interface():
    env = FurnitureDmEnv("square_table", seed=0)
    step = env.reset()
    assert step.first() and set(step.observation) == set(env.observation_spec())
    action = np.zeros(8)
    step = env.step(action)
    assert step.mid() and np.isfinite(step.reward)
    assert env.physics.model.nbody > 5


def test_dm_env_module_imports_the_third_party_dm_env():
    # torchrl_test/envs/dm_env.py is named like the package it wraps: its `import dm_env` is absolute.
    assert furniture_dm_env.dm_env is dm_env and furniture_dm_env is not dm_env and "site-packages" in dm_env.__file__
    assert issubclass(FurnitureDmEnv, dm_env.Environment) and furniture_dm_env.specs is dm_env.specs
