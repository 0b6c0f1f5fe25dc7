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


def test_recipe_on_a_collected_dataset(tmp_path):
    from torchrl_test.data import collect_dataset

    collect_dataset(tmp_path / "dataset", num_episodes=1, seed=0, progress=False)
    trainer = train(config(tmp_path / "run", f"dataset={tmp_path / 'dataset'}", "train.num_batches=2"))
    assert trainer.collector.batches_done == 2
    rows = (tmp_path / "run" / "logs" / "train_test" / "scalars" / "loss_nll.csv").read_text().splitlines()
    assert len(rows) == 2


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
