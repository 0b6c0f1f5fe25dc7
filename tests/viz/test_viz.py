"""The episode viewer (``python -m torchrl_test.viz``): recordings of a dataset's episode and of a
policy's rollout, read back from the ``.rrd`` file, and the arguments it refuses before writing."""

import os
import subprocess
import sys

import numpy as np
import pytest
import rerun as rr
import torch

from torchrl_test.data import collect_dataset, load_dataset
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.observations import PROPRIO
from torchrl_test.envs.rendering import render_frame
from torchrl_test.evaluation import RAW_OBSERVATION_KEY, evaluate_policy, initial_state_list
from torchrl_test.methods import load_policy, train_method
from torchrl_test.viz import (
    ACTION_NAMES,
    ENTITY_PATHS,
    policy_episode,
    read_recording,
    write_recording,
)
from torchrl_test.viz.cli import main

#: Entities of the state at each step (T + 1 of them: the last action's result too).
STATE_ENTITIES = {p for p in ENTITY_PATHS if p.startswith(("tactile/", "world/"))} - {"world/tool_path"}
#: Entities of each action (T of them).
STEP_ENTITIES = {f"action/{n}" for n in ACTION_NAMES} | {"reward"}


def _can_render() -> bool:
    try:
        render_frame(FurnitureEnv("square_table", seed=0), width=16, height=16)
        return True
    except Exception:  # no offscreen OpenGL backend on this machine
        return False


def entities_of(path):
    """Every entity path of the recording ``path`` (static ones included), without the leading ``/``."""
    return {p.lstrip("/") for p in rr.chunk.RrdReader(path).store().schema().entity_paths()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "one_episode"
    collect_dataset(path, furniture="square_table", num_episodes=1, seed=0, progress=False)
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    config = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 1},
              "models": {"lstm_gmm": {"hidden_size": 16}}}
    return train_method("lstm_gmm", synthetic_trajectories(4, seed=0), tmp_path_factory.mktemp("viz") / "lstm.pt",
                        config)


def test_a_datasets_episode_is_recorded_step_by_step(dataset, tmp_path):
    out = main([str(dataset), "--episode", "0", "--out", str(tmp_path / "ep.rrd"), "--no-progress"])
    td = load_dataset(dataset)[:]
    n = td.shape[0]
    rows, entities = read_recording(out), entities_of(out)
    assert entities == set(ENTITY_PATHS) - {"camera"}  # a dataset stores no frames
    for entity in STATE_ENTITIES:
        assert rows[entity]["step"] == list(range(n + 1)), entity
    for entity in STEP_ENTITIES | {"return_to_go"}:
        assert rows[entity]["step"] == list(range(n)), entity
    assert "sim_time" not in rows["reward"]  # a dataset does not record the simulated clock
    # The values are the dataset's, entry by entry.
    np.testing.assert_allclose([v[0] for v in rows["action/grip"]["Scalars:scalars"]], td["action"][:, 6].numpy(),
                               rtol=1e-6)
    np.testing.assert_allclose([v[0] for v in rows["return_to_go"]["Scalars:scalars"]],
                               td["return_to_go"][:, 0].numpy(), rtol=1e-6)
    tool = np.array(rows["world/tool"]["Transform3D:translation"])[:, 0]
    np.testing.assert_allclose(tool[:n], PROPRIO.get(td["observation", "proprio"], "tcp_pos").numpy(), rtol=1e-6)
    pressed = int(td["observation", "tactile"][:, 0, 0].sum((1, 2)).argmax())  # the left pad's firmest contact
    (image,) = rows["tactile/left/depth"]["Tensor:data"][pressed]
    assert image["shape"] == [9, 7] and image["names"] == ["row", "col"]
    np.testing.assert_array_equal(np.array(image["buffer"], dtype=np.float32).reshape(9, 7),
                                  td["observation", "tactile"][pressed, 0, 0].numpy())
    assert td["observation", "tactile"][pressed, 0, 0].max() > 0
    skills = [s[0] for s in rows["skill"]["StateChange:state"]]
    assert skills[:3] == ["pick", "reach", "insert"] and len(skills) == int(td["segment"].unique().numel())


def test_a_policys_rollout_is_the_evaluations_episode(checkpoint, tmp_path, capsys):
    out = main([str(checkpoint), "--episode", "1", "--max-steps", "4", "--out", str(tmp_path / "roll.rrd")])
    assert "rollout square_table" in capsys.readouterr().err and out.is_file()  # the steps' progress bar
    rows, entities = read_recording(out), entities_of(out)
    assert entities == set(ENTITY_PATHS) - {"camera"}
    for entity in STATE_ENTITIES:
        assert rows[entity]["step"] == list(range(5)), entity
    for entity in STEP_ENTITIES | {"return_to_go"}:
        assert rows[entity]["step"] == list(range(4)), entity
    sim = rows["world/tool"]["sim_time"]
    assert len(sim) == 5 and sim == sorted(sim) and sim[-1] > sim[0]
    # The recorded episode is episode 1 of the evaluation on the same seeded states.
    states = initial_state_list("square_table", 2, 1234)
    key = ("next", RAW_OBSERVATION_KEY, "proprio")
    evaluated = evaluate_policy(load_policy(checkpoint), "square_table", states, max_steps=4, progress=False,
                                keep_keys=[key])[1]["rollout"]
    tool = np.array(rows["world/tool"]["Transform3D:translation"])[1:, 0]
    np.testing.assert_allclose(tool, PROPRIO.get(evaluated[key], "tcp_pos").numpy(), rtol=1e-6)


def test_the_shipped_policy_is_a_source(tmp_path):
    out = main(["pretrained:test", "--furniture", "stool", "--max-steps", "2", "--no-progress"] +
               ["--out", str(tmp_path / "shipped.rrd")])
    rows = read_recording(out)
    assert rows["reward"]["step"] == [0, 1] and rows["world/tool"]["step"] == [0, 1, 2]
    assert "return_to_go" in rows  # TEST conditions on a return


@pytest.mark.skipif(not _can_render(), reason="no offscreen OpenGL backend (EGL or OSMesa)")
def test_a_rendered_rollout_has_a_camera_frame_per_step(tmp_path):
    states = initial_state_list("stool", 1, 0)
    recorded = policy_episode(HeuristicPolicy("stool"), "stool", states, max_steps=3, render=True, width=32,
                              height=24, progress=False)
    assert len(recorded.frames) == 4 and recorded.frames[0].shape == (24, 32, 3)
    out = main(["heuristic", "--furniture", "stool", "--max-steps", "3", "--render", "--width", "32", "--height", "24",
                "--out", str(tmp_path / "h.rrd"), "--no-progress"])
    rows, entities = read_recording(out), entities_of(out)
    assert entities == set(ENTITY_PATHS) - {"return_to_go"}  # the demonstrator conditions on no return
    assert rows["camera"]["step"] == [0, 1, 2, 3] and len(rows["camera"]["sim_time"]) == 4


def _refused(argv, capsys, argument):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"argument {argument}" in err, err
    return err


def test_bad_arguments_are_refused_before_anything_is_written(dataset, checkpoint, tmp_path, capsys):
    out = tmp_path / "never.rrd"
    cases = [
        ([str(tmp_path / "missing")], "source"),
        ([str(tmp_path)], "source"),  # a directory without a manifest
        ([str(dataset / "manifest.json")], "source"),  # neither a dataset nor a checkpoint
        ([str(dataset), "--episode", "7"], "--episode"),
        ([str(dataset), "--episode", "-1"], "--episode"),
        ([str(dataset), "--furniture", "stool"], "--furniture"),  # a dataset is replayed as recorded
        ([str(dataset), "--render"], "--render"),
        ([str(checkpoint), "--furniture", "bookshelf"], "--furniture"),
        ([str(checkpoint), "--max-steps", "0"], "--max-steps"),
        ([str(checkpoint), "--verify"], "--verify"),
        (["heuristic", "--width", "0"], "--width"),
        (["pretrained:no_such_policy"], "source"),
    ]
    for argv, argument in cases:
        _refused([*argv, "--out", str(out), "--no-progress"], capsys, argument)
    assert "holds episodes 0-0" in _refused([str(dataset), "--episode", "3", "--out", str(out)], capsys, "--episode")
    _refused([str(dataset), "--out", str(tmp_path / "episode.mp4")], capsys, "--out")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == []


def test_an_existing_recording_is_kept_unless_overwrite(dataset, tmp_path, capsys):
    out = tmp_path / "ep.rrd"
    out.write_bytes(b"not mine to replace")
    err = _refused([str(dataset), "--out", str(out), "--no-progress"], capsys, "--out")
    assert "--overwrite" in err and out.read_bytes() == b"not mine to replace"
    main([str(dataset), "--out", str(out), "--overwrite", "--no-progress"])
    assert "/reward" in rr.chunk.RrdReader(out).store().schema().entity_paths()
    assert [p.name for p in tmp_path.iterdir()] == ["ep.rrd"]  # no temporary left behind


def test_without_rerun_the_import_names_the_extra():
    code = "import sys; sys.modules['rerun'] = None\nimport torchrl_test.viz"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert result.returncode != 0 and "pip install torchrl_test[rerun]" in result.stderr


def test_log_episode_refuses_clocks_and_frames_of_another_length(tmp_path):
    episode = synthetic_trajectories(1, seed=0)
    with pytest.raises(ValueError, match="sim_time"):
        write_recording(tmp_path / "x.rrd", episode, sim_time=[0.0, 1.0])
    assert not (tmp_path / "x.rrd").exists() and list(tmp_path.iterdir()) == []
    assert torch.equal(episode["timestep"], synthetic_trajectories(1, seed=0)["timestep"])  # nothing modified


@pytest.mark.parametrize("profile, archetype", [("square", "Boxes3D"), ("round", "Cylinders3D")])
def test_the_leg_is_drawn_with_its_profile(tmp_path, profile, archetype):
    from torchrl_test.envs.furniture import get_furniture

    spec = get_furniture("square_table").replace(name=f"viz_{profile}", leg_profile=profile)
    env = FurnitureEnv(spec, seed=0)
    episode = env.rollout(3, HeuristicPolicy(spec, seed=0))
    write_recording(tmp_path / "leg.rrd", episode, furniture=spec)
    columns = [str(c) for c in rr.chunk.RrdReader(tmp_path / "leg.rrd").store().schema().component_columns()]
    assert any(f"/world/leg:{archetype}:centers" in c for c in columns)
    other = "Boxes3D" if archetype == "Cylinders3D" else "Cylinders3D"
    assert not any(f"/world/leg:{other}:" in c for c in columns)
