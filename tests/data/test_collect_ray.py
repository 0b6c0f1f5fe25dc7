"""Ray-backed collection: the local backend's dataset from TorchRL RayCollector actors; resume; no ray."""

import functools
import pathlib

import pytest
import torch
from hydra import compose, initialize_config_dir

from recipes.collect import collect
from torchrl_test.data import collect_dataset, load_dataset, read_manifest
from torchrl_test.data import distributed as ray_collect
from torchrl_test.data.collect import EpisodeRunner
from torchrl_test.data.distributed import (
    EpisodeCollector,
    pad_episode,
    ray_available,
    unpad_episodes,
)

CONFIG_DIR = str(pathlib.Path(__file__).resolve().parents[2] / "recipes" / "config")


def recipe_config(path, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("collect", overrides=[f"dataset.path={path}", "dataset.num_segments=null",
                                             "dataset.num_episodes=2", "dataset.seed=0", "progress=false",
                                             "summary=false", *overrides])


needs_ray = pytest.mark.skipif(not ray_available(), reason="ray is not installed: pip install 'torchrl_test[ray]'")


def test_without_ray_the_ray_backend_says_how_to_install_it(monkeypatch, tmp_path, small_config):
    monkeypatch.setattr(ray_collect, "ray_available", lambda: False)
    with pytest.raises(ImportError, match=r"pip install 'torchrl_test\[ray\]'"):
        collect_dataset(tmp_path / "d", **small_config, backend="ray")
    assert not (tmp_path / "d").exists()  # refused before anything is written
    with pytest.raises(ImportError, match=r"torchrl_test\[ray\]"):  # the recipe's backend option
        collect(recipe_config(tmp_path / "d", "backend=ray"))
    with pytest.raises(ValueError, match="backend"):
        collect_dataset(tmp_path / "d", **small_config, backend="slurm")


def test_episode_collector_shards_the_indices_and_pads_whole_episodes():
    make = functools.partial(EpisodeRunner, "square_table", seed=0)
    collector = EpisodeCollector(make, start_episode=4, num_workers=3, worker_idx=2, num_threads=0)
    assert [list(collector.episodes(j)) for j in range(2)] == [[6], [9]]
    batch = collector.next()
    (rows,) = unpad_episodes(batch)
    reference = EpisodeRunner("square_table", seed=0)(6)
    assert torch.equal(rows["action"], reference["action"]) and rows["episode"].unique().tolist() == [6]
    assert batch.shape == (1, collector.max_steps) and int(batch["collector", "mask"].sum()) == reference.shape[0]
    with pytest.raises(ValueError, match="frames_per_batch"):
        EpisodeCollector(make, frames_per_batch=7, num_threads=0)
    with pytest.raises(ValueError, match="fit"):
        pad_episode(reference, 3)
    collector.shutdown()


@pytest.mark.slow
@needs_ray
def test_local_ray_cluster_collects_the_local_dataset_and_resumes(small_config, tmp_path, monkeypatch):
    # The recipe, two Ray actors on a local cluster started for the run: the local backend's rows.
    local = collect(recipe_config(tmp_path / "local"))
    rb = collect(recipe_config(tmp_path / "ray", "backend=ray", "num_workers=2"))
    manifest, reference = read_manifest(tmp_path / "ray"), read_manifest(tmp_path / "local")
    assert manifest["checksums"]["sha256"] == reference["checksums"]["sha256"]
    assert manifest["sessions"][-1]["backend"] == "ray" and reference["sessions"][-1]["backend"] == "local"
    assert len(rb) == len(local) == len(load_dataset(tmp_path / "local"))

    # Interrupted after the first committed episode, then resumed on Ray: the uninterrupted dataset.
    config = {**small_config, "num_episodes": 3}
    collect_dataset(tmp_path / "local3", **config)
    original = ray_collect.RayEpisodeStream.__next__

    def interrupt(self):
        if self.next_episode == 1:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(ray_collect.RayEpisodeStream, "__next__", interrupt)
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(tmp_path / "resumed", **config, num_workers=2, backend="ray", flush_every=1)
    assert read_manifest(tmp_path / "resumed")["counts"]["episodes"] == 1
    monkeypatch.setattr(ray_collect.RayEpisodeStream, "__next__", original)
    collect_dataset(tmp_path / "resumed", **config, num_workers=2, backend="ray")
    resumed = read_manifest(tmp_path / "resumed")
    assert resumed["checksums"]["sha256"] == read_manifest(tmp_path / "local3")["checksums"]["sha256"]
    assert [s["start_episode"] for s in resumed["sessions"]] == [0, 1]
