import numpy as np
import pytest

from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.rendering import launch_viewer, record_episode, render_frame


def _can_render() -> bool:
    try:
        render_frame(FurnitureEnv("square_table", seed=0), width=16, height=16)
        return True
    except Exception:  # no OpenGL backend on this machine
        return False


needs_rendering = pytest.mark.skipif(not _can_render(), reason="no offscreen OpenGL backend (EGL or OSMesa)")


@needs_rendering
@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_render_frame(furniture):
    frame = render_frame(FurnitureEnv(furniture, seed=0), width=96, height=72)
    assert frame.shape == (72, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5


@needs_rendering
def test_record_episode(tmp_path):
    import imageio.v3 as iio

    env = FurnitureEnv("square_table", seed=0)
    path, rollout = record_episode(env, HeuristicPolicy("square_table", seed=0), tmp_path / "episode.mp4",
                                   max_steps=4, width=64, height=48)
    assert path.exists() and path.suffix in {".mp4", ".gif"}
    frames = iio.imread(path)
    assert frames.shape[0] == rollout.shape[0] + 1 == 5


def test_viewer_needs_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="display"):
        launch_viewer("square_table")
