"""Summary and plots of a dataset: ``python -m torchrl_test.data.summary PATH [--out DIR]``.

Prints episodes, steps, success, segments and steps per skill, and bytes per step; writes
``segment_lengths.png`` (segment lengths per skill), ``tactile.png`` (the tactile frame of the
step with the strongest contact) and ``leg_trajectory.png`` (the leg's path in one episode,
coloured by skill) to ``DIR`` (default: ``PATH/plots``).

Examples:
    >>> import tempfile
    >>> from torchrl_test.data import collect_dataset
    >>> from torchrl_test.data.summary import summarize
    >>> path = tempfile.mkdtemp() + "/demo"
    >>> _ = collect_dataset(path, num_episodes=1, seed=0, progress=False)
    >>> summary = summarize(path)
    >>> summary["episodes"], summary["success_rate"]
    (1, 1.0)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchrl_test.data.dataset import DatasetError, load_dataset, read_manifest
from torchrl_test.skills import SKILL_NAMES

__all__ = ["summarize", "format_summary", "plot_dataset", "main"]


def _segment_table(td) -> tuple[torch.Tensor, torch.Tensor]:
    """Skill and length of every segment."""
    segment = td["segment"]
    last = torch.ones_like(segment, dtype=torch.bool)
    last[:-1] = segment[1:] != segment[:-1]
    ends = torch.nonzero(last).squeeze(-1)
    lengths = torch.diff(ends, prepend=torch.tensor([-1]))
    return td["skill"][ends], lengths


def summarize(path: str | Path, *, verify: bool = True) -> dict:
    """Figures of the dataset at ``path`` (loads it, checking its checksums if ``verify``).

    Examples:
        >>> import tempfile
        >>> from torchrl_test.data import collect_dataset
        >>> path = tempfile.mkdtemp() + "/demo"
        >>> _ = collect_dataset(path, num_episodes=1, seed=0, progress=False)
        >>> sorted(summarize(path)["segments_per_skill"])
        ['adjust', 'insert', 'pick', 'reach', 'screw']
    """
    manifest = read_manifest(path)
    td = load_dataset(path, verify=verify)[:]
    skill, lengths = _segment_table(td)
    episode = td["episode"]
    ep_end = torch.ones_like(episode, dtype=torch.bool)
    ep_end[:-1] = episode[1:] != episode[:-1]
    rows = td.shape[0]
    per_skill = {}
    for z, name in enumerate(SKILL_NAMES):
        lz = lengths[skill == z].double()
        per_skill[name] = {"segments": int(lz.numel()), "steps": int(lz.sum()),
                           "mean_length": float(lz.mean()) if lz.numel() else 0.0}
    return {
        "path": str(path),
        "furniture": manifest["furniture"],
        "episodes": int(ep_end.sum()),
        "steps": rows,
        "segments": int(lengths.numel()),
        "segments_terminated": int(td["next", "skill_done"].reshape(-1)[torch.cumsum(lengths, 0) - 1].sum()),
        "success_rate": float(td["next", "success"].reshape(-1)[ep_end].double().mean()),
        "mean_steps_per_episode": rows / max(1, int(ep_end.sum())),
        "segments_per_skill": {k: v["segments"] for k, v in per_skill.items()},
        "steps_per_skill": {k: v["steps"] for k, v in per_skill.items()},
        "mean_segment_length": {k: round(v["mean_length"], 2) for k, v in per_skill.items()},
        "bytes_per_step": manifest["storage"]["bytes"] / rows,
        "seed": manifest["config"].get("seed"),
        "checksum": manifest["checksums"]["sha256"],
    }


def _pieces(furniture) -> str:
    if isinstance(furniture, str):
        return furniture
    return f"{len(furniture)} pieces: {furniture[0]}" + (f" ... {furniture[-1]}" if len(furniture) > 1 else "")


def format_summary(summary: dict) -> str:
    """A readable multi-line text of :func:`summarize`'s figures.

    Examples:
        >>> print(format_summary({"path": "p", "furniture": "stool", "episodes": 2, "steps": 10,
        ...     "segments": 3, "segments_terminated": 3, "success_rate": 0.5,
        ...     "mean_steps_per_episode": 5.0, "bytes_per_step": 4.0, "seed": 0, "checksum": "ab",
        ...     "segments_per_skill": {"pick": 3}, "steps_per_skill": {"pick": 10},
        ...     "mean_segment_length": {"pick": 3.3}}).splitlines()[1])
        episodes 2, steps 10 (5.0 per episode), success 0.50
    """
    lines = [
        f"dataset {summary['path']} ({_pieces(summary['furniture'])}, seed {summary['seed']}, "
        f"sha256 {summary['checksum'][:12]})",
        f"episodes {summary['episodes']}, steps {summary['steps']} ({summary['mean_steps_per_episode']:.1f} per "
        f"episode), success {summary['success_rate']:.2f}",
        f"segments {summary['segments']} ({summary['segments_terminated']} ended by beta_z = 1), "
        f"bytes per step {summary['bytes_per_step']:.0f}",
        f"{'skill':<8}{'segments':>10}{'steps':>8}{'mean length':>13}",
    ]
    for name, n in summary["segments_per_skill"].items():
        lines.append(f"{name:<8}{n:>10}{summary['steps_per_skill'][name]:>8}"
                     f"{summary['mean_segment_length'][name]:>13.2f}")
    return "\n".join(lines)


def plot_dataset(path: str | Path, out: str | Path, *, episode: int | None = None) -> list[Path]:
    """Write the three plots of the dataset at ``path`` into ``out``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    td = load_dataset(path, verify=False)[:]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    skill, lengths = _segment_table(td)
    files = []

    fig, ax = plt.subplots(figsize=(6, 3.5))
    data = [lengths[skill == z].numpy() for z in range(len(SKILL_NAMES))]
    ax.boxplot(data, tick_labels=list(SKILL_NAMES))
    ax.set_ylabel("segment length (policy steps)")
    ax.set_title("Segment lengths per skill")
    files.append(out / "segment_lengths.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    tactile = td["observation", "tactile"]
    strongest = int(tactile[:, :, 0].flatten(1).sum(-1).argmax())
    frame = tactile[strongest]  # [pads, channels, rows, cols]
    pads, channels = frame.shape[:2]
    fig, axes = plt.subplots(pads, channels, figsize=(2 * channels, 2 * pads), squeeze=False)
    for p in range(pads):
        for c in range(channels):
            axes[p][c].imshow(frame[p, c].numpy(), cmap="viridis")
            axes[p][c].set_title(f"pad {p} ch {c}", fontsize=8)
            axes[p][c].axis("off")
    fig.suptitle(f"Tactile frame, step {strongest} ({SKILL_NAMES[int(td['skill'][strongest])]})")
    files.append(out / "tactile.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    episode = int(td["episode"][0]) if episode is None else episode
    mask = td["episode"] == episode
    leg = td["state", "leg_pose"][mask][:, :3].numpy()
    skills = td["skill"][mask].numpy()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = range(len(leg))
    for i, axis in enumerate("xyz"):
        ax.plot(steps, leg[:, i], label=f"leg {axis}", color=f"C{i}")
    for z, name in enumerate(SKILL_NAMES):
        idx = (skills == z).nonzero()[0]
        if len(idx):
            ax.scatter(idx, leg[idx, 2], s=8, color=f"C{z + 3}", label=name, zorder=3)
    ax.set_xlabel("policy step")
    ax.set_ylabel("position (m)")
    ax.set_title(f"Leg trajectory, episode {episode}")
    ax.legend(fontsize=7, ncol=2)
    files.append(out / "leg_trajectory.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)
    return files


def main(argv: list[str] | None = None) -> dict:
    """Command line: print the summary of ``PATH`` and write its plots."""
    parser = argparse.ArgumentParser(prog="python -m torchrl_test.data.summary", description=__doc__.splitlines()[0])
    parser.add_argument("path", help="dataset directory")
    parser.add_argument("--out", default=None, help="folder for the plots (default: PATH/plots)")
    parser.add_argument("--episode", type=int, default=None, help="episode of the leg-trajectory plot")
    parser.add_argument("--no-verify", action="store_true", help="skip the checksum verification")
    args = parser.parse_args(argv)
    try:
        summary = summarize(args.path, verify=not args.no_verify)
    except (FileNotFoundError, DatasetError) as e:
        parser.exit(2, f"error: {e}\n")
    print(format_summary(summary))
    files = plot_dataset(args.path, args.out or Path(args.path) / "plots", episode=args.episode)
    print("plots: " + ", ".join(str(f) for f in files))
    return summary


if __name__ == "__main__":
    main()
