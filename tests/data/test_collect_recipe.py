"""recipes/collect.py and the dataset summary command, end to end on a tiny dataset."""

import pathlib
import subprocess
import sys

from hydra import compose, initialize_config_dir

from recipes.collect import collect
from torchrl_test.data import read_manifest
from torchrl_test.data.summary import main as summary_main

REPO = pathlib.Path(__file__).resolve().parents[2]
CONFIG_DIR = str(REPO / "recipes" / "config")


def config(*overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("collect", overrides=list(overrides))


def test_the_default_dataset_is_the_one_training_and_the_reproduction_read():
    cfg = config()
    d = cfg.dataset
    assert d.furniture == "square_table" and d.num_segments == 16000 and d.num_episodes is None
    assert d.path == "datasets/square_table"
    # collect -> train -> evaluate with their defaults: the reproduction's dataset throughout
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        for name in ("train", "reproduce", "evaluate"):
            assert compose(name).dataset == d, name


def test_recipe_collects_then_summary_prints_and_plots(tmp_path, capsys):
    path = tmp_path / "tiny"
    rb = collect(config(f"dataset.path={path}", "dataset.num_segments=null", "dataset.num_episodes=2",
                        "progress=false", "+dataset.heuristic.max_step=0.02"))
    manifest = read_manifest(path)
    assert manifest["counts"]["episodes"] == 2 and len(rb) == manifest["counts"]["steps"]
    assert manifest["config"]["heuristic"]["max_step"] == 0.02
    assert manifest["config"]["heuristic"]["reach_miss_prob"] == 0.3  # the dataset config's own settings
    assert "episodes 2" in capsys.readouterr().out
    summary = summary_main([str(path), "--out", str(tmp_path / "plots")])
    out = capsys.readouterr().out
    assert "segments" in out and "bytes per step" in out and "pick" in out
    assert summary["episodes"] == 2 and summary["bytes_per_step"] > 0
    for name in ("segment_lengths.png", "tactile.png", "leg_trajectory.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 1000


def test_summary_command_line_names_a_bad_path(tmp_path):
    result = subprocess.run([sys.executable, "-m", "torchrl_test.data.summary", str(tmp_path / "none")],
                            cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2 and "error: no dataset at" in result.stderr and "Traceback" not in result.stderr
