"""recipes/evaluate.py: checkpoints and the heuristic on the same states, Table 1's layout, resumed."""

import json
import pathlib

import pytest
from hydra import compose, initialize_config_dir

import recipes.evaluate as evaluate_recipe
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.methods import train_method

CONFIG_DIR = str(pathlib.Path(__file__).resolve().parents[2] / "recipes" / "config")
TRAINING = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2},
            "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}}}


def config(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("evaluate", overrides=[f"out_dir={tmp_path / 'eval_run'}", "episodes=1",
                                              "furniture=[square_table]", "progress=false", *overrides])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    return train_method("test", synthetic_trajectories(4, seed=0), path, TRAINING)


def test_recipe_tables_the_checkpoints_against_the_heuristic_and_reuses_its_files(checkpoint, tmp_path, monkeypatch):
    rows = evaluate_recipe.evaluate(config(tmp_path, f"policies=[{checkpoint}]"))
    assert [r["key"] for r in rows] == ["00_policy", "heuristic"]
    assert rows[0]["method"] == f"TEST (Ours) ({checkpoint})" and rows[0]["episodes_square_table"] == 1
    assert rows[1]["AR_square_table"] == pytest.approx(1.0)  # the heuristic is its own reference
    out = tmp_path / "eval_run"
    table = (out / "table.md").read_text()
    assert "TEST (Ours)" in table and "Heuristic Policy" in table and (out / "table.csv").is_file()
    recorded = json.loads((out / "eval" / "00_policy__square_table.json").read_text())
    assert len(recorded["episodes"]) == 1 and recorded["vision_noise_cm"] == 0.0

    def no_rollouts(*args, **kwargs):
        raise AssertionError("an evaluation already written ran again")

    monkeypatch.setattr(evaluate_recipe, "evaluate_policy", no_rollouts)
    again = evaluate_recipe.evaluate(config(tmp_path, f"policies=[{checkpoint}]"))
    assert json.dumps(again) == json.dumps(rows)  # the same rows (one seed: its interval over seeds is NaN)
    with pytest.raises(AssertionError, match="ran again"):  # other noise: other episodes
        evaluate_recipe.evaluate(config(tmp_path, f"policies=[{checkpoint}]", "vision_noise_cm=0.5"))
    # the heuristic row runs the dataset's demonstrator, its config in full: another config, another row
    heuristic = json.loads((out / "eval" / "heuristic__square_table.json").read_text())
    assert heuristic["source"]["max_turn"] == pytest.approx(0.2617994)  # HeuristicConfig's 15 degrees
    assert heuristic["source"]["perturb_prob"] == pytest.approx(0.3)  # dataset/square_table.yaml's
    with pytest.raises(AssertionError, match="ran again"):
        evaluate_recipe.evaluate(config(tmp_path, f"policies=[{checkpoint}]", "++dataset.heuristic.max_turn=1.0"))


def test_an_entry_of_several_checkpoints_is_one_ensemble_row(checkpoint, tmp_path, monkeypatch):
    evaluated = []
    monkeypatch.setattr(evaluate_recipe, "evaluate_policy", lambda policy, *a, **k: evaluated.append(policy) or
                        [{"success": 1.0, "steps": 50.0, "return": -5.0}])
    rows = evaluate_recipe.evaluate(config(tmp_path, f"policies=[[{checkpoint},{checkpoint}]]"))
    assert rows[0]["key"] == "00_policy_x2" and rows[0]["method"].startswith("TEST (Ours), ensemble of 2")
    assert len(evaluated[0].actor.actors) == 2


def test_recipe_refuses_bad_input_before_any_episode(checkpoint, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        evaluate_recipe.evaluate(config(tmp_path, f"policies=[{checkpoint},{tmp_path / 'missing.pt'}]"))
    with pytest.raises(ValueError, match="policies is empty"):
        evaluate_recipe.evaluate(config(tmp_path, "policies=[]"))
    with pytest.raises(ValueError, match="empty ensemble"):
        evaluate_recipe.evaluate(config(tmp_path, "policies=[[]]"))
    with pytest.raises(ValueError, match="chair"):
        evaluate_recipe.evaluate(config(tmp_path, f"policies=[{checkpoint}]", "furniture=[chair]"))
    assert not (tmp_path / "eval_run" / "eval").exists() or not list((tmp_path / "eval_run" / "eval").iterdir())
