"""Draw the docs' picture of an episode recording (``docs/_static/viewer_episode.png``).

It is what ``python -m torchrl_test.viz`` logs, read back from the ``.rrd`` file with
:func:`torchrl_test.viz.read_recording` and drawn with matplotlib, not a screenshot of Rerun's
viewer (which needs a display or a browser). Run from the repository root::

    python docs/scripts/render_viewer_figure.py              # records the demonstrator's episode first
    python docs/scripts/render_viewer_figure.py FILE.rrd     # draws an existing recording
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import imageio.v3 as iio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_test.skills import SKILL_NAMES  # noqa: E402
from torchrl_test.viz import ACTION_NAMES, PAD_NAMES, SKILL_COLORS, read_recording  # noqa: E402
from torchrl_test.viz.cli import main as viz_main  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "_static" / "viewer_episode.png"


def _scalars(rows: dict, entity: str) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(rows[entity]["step"]), np.asarray([v[0] for v in rows[entity]["Scalars:scalars"]])


def _taxels(rows: dict, entity: str, t: int) -> np.ndarray:
    (tensor,) = rows[entity]["Tensor:data"][rows[entity]["step"].index(t)]
    return np.asarray(tensor["buffer"], dtype=np.float32).reshape(tensor["shape"])


def draw(path: Path, out: Path = OUT) -> Path:
    """The figure of the recording ``path``: for each skill, the camera frame and both pads' depth
    image at the step of the skill's firmest contact; the skill lanes, the actions, the reward and
    the pad forces over the episode."""
    rows = read_recording(path)
    steps = rows["world/tool"]["step"]
    switches = [(t, s[0]) for t, s in zip(rows["skill"]["step"], rows["skill"]["StateChange:state"], strict=True)]
    ends = [t for t, _ in switches[1:]] + [steps[-1]]
    depth = {t: sum(_taxels(rows, f"tactile/{pad}/depth", t).sum() for pad in PAD_NAMES) for t in steps}
    shown = []  # (step, skill): each skill's firmest contact, in the order skills first appear
    for name in dict.fromkeys(name for _, name in switches):
        spans = [range(t, end) for (t, n), end in zip(switches, ends, strict=True) if n == name]
        candidates = [t for span in spans for t in span]
        shown.append((max(candidates, key=lambda t: (depth[t], -t)), name))
    shown = shown[:5]
    depth_range = rows["tactile/left/depth"]["Tensor:value_range"][0][0]
    camera = "camera" in rows

    fig = plt.figure(figsize=(2.6 * len(shown), 9.5), layout="constrained")
    grid = fig.add_gridspec(5 if camera else 4, len(shown), height_ratios=([3] if camera else []) + [2, 0.5, 1.6, 1.6])
    row = 0
    for k, (t, name) in enumerate(shown):
        if camera:
            ax = fig.add_subplot(grid[0, k])
            ax.imshow(iio.imread(bytes(rows["camera"]["EncodedImage:blob"][rows["camera"]["step"].index(t)][0])))
            ax.set_title(f"step {t}: {name}", fontsize=9)
            ax.axis("off")
        ax = fig.add_subplot(grid[int(camera), k])
        pads = [_taxels(rows, f"tactile/{pad}/depth", t) for pad in PAD_NAMES]
        gap = np.full((pads[0].shape[0], 1), np.nan)
        image = ax.imshow(np.concatenate([pads[0], gap, pads[1]], axis=1), cmap="viridis", vmin=depth_range[0],
                          vmax=depth_range[1])
        ax.set_title(("" if camera else f"step {t}: {name}\n") + "depth, left | right pad", fontsize=8)
        ax.axis("off")
    fig.colorbar(image, ax=fig.axes[-1], shrink=0.8, label="mm")
    row = int(camera) + 1
    lanes = fig.add_subplot(grid[row, :])
    for (t, name), end in zip(switches, ends, strict=True):
        color = np.asarray(SKILL_COLORS[SKILL_NAMES.index(name)]) / 255.0
        lanes.broken_barh([(t, max(end - t, 1))], (0, 1), color=color)
        lanes.text(t + 0.5, 0.5, name, va="center", fontsize=8, color="white")
    lanes.set_yticks([])
    lanes.set_title("skill (entity 'skill')", fontsize=9, loc="left")
    actions = fig.add_subplot(grid[row + 1, :], sharex=lanes)
    for name in ACTION_NAMES:
        actions.plot(*_scalars(rows, f"action/{name}"), label=name, lw=1)
    actions.set_ylabel("action")
    actions.legend(ncol=7, fontsize=7, loc="upper right")
    actions.set_title("actions ('action/<entry>')", fontsize=9, loc="left")
    rewards = fig.add_subplot(grid[row + 2, :], sharex=lanes)
    rewards.plot(*_scalars(rows, "reward"), color="k", lw=1, label="reward")
    if "return_to_go" in rows:
        rewards.plot(*_scalars(rows, "return_to_go"), color="C3", lw=1, label="return-to-go")
    forces = rewards.twinx()
    for k, pad in enumerate(PAD_NAMES):
        forces.plot(*_scalars(rows, f"tactile/{pad}/force"), color=f"C{k + 8}", lw=1, ls="--", label=f"{pad} pad (N)")
    rewards.set_xlabel("step")
    rewards.legend(fontsize=7, loc="lower left")
    forces.legend(fontsize=7, loc="lower right")
    rewards.set_title("reward ('reward'), pad forces ('tactile/<pad>/force')", fontsize=9, loc="left")
    fig.suptitle(f"Drawn from {path.name} with matplotlib (not Rerun's viewer)", fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", nargs="?", help="an .rrd of python -m torchrl_test.viz (default: record the "
                                                     "demonstrator's first evaluation episode on the square table)")
    args = parser.parse_args()
    if args.recording is None:
        path = Path(tempfile.mkdtemp()) / "heuristic_square_table_episode0.rrd"
        viz_main(["heuristic", "--render", "--out", str(path)])
    else:
        path = Path(args.recording)
    print("wrote", draw(path))


if __name__ == "__main__":
    main()
