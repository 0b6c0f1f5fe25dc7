"""recipes/train_test.py end to end on synthetic data: train, then resume to a longer run."""

import pathlib

import torch
from hydra import compose, initialize_config_dir

from recipes.train_test import train

CONFIG_DIR = str(pathlib.Path(__file__).resolve().parents[2] / "recipes" / "config")


def config(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose(
            "train_test",
            overrides=[
                f"run_dir={tmp_path}",
                "device=cpu",
                "synthetic.num_episodes=3",
                "data.context_length=4",
                "data.batch_size=8",
                "model.embed_dim=16",
                "model.num_layers=1",
                "model.num_heads=2",
                "model.ensemble_size=2",
                "optim.warmup_steps=2",
                "train.progress_bar=false",
                "logger.log_interval=1",
                *overrides,
            ],
        )


def test_recipe_trains_and_resumes(tmp_path):
    trainer = train(config(tmp_path, "train.num_batches=3", "loss.mode=alternating"))
    assert trainer.collector.batches_done == 3
    assert (tmp_path / "checkpoint.pt").is_file()
    rows = (tmp_path / "logs" / "train_test" / "scalars" / "loss_stm.csv").read_text().splitlines()
    assert len(rows) == 3
    resumed = train(config(tmp_path, "train.num_batches=5", "loss.mode=alternating", "resume=true"))
    assert resumed.collector.batches_done == 5
    payload = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert payload["trainer"]["collector"]["batches_done"] == 5


def test_recipe_ablation_without_tactile(tmp_path):
    trainer = train(config(tmp_path, "train.num_batches=1", "model.modalities=[proprio,vision]", "logger.backend=none"))
    assert "tactile" not in trainer.loss_module.actor_network.module[0].encoder.modalities


def test_recipe_on_a_collected_dataset_ends_with_the_policy_it_trained(tmp_path):
    from torchrl_test.data import collect_dataset
    from torchrl_test.evaluation import load_policy, make_eval_env
    from torchrl_test.evaluation.methods import deployed_policy, policy_kwargs_of, read_checkpoint

    collect_dataset(tmp_path / "dataset", num_episodes=1, seed=0, progress=False)
    run = tmp_path / "run"
    trainer = train(config(run, f"dataset={tmp_path / 'dataset'}", "train.num_batches=2", "eval.interval=2",
                           "eval.episodes=1"))
    assert trainer.collector.batches_done == 2
    rows = (run / "logs" / "train_test" / "scalars" / "loss_nll.csv").read_text().splitlines()
    assert len(rows) == 2
    assert len((run / "logs" / "train_test" / "scalars" / "eval" / "success.csv").read_text().splitlines()) == 1

    ckpt = read_checkpoint(run / "policy.pt")
    assert ckpt["method"] == "test" and ckpt["frame"] == "skill" and ckpt["action_stats"] is not None
    assert ckpt["dataset_schema"] is not None and ckpt["train"]["num_batches"] == 2
    assert "tcp_pos" not in ckpt["build"] and ckpt["build"]["skill_heads"] is True
    # The loaded checkpoint acts as the trained model does behind the same preprocessing.
    model = trainer.loss_module.actor_network.module[0].eval()
    trained = deployed_policy(model.make_actor(), {k: ckpt[k] for k in ("observation_stats", "action_stats", "frame")},
                              context_length=ckpt["context_length"], target_return=ckpt["target_return"],
                              modalities=list(ckpt["layout"]), **policy_kwargs_of("test"))
    env = make_eval_env("square_table", seed=0)
    loaded = load_policy(run / "policy.pt", env=env)
    td = env.reset()
    torch.testing.assert_close(loaded(td.clone())["action"], trained(td.clone())["action"])
    env.close()


def test_recipe_relabels_its_windows_in_hindsight(tmp_path):
    trainer = train(config(tmp_path, "train.num_batches=2", "data.relabel=future", "data.traj_key=segment",
                           "data.relabel_ratio=1.0", "logger.backend=none"))
    assert trainer.collector.batches_done == 2
    batch = trainer.collector.buffer.sample()
    assert bool(batch["relabeled"].any())


def test_recipe_refuses_relabeling_windows_that_span_segments(tmp_path):
    import pytest

    with pytest.raises(ValueError, match="needs data.traj_key=segment"):
        train(config(tmp_path, "train.num_batches=1", "data.relabel=future"))
