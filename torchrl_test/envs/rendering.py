"""Looking at the cell: frames, episode videos and the interactive viewer.

Examples:
    >>> from torchrl_test.envs import FurnitureEnv
    >>> from torchrl_test.envs.rendering import render_frame
    >>> env = FurnitureEnv("square_table", seed=0)
    >>> render_frame(env, width=64, height=48).shape
    (48, 64, 3)
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from torchrl_test.envs.task import OneLegAssembly

__all__ = ["render_frame", "record_episode", "launch_viewer"]


def _task(env):
    task = getattr(env, "task", None)
    if task is None:
        raise TypeError(f"expected a FurnitureEnv (or an object with a .task), got {type(env).__name__}")
    return task


def render_frame(env, width: int = 320, height: int = 240, camera: str | None = None) -> np.ndarray:
    """An RGB ``[height, width, 3]`` uint8 frame of the cell (resets the env if it never was)."""
    task = _task(env)
    if task.cell.data.time == 0.0:
        env.reset()
    return task.cell.render(width=width, height=height, camera=camera)


def record_episode(env, policy, path: str | os.PathLike, *, max_steps: int | None = None, width: int = 320,
                   height: int = 240, fps: int = 10):
    """Roll ``policy`` out in ``env`` and write a video of one frame per policy step.

    Writes MP4 when an ffmpeg encoder is available to imageio (``pip install imageio-ffmpeg``)
    and a GIF otherwise (the suffix of ``path`` is changed accordingly). Returns the path written
    and the rollout TensorDict.
    """
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    task = _task(env)
    frames = []
    td = env.reset()
    frames.append(task.cell.render(width=width, height=height))
    steps = max_steps or task.config.max_steps
    rollout = []
    from torchrl.envs.utils import step_mdp

    with torch.no_grad():
        for _ in range(steps):
            td = env.step(policy(td))
            rollout.append(td.clone())
            frames.append(task.cell.render(width=width, height=height))
            if bool(td["next", "done"].any()):
                break
            td = step_mdp(td)
    try:
        import imageio_ffmpeg  # noqa: F401

        path = path.with_suffix(".mp4")
        iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264")
    except ImportError:
        path = path.with_suffix(".gif")
        iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    return path, torch.stack(rollout)


def launch_viewer(furniture: str = "square_table", embodiment: str = "floating") -> None:
    """Open MuJoCo's interactive viewer on the cell (needs a display)."""
    if not os.environ.get("DISPLAY") and os.name != "nt":
        raise RuntimeError("the MuJoCo viewer needs a display (DISPLAY is not set); use record_episode instead")
    import mujoco.viewer

    task = OneLegAssembly(furniture, embodiment)
    task.reset(np.random.default_rng(0))
    mujoco.viewer.launch(task.cell.model, task.cell.data)
