"""recipes/train.py end to end: synthetic data (train, then resume to a longer run) and a collected dataset."""

import re

import pytest
import torch

from recipes.train import train
from recipes.utils import load_config
from torchrl_test.methods import get_method, load_policy, make_policy, read_checkpoint


def config(run_dir, *overrides, synthetic=True):
    return load_config("train", [
        f"run_dir={run_dir}",
        "device=cpu",
        *(["dataset=synthetic", "dataset.num_episodes=3"] if synthetic else []),
        "data.context_length=4",
        "data.batch_size=8",
        "models.test.embed_dim=16",
        "models.test.num_layers=1",
        "models.test.num_heads=2",
        "models.test.ensemble_size=2",
        "optim.warmup_steps=2",
        "progress=false",
        "logger.log_interval=1",
        *overrides,
    ])


def trainer_state(run_dir) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["trainer"]


def test_recipe_trains_and_resumes(tmp_path):
    path = train(config(tmp_path, "train.num_batches=3", "+loss.mode=alternating"))
    assert path == tmp_path / "policy.pt" and read_checkpoint(path)["train"]["num_batches"] == 3
    assert trainer_state(tmp_path)["collector"]["batches_done"] == 3
    rows = (tmp_path / "logs" / "test" / "scalars" / "loss_stm.csv").read_text().splitlines()
    assert len(rows) == 3
    optim_steps = (tmp_path / "logs" / "test" / "scalars" / "optim_steps.csv").read_text().splitlines()
    assert float(optim_steps[-1].split(",")[1]) == 6  # alternating: an STM and a TEPO step per batch
    train(config(tmp_path, "train.num_batches=5", "+loss.mode=alternating"))  # a longer run resumes
    assert trainer_state(tmp_path)["collector"]["batches_done"] == 5
    assert read_checkpoint(tmp_path / "policy.pt")["train"]["num_batches"] == 5
    assert len((tmp_path / "logs" / "test" / "scalars" / "loss_stm.csv").read_text().splitlines()) == 5
    with pytest.raises(RuntimeError, match=rf"{re.escape(str(tmp_path))}.*another configuration.*'loss.mode'"):
        train(config(tmp_path, "train.num_batches=6"))  # a resumed run keeps its configuration


def test_recipe_ablation_without_tactile(tmp_path):
    path = train(config(tmp_path, "train.num_batches=1", "preprocess.modalities=[proprio,vision]",
                        "logger.backend=none"))
    ckpt = read_checkpoint(path)
    assert ckpt["build"]["modalities"] == ["proprio", "vision"] and "tactile" not in ckpt["layout"]
    assert "tactile" not in load_policy(path).actor.module[0].encoder.modalities
    assert not (tmp_path / "logs").exists()


def test_recipe_trains_any_learned_method(tmp_path):
    path = train(config(tmp_path, "method=lstm_gmm", "models.lstm_gmm.hidden_size=8", "train.num_batches=1",
                        "logger.backend=none"))
    assert read_checkpoint(path)["method"] == "lstm_gmm" and read_checkpoint(path)["build"]["hidden_size"] == 8
    with pytest.raises(ValueError, match="not trained"):
        train(config(tmp_path / "h", "method=heuristic", "train.num_batches=1", "logger.backend=none"))


def test_recipe_on_a_collected_dataset_ends_with_the_policy_it_trained(tmp_path):
    from torchrl_test.data import collect_dataset
    from torchrl_test.evaluation import make_eval_env

    collect_dataset(tmp_path / "dataset", num_episodes=1, seed=0, progress=False)
    run = tmp_path / "run"
    dataset = [f"dataset.path={tmp_path / 'dataset'}", "dataset.num_segments=null", "dataset.num_episodes=1",
               "dataset.heuristic=null"]  # the collection above: the default demonstrator
    path = train(config(run, *dataset, "train.num_batches=2", "eval.interval=2", "eval.episodes=1", synthetic=False))
    assert trainer_state(run)["collector"]["batches_done"] == 2
    rows = (run / "logs" / "test" / "scalars" / "loss_nll.csv").read_text().splitlines()
    assert len(rows) == 2
    assert len((run / "logs" / "test" / "scalars" / "eval" / "success.csv").read_text().splitlines()) == 1

    ckpt = read_checkpoint(path)
    assert ckpt["method"] == "test" and ckpt["preprocessing"]["frame"] == "skill"
    assert ckpt["preprocessing"]["action_stats"] is not None
    assert ckpt["dataset_schema"] is not None and ckpt["train"]["num_batches"] == 2
    assert "tcp_pos" not in ckpt["build"] and ckpt["build"]["skill_heads"] is True
    # The loaded checkpoint acts as the trained model (the trainer's last weights) does behind the
    # same preprocessing.
    spec = get_method("test")
    example = load_policy(path).env_transform(_example(ckpt))
    net, actor, loss = spec.build(example, ckpt["build"], ckpt["context_length"], 0, {})
    loss.load_state_dict(trainer_state(run)["loss_module"])
    net.eval()
    trained = make_policy("test", actor, ckpt["preprocessing"], context_length=ckpt["context_length"],
                          target_return=ckpt["target_return"], modalities=list(ckpt["layout"]))
    loaded = load_policy(path)
    env = make_eval_env("square_table", transform=loaded.env_transform, seed=0)
    loaded = load_policy(path, env=env)
    td = env.reset()
    torch.testing.assert_close(loaded(td.clone())["action"], trained(td.clone())["action"])
    env.close()


def _example(ckpt):
    from tensordict import TensorDict

    from torchrl_test.envs.observations import ACTION_DIM

    fields = {("observation", m): torch.zeros(2, *s) for m, s in ckpt["layout"].items()}
    return TensorDict({**fields, "action": torch.zeros(2, ACTION_DIM), "skill": torch.zeros(2, dtype=torch.long)},
                      batch_size=[2])


def test_recipe_relabels_its_windows_in_hindsight(tmp_path):
    relabeled = train(config(tmp_path / "relabeled", "train.num_batches=2", "data.relabel=future",
                             "data.relabel_copies=2", "logger.backend=none"))
    plain = train(config(tmp_path / "plain", "train.num_batches=2", "data.relabel=null", "logger.backend=none"))
    assert read_checkpoint(relabeled)["train"]["relabel"] == "future" and read_checkpoint(plain)["train"]["relabel"] is None
    a, b = read_checkpoint(relabeled)["state_dict"], read_checkpoint(plain)["state_dict"]
    assert any(not torch.equal(a[k], b[k]) for k in a)  # other returns, other windows, other gradients


def test_recipe_refuses_a_missing_dataset_and_names_the_command(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no dataset at .*nowhere: collect it with `python -m recipes.collect"):
        train(config(tmp_path, f"dataset.path={tmp_path / 'nowhere'}", synthetic=False))


def _rows(run_dir, name="loss_stm"):
    return (run_dir / "logs" / "test" / "scalars" / f"{name}.csv").read_text().splitlines()


def test_recipe_is_safe_to_rerun(tmp_path, capsys):
    from recipes.train import RunFolderError

    path = train(config(tmp_path, "train.num_batches=2"))
    before = path.read_bytes(), (tmp_path / "checkpoint.pt").read_bytes(), _rows(tmp_path)
    assert train(config(tmp_path, "train.num_batches=2")) == path  # finished, same configuration: nothing to do
    assert "already holds the finished run" in capsys.readouterr().out
    assert (path.read_bytes(), (tmp_path / "checkpoint.pt").read_bytes(), _rows(tmp_path)) == before
    with pytest.raises(RunFolderError, match=rf"{re.escape(str(tmp_path))}.*another configuration.*'optim.lr', 'seed'"):
        train(config(tmp_path, "train.num_batches=2", "seed=1", "optim.lr=0.002"))
    assert path.read_bytes() == before[0]  # refused before any write
    train(config(tmp_path, "train.num_batches=2", "seed=1", "overwrite=true"))
    assert read_checkpoint(path)["seed"] == 1 and len(_rows(tmp_path)) == 2  # replaced, logs included
    # a folder with no checkpoint yet (a job killed before its first one): it starts
    fresh = tmp_path / "fresh"
    train(config(fresh, "train.num_batches=2"))
    assert trainer_state(fresh)["collector"]["batches_done"] == 2 and len(_rows(fresh)) == 2
    # a killed run (checkpoint, no policy) resumes
    (fresh / "policy.pt").unlink()
    train(config(fresh, "train.num_batches=3"))
    assert trainer_state(fresh)["collector"]["batches_done"] == 3 and len(_rows(fresh)) == 3


def test_resumed_run_logs_one_row_per_step(tmp_path, monkeypatch):
    """Killed after batch 3 of 4 (checkpoint at batch 2), resumed: the log and weights equal an
    uninterrupted run's, one row per step."""
    from torchrl_test.trainers.offline import CheckpointHook

    overrides = ("train.num_batches=4", "checkpoint_interval=2")
    whole = tmp_path / "whole"
    train(config(whole, *overrides))

    killed = tmp_path / "killed"
    call = CheckpointHook.__call__

    def kill_at_batch_3(self, batch=None):
        call(self, batch)
        if self.batches == 3:
            raise KeyboardInterrupt("killed")

    with monkeypatch.context() as m:
        m.setattr(CheckpointHook, "__call__", kill_at_batch_3)
        with pytest.raises(KeyboardInterrupt):
            train(config(killed, *overrides))
    assert trainer_state(killed)["collector"]["batches_done"] == 2 and not (killed / "policy.pt").exists()
    with open(killed / "logs" / "test" / "scalars" / "loss_stm.csv", "a") as f:  # and a row past the kill
        f.write("9999,0.5\n")
    assert len(_rows(killed)) == 4  # steps 1, 2, 3 and the stray one
    train(config(killed, *overrides))
    for name in ("loss_stm", "lr"):
        rows = _rows(killed, name)
        steps = [r.split(",")[0] for r in rows]
        assert len(steps) == 4 and len(set(steps)) == 4, rows
        assert rows == _rows(whole, name)
    a, b = read_checkpoint(killed / "policy.pt")["state_dict"], read_checkpoint(whole / "policy.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
