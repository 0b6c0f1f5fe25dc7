"""A sweep of bad inputs over the public entry points: each is refused with the expected error
type, before any work, and a message that names the faulty field or key and what is accepted."""

import functools
import math

import numpy as np
import pytest
import torch

from recipes.reproduce import check as check_reproduction
from recipes.utils import load_config
from torchrl_test.data import collect_dataset
from torchrl_test.data.heuristics import HeuristicConfig
from torchrl_test.envs.cell import CellConfig
from torchrl_test.envs.dm_env import FurnitureDmEnv
from torchrl_test.envs.furniture import Hole, get_furniture
from torchrl_test.envs.gym_env import FurnitureGymEnv
from torchrl_test.envs.task import OneLegAssembly, TaskConfig
from torchrl_test.envs.torchrl_env import FurnitureEnv
from torchrl_test.modules import target_returns
from torchrl_test.skills import skill_index


@functools.cache
def torchrl_env():
    return FurnitureEnv("square_table", seed=0)


@functools.cache
def dm():
    env = FurnitureDmEnv("square_table", seed=0)
    env.reset()
    return env


@functools.cache
def gym():
    env = FurnitureGymEnv("square_table")
    env.reset(seed=0)
    return env


def torchrl_step(action=None, skill=torch.tensor(0)):
    env = torchrl_env()
    td = env.reset()
    td.set("action", torch.zeros(7) if action is None else action)
    td.set("skill", skill)
    return env.step(td)


def dm_step(action):
    return dm().step(np.asarray(action))


def gym_step(action):
    return gym().step(action)


def task(**fields):
    return OneLegAssembly("square_table", config=TaskConfig(**fields))


def cell(**fields):
    return OneLegAssembly("square_table", config=TaskConfig(cell=CellConfig(**fields)))


def collect(tmp, **kwargs):
    return collect_dataset(tmp / "ds", progress=False, **{"num_episodes": 1, **kwargs})


def reproduction(*overrides):
    """The reproduction recipe's command line ``python -m recipes.reproduce <overrides>``, checked
    as the recipe checks it before collecting or training anything."""
    return check_reproduction(load_config("reproduce", list(overrides)))


ZERO7 = [0.0] * 7
CASES = [
    # TaskConfig ranges, checked when the task is built
    ("task top_x low > high", lambda t: task(top_x=(0.03, -0.03)), ValueError, "TaskConfig.top_x"),
    ("task leg_yaw low > high", lambda t: task(leg_yaw=(1.0, -1.0)), ValueError, "TaskConfig.leg_yaw"),
    ("task rack_y one number", lambda t: task(rack_y=(0.1,)), ValueError, "TaskConfig.rack_y"),
    ("task top_y NaN", lambda t: task(top_y=(math.nan, 0.0)), ValueError, "TaskConfig.top_y"),
    ("task max_translation < 0", lambda t: task(max_translation=-0.06), ValueError, "TaskConfig.max_translation"),
    ("task max_rotation 0", lambda t: task(max_rotation=0.0), ValueError, "TaskConfig.max_rotation"),
    ("task max_steps 0", lambda t: task(max_steps=0), ValueError, "TaskConfig.max_steps"),
    ("task depth_tolerance < 0", lambda t: task(depth_tolerance=-1e-3), ValueError, "TaskConfig.depth_tolerance"),
    # CellConfig
    ("cell vision_rotation_noise < 0", lambda t: cell(vision_rotation_noise=-0.1), ValueError,
     "CellConfig.vision_rotation_noise"),
    ("cell vision_noise < 0", lambda t: cell(vision_noise=-0.01), ValueError, "CellConfig.vision_noise"),
    ("cell vision_latency NaN", lambda t: cell(vision_latency=math.nan), ValueError, "CellConfig.vision_latency"),
    ("cell control_dt 0", lambda t: cell(control_dt=0.0), ValueError, "CellConfig.control_dt"),
    ("cell workspace inverted", lambda t: cell(workspace_low=(0.3, -0.25, 0.01)), ValueError,
     "CellConfig.workspace_low"),
    ("gym vision_noise < 0", lambda t: FurnitureGymEnv(vision_noise=-1.0), ValueError, "CellConfig.vision_noise"),
    # Furniture holes
    ("hole x NaN", lambda t: get_furniture("square_table").replace(holes=(Hole(math.nan, 0.0),)), ValueError,
     "holes[0].x"),
    ("hole y inf", lambda t: get_furniture("square_table").replace(holes=(Hole(0.0, math.inf),)), ValueError,
     "holes[0].y"),
    ("hole tilt_direction NaN", lambda t: get_furniture("square_table").replace(
        holes=(Hole(0.0, 0.0, 0.0, math.nan),)), ValueError, "holes[0].tilt_direction"),
    # Gymnasium env's max_steps, as FurnitureEnv refuses it
    ("gym max_steps 0", lambda t: FurnitureGymEnv(max_steps=0), ValueError, "max_steps"),
    ("gym max_steps -1", lambda t: FurnitureGymEnv(max_steps=-1), ValueError, "max_steps"),
    ("gym max_steps 2.5", lambda t: FurnitureGymEnv(max_steps=2.5), ValueError, "max_steps"),
    ("torchrl max_steps 0", lambda t: FurnitureEnv(max_steps=0), ValueError, "max_steps"),
    # collect_dataset's arguments, named
    ("collect num_segments 3.5", lambda t: collect(t, num_episodes=None, num_segments=3.5), TypeError, "num_segments"),
    ("collect num_segments 'abc'", lambda t: collect(t, num_episodes=None, num_segments="abc"), TypeError,
     "num_segments"),
    ("collect num_segments 0", lambda t: collect(t, num_episodes=None, num_segments=0), ValueError, "num_segments"),
    ("collect num_episodes True", lambda t: collect(t, num_episodes=True), TypeError, "num_episodes"),
    ("collect num_episodes -2", lambda t: collect(t, num_episodes=-2), ValueError, "num_episodes"),
    ("collect seed -1", lambda t: collect(t, seed=-1), ValueError, "seed"),
    ("collect seed 'abc'", lambda t: collect(t, seed="abc"), TypeError, "seed"),
    ("collect seed 1.5", lambda t: collect(t, seed=1.5), TypeError, "seed"),
    ("collect num_workers 0", lambda t: collect(t, num_workers=0), ValueError, "num_workers"),
    # TorchRL front end: skills and actions are not coerced
    ("torchrl skill float", lambda t: torchrl_step(skill=torch.tensor(1.0)), TypeError, "'skill'"),
    ("torchrl skill float 1.7", lambda t: torchrl_step(skill=torch.tensor(1.7)), TypeError, "integer skill index"),
    ("torchrl skill vector", lambda t: torchrl_step(skill=torch.tensor([1, 2])), ValueError, "'skill'"),
    ("torchrl skill bool", lambda t: torchrl_step(skill=torch.tensor(True)), TypeError, "'skill'"),
    ("torchrl skill 5", lambda t: torchrl_step(skill=torch.tensor(5)), ValueError, "[0, 5)"),
    ("torchrl skill -1", lambda t: torchrl_step(skill=torch.tensor(-1)), ValueError, "[0, 5)"),
    ("torchrl action complex", lambda t: torchrl_step(action=torch.zeros(7, dtype=torch.complex64)), TypeError,
     "'action'"),
    ("torchrl action NaN", lambda t: torchrl_step(action=torch.full((7,), math.nan)), ValueError, "'action'"),
    ("torchrl action shape", lambda t: torchrl_step(action=torch.zeros(8)), ValueError, "'action'"),
    # dm_env front end: the skill is action[7], a whole number, never rounded
    ("dm skill 1.5", lambda t: dm_step([*ZERO7, 1.5]), TypeError, "action[7]"),
    ("dm skill 0.6", lambda t: dm_step([*ZERO7, 0.6]), TypeError, "integer skill index"),
    ("dm skill 5.0", lambda t: dm_step([*ZERO7, 5.0]), ValueError, "action[7]"),
    ("dm skill NaN", lambda t: dm_step([*ZERO7, math.nan]), TypeError, "action[7]"),
    ("dm action complex", lambda t: dm_step(np.zeros(8, dtype=complex)), TypeError, "real numbers"),
    ("dm action strings", lambda t: dm_step(["a"] * 8), TypeError, "real numbers"),
    ("dm action shape", lambda t: dm_step(np.zeros(7)), ValueError, "shape"),
    # Gymnasium front end
    ("gym skill float", lambda t: gym_step({"action": np.zeros(7), "skill": 1.0}), TypeError, "'skill'"),
    ("gym skill vector", lambda t: gym_step({"action": np.zeros(7), "skill": np.array([1, 2])}), ValueError,
     "'skill'"),
    ("gym skill bool", lambda t: gym_step({"action": np.zeros(7), "skill": True}), TypeError, "'skill'"),
    ("gym skill string", lambda t: gym_step({"action": np.zeros(7), "skill": "pick"}), TypeError, "'skill'"),
    ("gym skill 7", lambda t: gym_step({"action": np.zeros(7), "skill": 7}), ValueError, "[0, 5)"),
    ("gym skill float array", lambda t: gym_step({"action": np.zeros(7), "skill": np.array(2.0)}), TypeError,
     "'skill'"),
    ("gym no skill key", lambda t: gym_step({"action": np.zeros(7)}), KeyError, "'skill'"),
    ("gym action not a dict", lambda t: gym_step(np.zeros(8)), KeyError, "'action' and 'skill'"),
    ("gym action complex", lambda t: gym_step({"action": np.zeros(7, dtype=complex), "skill": 0}), TypeError,
     "real numbers"),
    ("gym step before reset", lambda t: FurnitureGymEnv().step({"action": np.zeros(7), "skill": 0}), RuntimeError,
     "before reset"),
    # the shared skill check
    ("skill_index list", lambda t: skill_index([0]), TypeError, "'skill'"),
    ("skill_index None", lambda t: skill_index(None), TypeError, "'skill'"),
    # the demonstrator's pace and a policy's target returns
    ("heuristic pace_range high < low", lambda t: HeuristicConfig(pace_range=(2.0, 1.0)), ValueError,
     "HeuristicConfig.pace_range"),
    ("heuristic pace_range 0", lambda t: HeuristicConfig(pace_range=(0.0, 1.0)), ValueError,
     "HeuristicConfig.pace_range"),
    ("heuristic pace_range NaN", lambda t: HeuristicConfig(pace_range=(math.nan, 1.0)), ValueError,
     "HeuristicConfig.pace_range"),
    ("target returns of 2 skills", lambda t: target_returns([1.0, 2.0]), ValueError, "one per skill"),
    ("target return inf", lambda t: target_returns(math.inf), ValueError, "finite"),
    # the reproduction's command line, refused before the dataset is collected
    ("reproduce target_quantile 1.5", lambda t: reproduction("policy.target_quantile=1.5"), ValueError,
     "policy.target_quantile"),
    ("reproduce relabel strategy", lambda t: reproduction("data.relabel=sometimes"), ValueError, "data.relabel"),
    ("reproduce relabel_copies 0", lambda t: reproduction("data.relabel_copies=0"), ValueError,
     "data.relabel_copies"),
    ("reproduce batch_size 0", lambda t: reproduction("data.batch_size=0"), ValueError, "data.batch_size"),
    ("reproduce num_batches -1", lambda t: reproduction("train.num_batches=-1"), ValueError, "train.num_batches"),
    ("reproduce sweep quantile 0.7", lambda t: reproduction("return_sweep.quantiles=[0.7]"), ValueError,
     "return_sweep.quantiles"),
    ("reproduce sweep quantile 'high'", lambda t: reproduction("return_sweep.quantiles=[high]"), ValueError,
     "return_sweep.quantiles"),
    ("reproduce sweep of a BC method", lambda t: reproduction("return_sweep.method=lstm_gmm"), ValueError,
     "return_sweep.method"),
    ("reproduce sweep furniture", lambda t: reproduction("return_sweep.furniture=stool", "furniture=[square_table]",
                                                         "noise.furniture=[square_table]"),
     ValueError, "return_sweep.furniture"),
    ("reproduce noise furniture", lambda t: reproduction("furniture=[square_table]"), ValueError,
     "noise.furniture 'stool'"),
    ("reproduce noise furniture not a list", lambda t: reproduction("noise.furniture=stool"), ValueError,
     "noise.furniture must be a list"),
    ("reproduce no heuristic", lambda t: reproduction("methods=[test]"), ValueError, "'heuristic'"),
    ("reproduce unknown method", lambda t: reproduction("methods=[tset,heuristic]"), ValueError, "unknown method"),
    ("reproduce no seed", lambda t: reproduction("seeds=[]"), ValueError, "training seed"),
    ("reproduce heuristic ensemble", lambda t: reproduction("ensembles=[heuristic]"), ValueError, "ensembles"),
    ("reproduce unknown furniture", lambda t: reproduction("furniture=[chair]"), ValueError, "chair"),
]


@pytest.mark.parametrize("name, call, error, match", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_with_a_clear_error(tmp_path, name, call, error, match):
    with pytest.raises(error) as info:
        call(tmp_path)
    assert match in str(info.value), f"{name}: {info.value}"
    assert not (tmp_path / "ds").exists()  # refused before any write


def test_sweep_count():
    assert len(CASES) >= 70


def test_good_inputs_still_step():
    """What stays accepted: integer skills of every form, whole-number dm_env skills, and
    out-of-bounds actions (clipped by the cell, as the envs' docstrings say)."""
    torchrl_step(skill=torch.tensor(1))
    torchrl_step(skill=torch.tensor([2]), action=torch.full((7,), 3.0))
    dm_step([*ZERO7, 2.0])
    gym_step({"action": np.full(7, -4.0), "skill": np.int64(3)})
    gym_step({"action": np.zeros(7), "skill": 0})
