"""The reproduction pipeline: bad input, resumption, and the quickstart end to end (slow)."""

import json
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_test.data import read_manifest
from torchrl_test.evaluation.pipeline import default_config, run_pipeline, write_report


def test_recipe_config_holds_the_pipeline_defaults():
    # recipes.reproduce and the pipeline's callers (the demo, the tests) run the same reproduction
    recipe = OmegaConf.to_container(OmegaConf.load(Path(__file__).parents[2] / "recipes/config/reproduce.yaml"))
    recipe.pop("hydra"), recipe.pop("report_only")
    assert recipe == default_config()


def test_missing_results_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no results folder"):
        write_report(default_config(results_dir=str(tmp_path / "nowhere")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no evaluation"):
        write_report(default_config(results_dir=str(tmp_path / "empty")))


def test_an_empty_mapping_replaces_the_default():
    assert default_config(train={"squash": {}})["train"]["squash"] == {}
    assert default_config(train={"squash": {"tip_offset": 0.005}})["train"]["squash"] == {"tip_offset": 0.005}


@pytest.mark.parametrize("override, match", [({"methods": ["test", "ppo", "heuristic"]}, "unknown method"),
                                             ({"furniture": ["square_table", "chair"]}, "unknown furniture"),
                                             ({"methods": ["test"]}, "heuristic"),
                                             ({"ensembles": ["ppo"]}, "unknown method"),
                                             ({"ensembles": ["heuristic"]}, "only learned methods"),
                                             ({"train": {"ignore": ["tcp_pos", "hole_xyz"]}}, "hole_xyz"),
                                             ({"train": {"squash": {"tip_xyz": 0.01}}}, "tip_xyz"),
                                             ({"train": {"squash": {"tip_offset": 0}}}, "must be a number > 0")])
def test_bad_configuration(tmp_path, override, match):
    with pytest.raises(ValueError, match=match):
        run_pipeline({"results_dir": str(tmp_path / "r"), **override})


def _tiny(tmp_path, **extra):
    cfg = {"results_dir": str(tmp_path / "results"),
           "dataset": {"path": str(tmp_path / "data"), "num_segments": None, "num_episodes": 2},
           "methods": ["lstm_gmm", "heuristic"], "furniture": ["square_table"], "seeds": [0],
           "train": {"num_batches": 2, "batch_size": 4, "warmup_steps": 1},
           "models": {"lstm_gmm": {"hidden_size": 8}},
           "eval": {"episodes": 1}, "noise": {"method": "lstm_gmm", "levels_cm": [1.0]},
           "figures": {"tsne_episodes": 0, "videos": False}, "progress": False}
    cfg.update(extra)
    return cfg


def test_pipeline_resumes_from_its_outputs(tmp_path, capsys):
    from torchrl_test.envs.task import VISION_HOLE_FROM_TOOL, VISION_TIP_OFFSET
    from torchrl_test.evaluation.methods import read_checkpoint

    cfg = _tiny(tmp_path, train={"num_batches": 2, "batch_size": 4, "warmup_steps": 1,
                                 "ignore": ["tcp_pos", "hole_pos", "hole_from_tool"], "squash": {"tip_offset": 0.005}})
    report = run_pipeline(cfg)
    root = tmp_path / "results"
    stats = read_checkpoint(root / "checkpoints" / "lstm_gmm_seed0.pt")["observation_stats"]["vision"]
    assert torch.isinf(stats["scale"][VISION_HOLE_FROM_TOOL]).all()
    assert torch.equal(stats["squash"][VISION_TIP_OFFSET], torch.full((3,), 0.005))
    assert (root / "table1.md").exists() and (root / "table1.csv").exists() and (root / "table2.md").exists()
    assert [r["key"] for r in report["table1"]] == ["lstm_gmm", "heuristic"]
    assert report["table1"][1]["AR_square_table"] == pytest.approx(1.0)
    stamp = {p.name: p.stat().st_mtime_ns for p in (root / "eval").glob("*.json")}
    ckpt = (root / "checkpoints" / "lstm_gmm_seed0.pt").stat().st_mtime_ns
    run_pipeline(cfg)  # everything exists: nothing is retrained or re-evaluated
    assert {p.name: p.stat().st_mtime_ns for p in (root / "eval").glob("*.json")} == stamp
    assert (root / "checkpoints" / "lstm_gmm_seed0.pt").stat().st_mtime_ns == ckpt
    # an interrupted evaluation (its file missing) is redone alone
    (root / "eval" / "heuristic__square_table__seed0.json").unlink()
    run_pipeline(cfg)
    assert (root / "eval" / "heuristic__square_table__seed0.json").exists()
    runs = json.loads((root / "summary.json").read_text())["runs"]
    assert len(runs) == 3 and all(r["methods"] == ["lstm_gmm", "heuristic"] for r in runs)
    # the folder's checkpoints were trained with 2 batches: they never pass for those of 3
    with pytest.raises(ValueError, match=r"another configuration \(train.num_batches: 2 -> 3; recorded in"):
        run_pipeline({**cfg, "train": {**cfg["train"], "num_batches": 3}})
    run_pipeline({**cfg, "noise": {"method": "lstm_gmm", "levels_cm": []}, "progress": True})  # free to differ
    # the dataset folder holds another collection than the one asked for (a larger one would be
    # extended): refused, not reused
    other = {**cfg, "results_dir": str(tmp_path / "other"), "dataset": {**cfg["dataset"], "num_episodes": 1}}
    with pytest.raises(FileExistsError, match=r"num_episodes'\] \(a dataset is extended to a larger target, never cut"):
        run_pipeline(other)
    capsys.readouterr()
    run_pipeline({**other, "dataset": {**cfg["dataset"], "num_episodes": 3}})  # a larger one, into another folder
    assert "holds num_episodes=2: extending its collection to 3" in capsys.readouterr().out
    assert read_manifest(tmp_path / "data")["counts"]["episodes"] == 3


def test_the_seeds_deployed_as_one_ensemble_are_a_row_of_table1(tmp_path):
    from torchrl_test.evaluation.harness import evaluate_policy, initial_state_list
    from torchrl_test.evaluation.methods import load_policy

    cfg = _tiny(tmp_path, seeds=[0, 1], ensembles=["lstm_gmm"], noise={"method": "lstm_gmm", "levels_cm": []})
    report = run_pipeline(cfg)
    root = tmp_path / "results"
    keys = [r["key"] for r in report["table1"]]
    assert keys == ["lstm_gmm", "lstm_gmm_ensemble", "heuristic"]
    assert report["table1"][1]["method"] == "LSTM+GMM, ensemble of seeds 0, 1"
    assert report["table1"][0]["episodes_square_table"] == 2 and report["table1"][1]["episodes_square_table"] == 1
    record = json.loads((root / "eval" / "lstm_gmm__square_table__ensemble0-1.json").read_text())
    assert record["ensemble"] and record["seed"] == [0, 1]
    # the episode is the two checkpoints' ActorEnsemble on the first state
    policy = load_policy([root / "checkpoints" / f"lstm_gmm_seed{s}.pt" for s in (0, 1)])
    episode = evaluate_policy(policy, "square_table", initial_state_list("square_table", 1, 1234), seed=0,
                              progress=False)[0]
    assert episode["return"] == pytest.approx(record["episodes"][0]["return"])
    # a run of one seed has no ensemble row (and ignores the other seeds' ensemble file)
    assert [r["key"] for r in write_report(default_config(**{**cfg, "seeds": [0]}))["table1"]] == ["lstm_gmm",
                                                                                                   "heuristic"]
    # nor has a configuration whose ensembles are not among its methods
    assert "lstm_gmm_ensemble" not in [r["key"] for r in write_report(default_config(**{**cfg, "ensembles": []}))["table1"]]


@pytest.mark.slow
def test_quickstart_end_to_end(tmp_path, capsys):
    from recipes.demo import main

    report = main(["--results-dir", str(tmp_path / "demo"), "--dataset", str(tmp_path / "data"),
                   "--collect-episodes", "3", "--batches", "5", "--eval-episodes", "2", "--scripted-episodes", "1",
                   "--quiet"])
    out = capsys.readouterr().out
    assert "Scripted one-leg assembly" in out
    assert "| Method (Square Table / Stool) | AR (↑) | ASR (↑) | AS (↓) |" in out
    assert [r["key"] for r in report["table1"]] == ["lstm_gmm", "test", "heuristic"]
    assert all("AS_stool" in r for r in report["table1"])


def test_other_initial_states_are_reevaluated(tmp_path):
    cfg = _tiny(tmp_path)
    run_pipeline(cfg)
    path = tmp_path / "results" / "eval" / "heuristic__square_table__seed0.json"
    before = json.loads(path.read_text())
    cfg["eval"] = {"episodes": 2}
    run_pipeline(cfg)
    after = json.loads(path.read_text())
    assert len(before["episodes"]) == 1 and len(after["episodes"]) == 2
    assert after["initial_states"][0] == before["initial_states"][0]


def test_the_heuristic_row_runs_at_the_demonstrators_pace_without_its_noise(tmp_path):
    data = {"path": str(tmp_path / "data"), "num_segments": None, "num_episodes": 2,
            "heuristic": {"max_turn": 1.2, "perturb_prob": 0.3}}
    cfg = _tiny(tmp_path, dataset=data)
    run_pipeline(cfg)
    path = tmp_path / "results" / "eval" / "heuristic__square_table__seed0.json"
    record = json.loads(path.read_text())
    assert record["heuristic_pace"]["max_turn"] == 1.2 and "perturb_prob" not in record["heuristic_pace"]
    # a file without the pace (older versions ran the default one) is redone at the demonstrator's
    del record["heuristic_pace"]
    path.write_text(json.dumps(record))
    run_pipeline(cfg)
    assert json.loads(path.read_text())["heuristic_pace"]["max_turn"] == 1.2
    # ... and kept where the demonstrator ran the default pace (the reproduction's turns are faster)
    from torchrl_test.data.heuristics import HeuristicConfig

    plain = _tiny(tmp_path, results_dir=str(tmp_path / "plain"),
                  dataset={"path": str(tmp_path / "plain_data"), "num_segments": None, "num_episodes": 2,
                           "heuristic": {"max_turn": HeuristicConfig().max_turn}})
    run_pipeline(plain)
    path = tmp_path / "plain" / "eval" / "heuristic__square_table__seed0.json"
    record = json.loads(path.read_text())
    del record["heuristic_pace"]
    path.write_text(json.dumps(record))
    stamp = path.stat().st_mtime_ns
    run_pipeline(plain)
    assert path.stat().st_mtime_ns == stamp


def test_dataset_of_an_old_schema_is_a_clear_error(tmp_path):
    from torchrl_test.data.dataset import DatasetError

    cfg = _tiny(tmp_path)
    run_pipeline(cfg)
    manifest = tmp_path / "data" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["schema_version"] -= 1
    manifest.write_text(json.dumps(m))
    cfg["results_dir"] = str(tmp_path / "other")
    with pytest.raises(DatasetError, match="schema version"):
        run_pipeline(cfg)
