"""Dataset interchange: round trips through Minari and LeRobot's v3.0 layout, a Minari dataset
made by Minari's own DataCollector, and bad inputs refused before anything is written."""

import json
import pathlib
import subprocess
import sys

import gymnasium as gym
import minari
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torchrl.data import SliceSampler

from recipes.export import export
from recipes.utils import load_config
from torchrl_test.data import DatasetError, load_dataset, read_manifest
from torchrl_test.data.interchange import (
    export_lerobot,
    export_minari,
    import_minari,
    load_lerobot,
    minari_key_map,
    minari_replay_buffer,
    minari_to_tensordict,
    open_minari,
)
from torchrl_test.skills import SKILL_NAMES

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]

@pytest.fixture(scope="module")
def steps(small_dataset):
    return load_dataset(small_dataset)[:]


def _entries(td):
    return {k for k in td.keys(True, True) if k != "index"}


@pytest.mark.parametrize("data_format", ["hdf5", "arrow", "parquet"])
def test_minari_round_trip_gives_back_every_entry(small_dataset, steps, tmp_path, monkeypatch, data_format):
    path = tmp_path / "square_table-v0"
    dataset = export_minari(small_dataset, path, data_format=data_format)
    assert (dataset.total_episodes, dataset.total_steps) == (2, steps.shape[0])
    assert set(dataset.observation_space.spaces) == {"proprio", "vision", "tactile"}
    # Minari's own loader finds it under an explicit root
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert minari.load_dataset("square_table-v0").total_steps == steps.shape[0]

    back = minari_to_tensordict(path)
    assert _entries(back) == _entries(steps)
    for key in _entries(steps):
        assert back[key].dtype == steps[key].dtype and torch.equal(back[key], steps[key]), key
    # ... and into a dataset directory: the same rows, so the same checksums
    rb = import_minari(path, tmp_path / "imported")
    assert read_manifest(tmp_path / "imported")["checksums"] == read_manifest(small_dataset)["checksums"]
    assert torch.equal(rb[:]["index"], steps["index"])


def test_minari_episodes_hold_skills_and_segments_in_infos(small_dataset, steps, tmp_path):
    dataset = export_minari(small_dataset, tmp_path / "square_table-v0")
    episode = dataset[0]
    n = len(episode)
    first = steps[:n]
    assert bool((first["episode"] == first["episode"][0]).all()) and steps["episode"][n] != first["episode"][0]
    infos = episode.infos
    # like Gymnasium's infos: row t is step t's, row t + 1 what step t returned
    assert np.array_equal(infos["skill"][:n, 0], first["skill"].numpy())
    assert np.array_equal(infos["segment"][:n, 0], first["segment"].numpy())
    assert np.array_equal(infos["skill_done"][1:], first["next", "skill_done"].numpy())
    assert not infos["skill_done"][0].any()
    assert np.array_equal(episode.observations["tactile"][:n], first["observation", "tactile"].numpy())
    assert np.array_equal(episode.observations["tactile"][-1], first["next", "observation", "tactile"][-1].numpy())
    assert np.array_equal(episode.rewards, first["next", "reward"].reshape(-1).numpy())
    key_map = minari_key_map(dataset)
    assert key_map["observations/proprio"] == ("observation", "proprio")
    assert key_map["rewards"] == ("next", "reward") and key_map["infos/skill"] == ("skill",)
    assert key_map["infos/skill_done"] == ("next", "skill_done")
    assert key_map["infos/state.leg_pose"] == ("state", "leg_pose")


def test_minari_key_map_renames_and_drops_streams(small_dataset, tmp_path):
    path = tmp_path / "square_table-v0"
    export_minari(load_dataset(small_dataset), path)  # a replay buffer as the source
    td = minari_to_tensordict(path, key_map={"infos/skill": ("labels", "skill"), "infos/goal": None})
    assert ("labels", "skill") in td.keys(True, True) and "skill" not in td.keys() and "goal" not in td.keys()
    with pytest.raises(DatasetError, match="infos/skil"):
        minari_to_tensordict(path, key_map={"infos/skil": "x"})


def test_lerobot_export_has_the_v3_layout_and_reads_back(small_dataset, steps, tmp_path):
    path = export_lerobot(small_dataset, tmp_path / "square_table")
    files = {str(p.relative_to(path)) for p in path.rglob("*") if p.is_file()}
    assert files == {"meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/torchrl_test.json",
                     "meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet"}
    info = json.loads((path / "meta/info.json").read_text())
    n = steps.shape[0]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, n, len(SKILL_NAMES))
    assert info["splits"] == {"train": "0:2"} and info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"]["observation.tactile"]["shape"] == [2, 4, 9, 7]
    assert info["features"]["next.reward"] == {"dtype": "float32", "shape": [1], "names": None}
    assert info["features"]["observation.vision"]["names"][-1] == "tip_offset.2"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(info["features"])
    tasks = pq.read_table(path / "meta/tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == list(SKILL_NAMES)
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    episodes = pq.read_table(path / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["dataset_to_index"][-1] == n and episodes["length"] == [
        b - a for a, b in zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True)]
    assert {"data/chunk_index", "meta/episodes/file_index", "stats/action/q50", "tasks"} <= set(episodes)
    frames = pq.read_table(path / "data/chunk-000/file-000.parquet")
    assert frames.column("task_index").to_pylist() == steps["skill"].tolist()  # the task is the skill
    assert frames.column("index").to_pylist() == list(range(n))
    stats = json.loads((path / "meta/stats.json").read_text())
    assert stats["skill"]["count"] == [n] and len(stats["action"]["mean"]) == 7

    back = load_lerobot(path)
    record = json.loads((path / "meta/torchrl_test.json").read_text())
    not_carried = {tuple(name.split(".")) for name in record["not_carried"]} | {("index",)}
    for key in steps.keys(True, True):
        key = key if isinstance(key, tuple) else (key,)
        if key in not_carried:
            assert key not in back.keys(True, True), key
        else:
            assert back[key].dtype == steps[key].dtype and torch.equal(back[key], steps[key]), key
    assert ("next", "observation", "tactile") in not_carried and ("next", "reward") not in not_carried
    # files of whole episodes, a new one past the size limit (and a new chunk past chunks_size files)
    split = export_lerobot(small_dataset, tmp_path / "split", data_files_size_in_mb=0.01, chunks_size=1)
    assert sorted(str(p.relative_to(split)) for p in split.glob("data/*/*.parquet")) == [
        "data/chunk-000/file-000.parquet", "data/chunk-001/file-000.parquet"]
    rows = pq.read_table(split / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert rows["data/chunk_index"] == [0, 1] and rows["data/file_index"] == [0, 0]
    assert torch.equal(load_lerobot(split)["observation", "tactile"], steps["observation", "tactile"])


def test_next_entries_that_are_not_the_following_step(small_dataset, steps, tmp_path):
    odd = steps.exclude("index").clone()
    odd["next", "observation", "proprio"] += 1.0
    with pytest.raises(DatasetError, match="proprio"):
        export_minari(odd, tmp_path / "odd-v0")
    assert not (tmp_path / "odd-v0").exists()
    back = load_lerobot(export_lerobot(odd, tmp_path / "odd"))  # LeRobot keeps it as a feature of its own
    assert torch.equal(back["next", "observation", "proprio"], odd["next", "observation", "proprio"])


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "FrozenLake-v1"])
def test_a_minari_dataset_from_its_data_collector_is_sampled_by_slices(tmp_path, monkeypatch, env_id):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = minari.DataCollector(gym.make(env_id, max_episode_steps=12), record_infos=env_id == "FrozenLake-v1")
    env.action_space.seed(0)
    for seed in range(3):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    dataset = env.create_dataset(dataset_id=f"gym/{env_id.split('-')[0].lower()}-v0", algorithm_name="random",
                                 author="torchrl_test", author_email="none", code_permalink="none",
                                 description="a test dataset", eval_env=env_id)
    key_map = minari_key_map(dataset)
    assert key_map["observations"] == ("observation",) and key_map["rewards"] == ("next", "reward")
    assert ("infos/prob" in key_map) == (env_id == "FrozenLake-v1")
    rb = minari_replay_buffer(tmp_path / "gym" / dataset.id.split("/")[1], batch_size=8,
                              sampler=SliceSampler(traj_key="episode", slice_len=4))
    steps = rb[:]
    assert len(rb) == dataset.total_steps and steps["next", "reward"].shape == (dataset.total_steps, 1)
    start = 0
    for episode in dataset.iterate_episodes():
        rows = steps[start:start + len(episode)]
        assert bool((rows["episode"] == episode.id).all())
        assert np.array_equal(rows["observation"].numpy(), episode.observations[:-1])
        assert np.array_equal(rows["next", "observation"].numpy(), episode.observations[1:])
        assert np.array_equal(rows["next", "reward"].reshape(-1).numpy(), episode.rewards)
        assert torch.equal(rows["next", "done"].reshape(-1), torch.from_numpy(episode.terminations | episode.truncations))
        start += len(episode)
    batch = rb.sample()
    assert bool((batch["episode"].view(2, 4) == batch["episode"].view(2, 4)[:, :1]).all())
    with pytest.raises(DatasetError, match="furniture="):
        import_minari(dataset, tmp_path / "not_ours")


# -- bad inputs ----------------------------------------------------------------------------------
def test_bad_export_arguments_are_named_before_any_write(small_dataset, tmp_path):
    with pytest.raises(DatasetError, match="dataset_id='square table'"):
        export_minari(small_dataset, tmp_path / "a", dataset_id="square table")
    with pytest.raises(DatasetError, match="data_format='zarr'"):
        export_minari(small_dataset, tmp_path / "b-v0", data_format="zarr")
    with pytest.raises(DatasetError, match="fps"):
        export_lerobot(small_dataset, tmp_path / "c", fps=0)
    with pytest.raises(FileNotFoundError, match="no dataset"):
        export_minari(tmp_path / "missing", tmp_path / "d-v0")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    other = tmp_path / "other-v0"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    for kwargs in ({}, {"overwrite": True}):
        with pytest.raises(FileExistsError, match="without data/metadata.json"):
            export_minari(small_dataset, other, **kwargs)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    export_lerobot(small_dataset, tmp_path / "lerobot")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        export_lerobot(small_dataset, tmp_path / "lerobot")
    export_lerobot(small_dataset, tmp_path / "lerobot", overwrite=True, fps=20)
    assert json.loads((tmp_path / "lerobot/meta/info.json").read_text())["fps"] == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lerobot", "other-v0"]  # no temporaries left


def test_a_missing_extra_is_named(small_dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(ImportError, match=r"torchrl_test\[minari\]"):
        export_minari(small_dataset, tmp_path / "x-v0")
    with pytest.raises(ImportError, match=r"torchrl_test\[minari\]"):
        open_minari(tmp_path)
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(ImportError, match=r"torchrl_test\[lerobot\]"):
        export_lerobot(small_dataset, tmp_path / "x")


def test_export_recipe_writes_and_names_each_bad_field(small_dataset, tmp_path):
    def cfg(*overrides):
        return load_config("export", [f"dataset.path={small_dataset}", *overrides])

    out = tmp_path / "square_table-v0"
    dataset = export(cfg("format=minari", f"out={out}"))
    assert dataset.total_episodes == 2
    assert export(cfg("format=lerobot", f"out={tmp_path / 'lr'}", "lerobot.fps=5")).name == "lr"
    bad = [
        (("format=rlds", f"out={tmp_path / 'x-v0'}"), ValueError, "format='rlds'"),
        (("format=minari",), ValueError, "out is missing"),
        (("format=minari", f"out={out}"), FileExistsError, "overwrite=true"),
        (("format=lerobot", f"out={out}"), FileExistsError, f"out={out} exists and is not a lerobot export"),
        (("format=minari", f"out={tmp_path / 'no_version'}"), ValueError, "out .its name"),
        (("format=minari", f"out={tmp_path / 'y-v0'}", "minari.data_format=csv"), ValueError, "minari.data_format"),
        (("format=lerobot", f"out={tmp_path / 'z'}", "lerobot.fps=0"), ValueError, "lerobot.fps=0"),
        (("format=minari", f"out={small_dataset / 'inside-v0'}"), ValueError, "lies in dataset.path"),
    ]
    for overrides, error, match in bad:
        with pytest.raises(error, match=match):
            export(cfg(*overrides))
    with pytest.raises(FileNotFoundError, match="dataset.path="):
        export(load_config("export", [f"dataset.path={tmp_path / 'none'}", "format=minari", f"out={tmp_path / 'w-v0'}"]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr", "square_table-v0"]
    # the command line: the error names the field, nothing is written
    run = subprocess.run([sys.executable, "-m", "recipes.export", f"dataset.path={small_dataset}", "format=rlds",
                          f"out={tmp_path / 'cli-v0'}", f"hydra.run.dir={tmp_path / 'hydra'}"],
                         cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "format='rlds'" in run.stderr and not (tmp_path / "cli-v0").exists()
