"""The reproduction (recipes/reproduce.py): its configuration, bad input, resumption, the ensemble row,
the skill embeddings of its t-SNE, and the quickstart end to end (slow)."""

import json

import pytest
import torch

import recipes.reproduce as reproduce
from recipes.reproduce import run
from recipes.utils import load_config, skill_embeddings, training_sections, write_report
from torchrl_test.data import read_manifest
from torchrl_test.envs.observations import VISION
from torchrl_test.methods import CONFIG_SECTIONS, load_policy, read_checkpoint, train_method


def test_the_recipes_share_one_copy_of_the_training_configuration():
    # recipes.reproduce and recipes.train (and the demo, the tests) train with training.yaml's sections
    training = load_config("training")
    assert set(training) == set(CONFIG_SECTIONS)
    assert training_sections(load_config("reproduce")) == training == training_sections(load_config("train"))
    assert load_config("reproduce")["dataset"] == load_config("train")["dataset"] == load_config("evaluate")["dataset"]
    assert training["preprocess"]["squash"] == {"tip_offset": 0.005}
    assert training["preprocess"]["ignore"] == ["tcp_pos", "hole_pos", "hole_from_tool"]


def test_a_null_section_field_replaces_the_default():
    # "preprocess.squash=null" trains without squash ("={}" is merged into the default by Hydra)
    assert load_config("reproduce", ["preprocess.squash=null"])["preprocess"]["squash"] is None
    assert load_config("reproduce", ["preprocess.squash={tip_offset:0.01}"])["preprocess"]["squash"] == {
        "tip_offset": 0.01}


def test_missing_results_folder(tmp_path):
    cfg = load_config("reproduce")
    with pytest.raises(FileNotFoundError, match=r"results folder .*nowhere holds no evaluation"):
        write_report(cfg, tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"results folder .*empty holds no evaluation"):
        write_report(cfg, tmp_path / "empty")


@pytest.mark.parametrize("override, error, match", [
    ("methods=[test,ppo,heuristic]", ValueError, "unknown method 'ppo'"),
    ("furniture=[square_table,chair]", ValueError, "unknown furniture 'chair'"),
    ("methods=[test]", ValueError, "must include 'heuristic'"),
    ("seeds=[]", ValueError, "at least one training seed"),
    ("ensembles=[ppo]", ValueError, "unknown method 'ppo'"),
    ("ensembles=[heuristic]", ValueError, "only learned methods"),
    ("noise.furniture=[stool]", None, None),  # the sweep's furniture among furniture: fine
    ("noise.furniture=stool", ValueError, "noise.furniture must be a list"),
    ("noise.furniture=[stool,chair]", ValueError, "noise.furniture 'chair' is not among furniture"),
    ("preprocess.ignore=[tcp_pos,hole_xyz]", KeyError, "unknown observation field 'hole_xyz'"),
    ("+preprocess.squash.tip_xyz=0.01", KeyError, "unknown observation field 'tip_xyz'"),
    ("preprocess.squash={tip_offset:0}", ValueError, "squash scale of 'tip_offset' must be a number > 0"),
    ("preprocess.frame=tool", ValueError, "frame must be one of"),
    ("+preprocess.frames=hole", KeyError, r"unknown preprocess fields \['frames'\]"),
    ("data.batch_size=0", ValueError, r"data\.batch_size must be a positive integer"),
    ("train.num_batches=0", ValueError, r"train\.num_batches must be a positive integer"),
    ("+optim.momentum=0.9", KeyError, r"unknown optim fields \['momentum'\]"),
])
def test_bad_configuration_is_refused_before_any_work(tmp_path, monkeypatch, override, error, match):
    def no_work(*args, **kwargs):
        raise AssertionError("the reproduction started its work")

    monkeypatch.setattr(reproduce, "make_dataset", no_work)  # collecting the default dataset takes hours
    cfg = load_config("reproduce", [f"results_dir={tmp_path / 'r'}", f"dataset.path={tmp_path / 'data'}", override])
    if error is None:
        with pytest.raises(AssertionError, match="started its work"):
            run(cfg)
        return
    with pytest.raises(error, match=match):
        run(cfg)
    assert not (tmp_path / "r").exists()


TINY = ["dataset.num_segments=null", "dataset.num_episodes=2", "methods=[lstm_gmm,heuristic]",
        "furniture=[square_table]", "seeds=[0]", "train.num_batches=2", "data.batch_size=4", "optim.warmup_steps=1",
        "models.lstm_gmm.hidden_size=8", "eval.episodes=1", "noise.method=lstm_gmm", "noise.levels_cm=[1.0]",
        "noise.furniture=[square_table]", "figures.tsne_episodes=0", "figures.videos=false", "progress=false"]


def tiny(tmp_path, *overrides):
    return load_config("reproduce", [f"results_dir={tmp_path / 'results'}", f"dataset.path={tmp_path / 'data'}",
                                     *TINY, *overrides])


def test_reproduction_resumes_from_its_outputs(tmp_path, capsys):
    cfg = tiny(tmp_path)
    report = run(cfg)
    root = tmp_path / "results"
    stats = read_checkpoint(root / "checkpoints" / "lstm_gmm_seed0.pt")["preprocessing"]["observation_stats"]["vision"]
    assert torch.isinf(stats["scale"][VISION.slice("hole_from_tool")]).all()  # training.yaml's ignore and squash
    assert torch.equal(stats["squash"][VISION.slice("tip_offset")], torch.full((3,), 0.005))
    assert (root / "table1.md").exists() and (root / "table1.csv").exists() and (root / "table2.md").exists()
    assert [r["key"] for r in report["table1"]] == ["lstm_gmm", "heuristic"]
    assert report["table1"][1]["AR_square_table"] == pytest.approx(1.0)
    stamp = {p.name: p.stat().st_mtime_ns for p in (root / "eval").glob("*.json")}
    assert len(stamp) == 3  # lstm_gmm, its noise sweep, the heuristic
    ckpt = (root / "checkpoints" / "lstm_gmm_seed0.pt").stat().st_mtime_ns
    assert not (root / "checkpoints" / "lstm_gmm_seed0.trainer.pt").exists()  # a finished training's state goes
    run(cfg)  # everything exists: nothing is retrained or re-evaluated
    assert {p.name: p.stat().st_mtime_ns for p in (root / "eval").glob("*.json")} == stamp
    assert (root / "checkpoints" / "lstm_gmm_seed0.pt").stat().st_mtime_ns == ckpt
    # an interrupted evaluation (its file missing) is redone alone
    (root / "eval" / "heuristic__square_table__seed0.json").unlink()
    run(cfg)
    assert (root / "eval" / "heuristic__square_table__seed0.json").exists()
    runs = json.loads((root / "summary.json").read_text())["runs"]
    assert len(runs) == 3 and all(r["methods"] == ["lstm_gmm", "heuristic"] for r in runs)
    # the folder's checkpoints were trained with 2 batches: they never pass for those of 3
    with pytest.raises(ValueError, match=r"another configuration \(train.num_batches: 2 -> 3; recorded in"):
        run({**cfg, "train": {**cfg["train"], "num_batches": 3}})
    run({**cfg, "noise": {**cfg["noise"], "levels_cm": []}, "progress": True})  # free to differ
    # the dataset folder holds another collection than the one asked for (a larger one would be
    # extended): refused, not reused
    other = {**cfg, "results_dir": str(tmp_path / "other"), "dataset": {**cfg["dataset"], "num_episodes": 1}}
    with pytest.raises(FileExistsError, match=r"num_episodes'\] \(a dataset is extended to a larger target, never cut"):
        run(other)
    capsys.readouterr()
    run({**other, "dataset": {**cfg["dataset"], "num_episodes": 3}})  # a larger one, into another folder
    assert "holds num_episodes=2: extending its collection to 3" in capsys.readouterr().out
    assert read_manifest(tmp_path / "data")["counts"]["episodes"] == 3


def test_every_stage_records_its_wall_time_and_a_rerun_its_reused_stages(tmp_path):
    cfg = tiny(tmp_path)
    run(cfg)
    root = tmp_path / "results"
    record = json.loads((root / "summary.json").read_text())["runs"][-1]
    names = ["dataset", "train lstm_gmm seed 0", "eval heuristic square_table seed 0",
             "eval lstm_gmm square_table seed 0", "eval lstm_gmm square_table seed 0 noise 1.0cm", "report"]
    first = record["stages"]
    assert [s["stage"] for s in first] == names
    assert all(s["seconds"] > 0 and not s["reused"] for s in first)  # everything was done by this run
    assert sum(s["seconds"] for s in first) <= record["timings"]["total_s"]
    # the collection's own wall time is its manifest's; an evaluation's stage holds its file's rollouts
    assert first[0]["collection_s"] == read_manifest(tmp_path / "data")["sessions"][0]["seconds"]
    evaluated = json.loads((root / "eval" / "lstm_gmm__square_table__seed0.json").read_text())["seconds"]
    assert first[3]["seconds"] >= evaluated
    table = (root / "stages.md").read_text()
    assert f"| train lstm_gmm seed 0 | {first[1]['seconds']:.1f} | no |" in table
    assert f"Total: {record['timings']['total_s']:.0f} s (6 stages, 0 reused from disk)." in table
    (root / "videos").mkdir()
    (root / "videos" / "heuristic_square_table.gif").write_bytes(b"")  # a video already there
    run({**cfg, "figures": {**cfg["figures"], "videos": True}})
    second = json.loads((root / "summary.json").read_text())["runs"][-1]["stages"]
    assert [s["stage"] for s in second] == [*names, "video heuristic square_table"]
    assert [s["reused"] for s in second] == [True] * 5 + [False, True]  # only the report is rebuilt
    assert second[0]["collection_s"] == first[0]["collection_s"]
    table = (root / "stages.md").read_text()
    assert "| dataset |" in table and f"| yes (its collection: {first[0]['collection_s']:.0f} s) |" in table
    assert "(7 stages, 6 reused from disk)." in table


def test_an_interrupted_training_resumes_from_its_trainer_checkpoint(tmp_path, monkeypatch):
    cfg = tiny(tmp_path, "checkpoint_interval=1", "train.num_batches=3")
    root = tmp_path / "results"
    calls = []
    train = reproduce.train_method

    def interrupted(*args, **kwargs):
        calls.append(kwargs["resume"])
        if len(calls) == 1:  # the first run stops after its first trainer checkpoint
            trainer_state = kwargs["checkpoint_path"]
            from torchrl_test.trainers import CheckpointHook

            save = CheckpointHook.save

            def stop(hook):
                save(hook)
                raise KeyboardInterrupt

            monkeypatch.setattr(CheckpointHook, "save", stop)
            try:
                return train(*args, **kwargs)
            finally:
                monkeypatch.setattr(CheckpointHook, "save", save)
                assert trainer_state.exists()
        return train(*args, **kwargs)

    monkeypatch.setattr(reproduce, "train_method", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    assert not (root / "checkpoints" / "lstm_gmm_seed0.pt").exists()
    run(cfg)
    assert calls == [False, True]
    assert read_checkpoint(root / "checkpoints" / "lstm_gmm_seed0.pt")["train"]["num_batches"] == 3
    assert not (root / "checkpoints" / "lstm_gmm_seed0.trainer.pt").exists()


def test_the_seeds_deployed_as_one_ensemble_are_a_row_of_table1(tmp_path):
    from torchrl_test.evaluation import evaluate_policy, initial_state_list

    cfg = tiny(tmp_path, "seeds=[0,1]", "ensembles=[lstm_gmm]", "noise.levels_cm=[]")
    report = run(cfg)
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
    assert [r["key"] for r in write_report({**cfg, "seeds": [0]}, root)["table1"]] == ["lstm_gmm", "heuristic"]
    # nor has a configuration whose ensembles are not among its methods
    assert "lstm_gmm_ensemble" not in [r["key"] for r in write_report({**cfg, "ensembles": []}, root)["table1"]]


@pytest.mark.slow
def test_the_run_from_scratch_end_to_end(tmp_path, capsys):
    from recipes.from_scratch import main

    report = main(["--results-dir", str(tmp_path / "demo"), "--dataset", str(tmp_path / "data"),
                   "--collect-episodes", "3", "--batches", "5", "--eval-episodes", "2", "--scripted-episodes", "1",
                   "--quiet"])
    out = capsys.readouterr().out
    assert "Scripted one-leg assembly" in out
    assert "| Method (Square Table / Stool) | AR (↑) | ASR (↑) | AS (↓) |" in out
    assert [r["key"] for r in report["table1"]] == ["lstm_gmm", "test", "heuristic"]
    assert all("AS_stool" in r for r in report["table1"])


def test_other_initial_states_are_reevaluated(tmp_path):
    cfg = tiny(tmp_path)
    run(cfg)
    path = tmp_path / "results" / "eval" / "heuristic__square_table__seed0.json"
    before = json.loads(path.read_text())
    run({**cfg, "eval": {**cfg["eval"], "episodes": 2}})
    after = json.loads(path.read_text())
    assert len(before["episodes"]) == 1 and len(after["episodes"]) == 2
    assert after["initial_states"][0] == before["initial_states"][0]


def test_the_heuristic_row_runs_the_collecting_demonstrator_with_its_noise(tmp_path):
    # the heuristic alone: no learned method, so no dataset is collected
    cfg = tiny(tmp_path, "methods=[heuristic]", "++dataset.heuristic.max_turn=1.2", "dataset.heuristic.perturb_prob=0.3")
    run(cfg)
    assert not (tmp_path / "data").exists()
    path = tmp_path / "results" / "eval" / "heuristic__square_table__seed0.json"
    record = json.loads(path.read_text())
    assert record["heuristic_config"]["max_turn"] == 1.2 and record["heuristic_config"]["perturb_prob"] == 0.3
    stamp = path.stat().st_mtime_ns
    run(cfg)
    assert path.stat().st_mtime_ns == stamp  # the same config: kept
    # a file without the config, or of another config, is redone with the demonstrator's
    del record["heuristic_config"]
    path.write_text(json.dumps(record))
    run(cfg)
    assert json.loads(path.read_text())["heuristic_config"]["max_turn"] == 1.2
    faster = {**cfg, "dataset": {**cfg["dataset"], "heuristic": {**cfg["dataset"]["heuristic"], "max_turn": 1.4}}}
    run({**faster, "results_dir": str(tmp_path / "faster")})  # (another dataset: another results folder)
    assert json.loads((tmp_path / "faster" / "eval" / path.name).read_text())["heuristic_config"]["max_turn"] == 1.4


def test_dataset_of_an_old_schema_is_a_clear_error(tmp_path):
    from torchrl_test.data.dataset import DatasetError

    cfg = tiny(tmp_path)
    run(cfg)
    manifest = tmp_path / "data" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["schema_version"] -= 1
    manifest.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="schema version"):
        run({**cfg, "results_dir": str(tmp_path / "other")})


def test_skill_embeddings_are_the_deployed_encoders_of_the_first_member(tmp_path):
    from torchrl_test.data.synthetic import synthetic_trajectories
    from torchrl_test.evaluation import make_eval_env

    steps = synthetic_trajectories(6, seed=0)
    config = {"data": {"context_length": 5, "batch_size": 4}, "train": {"num_batches": 2},
              "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
                         "lstm_gmm": {"hidden_size": 16}}}
    paths = [train_method("test", steps, tmp_path / f"t{s}.pt", config, seed=s) for s in (0, 1)]
    policy = load_policy(paths[1])
    env = make_eval_env("square_table", transform=policy.env_transform, seed=0)
    rollout = env.rollout(6, load_policy(paths[1], env=env))  # a policy's own episode, in its transformed env
    env.close()
    heuristic = make_eval_env("square_table", seed=0).rollout(6, _heuristic())  # the cell's own observations
    for episode in (rollout, heuristic):
        first, second = (skill_embeddings(load_policy(p), episode) for p in paths)
        assert first.shape == (6, 16) and not (first == second).all()
        assert (skill_embeddings(load_policy(paths), episode) == first).all()
    lstm = train_method("lstm_gmm", steps, tmp_path / "l.pt", config)
    with pytest.raises(ValueError, match="no 'hidden'"):
        skill_embeddings(load_policy(lstm), rollout)


def _heuristic():
    from torchrl_test.data.heuristics import HeuristicPolicy

    return HeuristicPolicy("square_table")
