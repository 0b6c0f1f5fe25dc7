"""A user's furniture works wherever a built-in does: named on the recipes' command lines through
``furniture_module=``, collected under ``spawn`` workers, on Ray and as a spec object, evaluated
with the env's own step cap, recorded in the manifest, and given a Gymnasium id."""

import json
import os
import pathlib
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from hydra import compose, initialize_config_dir

import recipes.collect as collect_recipe
import recipes.evaluate as evaluate_recipe
from recipes.reproduce import check as check_reproduction
from recipes.utils import load_config
from torchrl_test.data import collect_dataset, load_dataset, read_manifest
from torchrl_test.data.dataset import dataset_furniture, furniture_id, spec_from_dict, spec_to_dict
from torchrl_test.data.distributed import ray_available
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs.furniture import get_furniture, register_furniture
from torchrl_test.envs.gym_env import GYM_IDS, gym_id
from torchrl_test.evaluation import check_furniture, evaluate_policy, harness, initial_state_list
from torchrl_test.methods import train_method
from torchrl_test.viz.cli import main as viz_main

REPO = pathlib.Path(__file__).resolve().parents[1]
CONFIG_DIR = str(REPO / "recipes" / "config")
MODULE = "user_pieces_for_tests"
#: The user's module: registers a longer-legged square table under its own name.
SOURCE = '''"""A user's pieces (the tests' furniture_module)."""
from torchrl_test.envs.furniture import get_furniture, register_furniture

USER_LEG = get_furniture("square_table").replace(name="user_leg", leg_length=0.07, description="a longer leg")
register_furniture(USER_LEG)
'''
TRAINING = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2},
            "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}}}


def user_spec():
    return get_furniture("square_table").replace(name="user_leg", leg_length=0.07)


@pytest.fixture(scope="module")
def pieces_dir(tmp_path_factory):
    """A directory holding the user's module, on this process's path (a subprocess gets it in PYTHONPATH)."""
    root = tmp_path_factory.mktemp("pieces")
    (root / f"{MODULE}.py").write_text(SOURCE)
    sys.path.insert(0, str(root))
    yield root
    sys.path.remove(str(root))


def compose_config(name, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose(name, overrides=list(overrides))


def test_the_collect_command_line_names_a_piece_its_module_registers(pieces_dir, tmp_path):
    path = tmp_path / "user_leg"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(pieces_dir), os.environ.get("PYTHONPATH")]))}
    result = subprocess.run(
        [sys.executable, "-m", "recipes.collect", f"furniture_module={MODULE}", "dataset.furniture=user_leg",
         f"dataset.path={path}", "dataset.num_segments=null", "dataset.num_episodes=2", "dataset.max_steps=40",
         "progress=false", "summary=false"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    manifest = read_manifest(path)
    assert manifest["furniture"] == "user_leg" and manifest["counts"]["episodes"] == 2
    assert spec_from_dict(manifest["furniture_spec"]) == user_spec()
    assert manifest["furniture_spec"]["description"] == "a longer leg"
    assert load_dataset(path)[:]["furniture"].unique().tolist() == [furniture_id("user_leg")]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    return train_method("test", synthetic_trajectories(4, seed=0), path, TRAINING)


def test_the_evaluate_recipe_tables_a_piece_its_module_registers(pieces_dir, checkpoint, tmp_path):
    out = tmp_path / "eval_run"
    rows = evaluate_recipe.evaluate(compose_config(
        "evaluate", f"furniture_module={MODULE}", "furniture=[user_leg]", f"policies=[{checkpoint}]", "episodes=1",
        "max_steps=30", f"out_dir={out}", "progress=false"))
    assert [r["key"] for r in rows] == ["00_policy", "heuristic"]
    assert rows[1]["episodes_user_leg"] == 1 and rows[1]["AR_user_leg"] == pytest.approx(1.0)
    recorded = json.loads((out / "eval" / "heuristic__user_leg.json").read_text())
    assert recorded["furniture"] == "user_leg" and recorded["max_steps"] == 30
    assert recorded["episodes"][0]["steps"] <= 30
    assert "User Leg" in (out / "table.md").read_text()


def test_an_episode_runs_to_the_envs_own_cap_and_a_failure_counts_it(monkeypatch):
    env = harness.make_eval_env("square_table", max_steps=7)
    assert harness.episode_cap(env) == 7 == env.base_env.task.config.max_steps
    # max_steps=None: the cap is the env's (episode_cap), for the rollout and for the metrics alike
    monkeypatch.setattr(harness, "episode_cap", lambda env: 5)
    states = initial_state_list("square_table", 1, seed=0)
    (episode,) = evaluate_policy(HeuristicPolicy("square_table"), "square_table", states, progress=False)
    assert episode["success"] == 0.0 and episode["steps"] == 5.0


@pytest.mark.slow  # two spawned workers import torch and MuJoCo again (about 20 s)
def test_spawned_workers_collect_a_piece_only_this_process_registered(tmp_path):
    spec = get_furniture("square_table").replace(name="spawn_leg", leg_length=0.075)
    register_furniture(spec)  # here only: a spawned worker's registry knows the built-ins alone
    config = dict(furniture="spawn_leg", num_episodes=2, seed=0, max_steps=30, progress=False)
    collect_dataset(tmp_path / "spawn", **config, num_workers=2, start_method="spawn")
    collect_dataset(tmp_path / "here", **config)
    spawned, here = read_manifest(tmp_path / "spawn"), read_manifest(tmp_path / "here")
    assert spawned["checksums"]["sha256"] == here["checksums"]["sha256"]
    assert spawned["furniture"] == "spawn_leg" and spawned["counts"]["episodes"] == 2


@pytest.mark.slow
@pytest.mark.skipif(not ray_available(), reason="ray is not installed: pip install 'torchrl_test[ray]'")
def test_ray_actors_collect_an_unregistered_spec(tmp_path):
    spec = get_furniture("square_table").replace(name="ray_leg", leg_length=0.072)
    config = dict(furniture=spec, num_episodes=2, seed=0, max_steps=30, progress=False)
    collect_dataset(tmp_path / "ray", **config, num_workers=2, backend="ray")
    collect_dataset(tmp_path / "here", **config)
    assert read_manifest(tmp_path / "ray")["checksums"] == read_manifest(tmp_path / "here")["checksums"]


def test_a_spec_object_is_collected_and_the_manifest_round_trips_it(tmp_path):
    spec = get_furniture("stool").replace(name="unregistered_stool", leg_length=0.065)
    path = tmp_path / "spec"
    rb = collect_dataset(path, furniture=spec, num_episodes=1, seed=0, max_steps=20, progress=False)
    manifest = read_manifest(path)
    assert manifest["furniture"] == "unregistered_stool" and manifest["config"]["furniture"] == "unregistered_stool"
    assert manifest["furniture_spec"] == spec_to_dict(spec)
    assert spec_from_dict(json.loads(json.dumps(manifest["furniture_spec"]))) == spec
    assert dataset_furniture(manifest) == spec  # read back though never registered
    assert rb[:]["furniture"].unique().tolist() == [furniture_id(spec)]
    assert len(load_dataset(path, furniture=spec)) == len(rb)
    again = collect_dataset(path, furniture=spec, num_episodes=1, seed=0, max_steps=20, progress=False)
    assert len(again) == len(rb)  # the same piece: the finished dataset, reopened
    with pytest.raises(FileExistsError, match="furniture_spec"):  # another piece of the same name
        collect_dataset(path, furniture=spec.replace(leg_length=0.07), num_episodes=1, seed=0, max_steps=20,
                        progress=False)
    with pytest.raises(ValueError, match="no field 'chair_back'"):
        spec_from_dict({**manifest["furniture_spec"], "chair_back": 1.0})


def test_a_piece_registered_after_import_gets_a_gymnasium_id():
    assert GYM_IDS["square_table"] == "torchrl_test/OneLeg-SquareTable-v0"  # the built-ins' ids, as before
    assert gymnasium.spec("torchrl_test/OneLeg-Stool-v0").kwargs == {"furniture": "stool"}
    spec = get_furniture("square_table").replace(name="gym_leg", leg_length=0.07)
    assert "torchrl_test/OneLeg-GymLeg-v0" not in gymnasium.registry
    register_furniture(spec)
    assert gym_id(spec) == GYM_IDS["gym_leg"] == "torchrl_test/OneLeg-GymLeg-v0"
    env = gymnasium.make("torchrl_test/OneLeg-GymLeg-v0")
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step({"action": np.zeros(7, dtype=np.float32), "skill": 0})
    assert env.unwrapped.task.spec == spec and np.isfinite(reward) and info["safety"] == 0
    env.close()
    register_furniture(spec.replace(leg_length=0.08), overwrite=True)  # the id follows the registry
    env = gymnasium.make("torchrl_test/OneLeg-GymLeg-v0")
    assert env.unwrapped.task.spec.leg_length == 0.08
    env.close()


def test_unknown_pieces_and_missing_modules_are_refused_by_name_before_any_work(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown furniture 'no_such_piece'; registered furniture: \[.*'square_table'"
                                         r".*furniture_module="):
        check_furniture("no_such_piece")
    with pytest.raises(ValueError, match="no_such_piece"):
        collect_dataset(tmp_path / "none", furniture="no_such_piece", num_episodes=1, progress=False)
    with pytest.raises(TypeError, match="furniture must be a furniture name or a FurnitureSpec"):
        collect_dataset(tmp_path / "none", furniture=3, num_episodes=1, progress=False)
    assert not (tmp_path / "none").exists()
    missing = "furniture_module=no_such_pieces_module"
    with pytest.raises(ValueError, match=r"furniture_module='no_such_pieces_module': no module 'no_such_pieces_module'"):
        evaluate_recipe.evaluate(compose_config("evaluate", missing, f"out_dir={tmp_path / 'eval'}"))
    assert not (tmp_path / "eval").exists()
    with pytest.raises(ValueError, match="furniture_module='no_such_pieces_module'"):
        collect_recipe.collect(compose_config("collect", missing, f"dataset.path={tmp_path / 'd'}"))
    with pytest.raises(ValueError, match="furniture_module='no_such_pieces_module'"):
        check_reproduction(load_config("reproduce", [missing]))
    with pytest.raises(ValueError, match="unknown furniture 'no_such_piece'"):
        check_reproduction(load_config("reproduce", ["furniture=[square_table,no_such_piece]"]))
    with pytest.raises(SystemExit) as exit_:
        viz_main(["heuristic", "--furniture-module", "no_such_pieces_module"])
    assert exit_.value.code == 2 and "--furniture-module='no_such_pieces_module'" in capsys.readouterr().err
