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


def test_default_config_is_2000_square_table_segments():
    cfg = config()
    assert cfg.furniture == "square_table" and cfg.num_segments == 2000 and cfg.num_episodes is None


def test_recipe_collects_then_summary_prints_and_plots(tmp_path, capsys):
    path = tmp_path / "tiny"
    rb = collect(config(f"path={path}", "num_segments=null", "num_episodes=2", "progress=false",
                        "+heuristic.max_step=0.02"))
    manifest = read_manifest(path)
    assert manifest["counts"]["episodes"] == 2 and len(rb) == manifest["counts"]["steps"]
    assert manifest["config"]["heuristic"]["max_step"] == 0.02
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
