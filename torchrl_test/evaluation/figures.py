"""Figures of what TEST learned and does: the t-SNE of its encoder's tokens, the steps per skill,
and one episode's touch against its skills.

- :func:`barplot_skill_steps`: mean policy steps per skill with per-episode 95% error bars, one
  group per skill and one bar per method, one panel per furniture (the paper's bar plot);
- :func:`tsne_figures`: the t-SNE of two tokens of the TEST encoder along episodes, coloured by
  skill: ``tsne_observation.png``, the step's last observation token, which does not read the
  current step's skill label (the main figure), and ``tsne_skill_token.png``, the skill token
  the STM and TEPO heads read, which reads it
  (:meth:`~torchrl_test.modules.TESTModel.embeddings` gives both);
- :func:`plot_tactile_episode`: one episode's tactile signals per pad (contact depth, marker
  shear, slip speed) and normal forces over its policy steps, on the band of the skill each
  step executed.

Examples:
    >>> import tempfile, pathlib
    >>> eps = {("test", "square_table"): [{"steps_pick": 14.0, "steps_reach": 12.0}, {"steps_pick": 16.0}],
    ...        ("heuristic", "square_table"): [{"steps_pick": 15.0, "steps_reach": 11.0}]}
    >>> mean, half_width = skill_steps(eps, "test", "square_table")["pick"]
    >>> mean, round(half_width, 2)
    (15.0, 12.71)
    >>> path = barplot_skill_steps(eps, pathlib.Path(tempfile.mkdtemp()) / "bars.png", ["square_table"])
    >>> path.name, path.stat().st_size > 0
    ('bars.png', True)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchrl_test.evaluation.metrics import mean_ci
from torchrl_test.evaluation.report import tsne_embedding
from torchrl_test.methods import METHODS
from torchrl_test.skills import SKILL_NAMES

__all__ = ["TSNE_CAPTIONS", "TSNE_FILES", "barplot_skill_steps", "plot_tactile_episode", "plot_token_tsne",
           "skill_steps", "tsne_figures"]

#: File name of each token's t-SNE figure.
TSNE_FILES = {"observation": "tsne_observation.png", "skill": "tsne_skill_token.png"}
#: Title and caption of each token's t-SNE figure.
TSNE_CAPTIONS = {
    "observation": ("t-SNE of TEST's observation-token embeddings (label-free)",
                    "Encoder output at each step's last observation token: it reads the step's reward-to-go and "
                    "observations and the earlier steps' tokens (their skills included); it does not read the "
                    "current step's skill label."),
    "skill": ("t-SNE of TEST's skill-token embeddings (reads the label)",
              "Encoder output at each step's skill token, which the STM and TEPO heads read: it reads the "
              "current step's skill label as input, so grouping by skill is partly by construction."),
}
_FURNITURE_MARKERS = {"square_table": ("o", "x"), "stool": ("^", "+")}
#: Markers of the other pieces (the demonstrator's, TEST's), in turn.
_OTHER_MARKERS = (("s", "1"), ("D", "2"), ("v", "3"), ("P", "4"), ("*", "|"))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` (parents created) and free it."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return path


def skill_steps(episodes: Mapping[tuple[str, str], Sequence[Mapping]], method: str,
                furniture: str) -> dict[str, tuple[float, float]]:
    """Mean and 95% CI half-width, over the episodes of ``(method, furniture)``, of each skill's
    steps (the ``steps_<skill>`` of :func:`~torchrl_test.evaluation.metrics.episode_metrics`; an
    episode without an entry spent no step in that skill). Empty without episodes."""
    eps = list(episodes.get((method, furniture), ()))
    if not eps:
        return {}
    return {s: mean_ci([float(e.get(f"steps_{s}") or 0.0) for e in eps]) for s in SKILL_NAMES}


def barplot_skill_steps(episodes: Mapping[tuple[str, str], Sequence[Mapping]], path: str | Path,
                        furniture: Sequence[str] | None = None,
                        methods: Sequence[str] = ("test", "heuristic")) -> Path:
    """Bar plot of the mean steps per skill of ``methods``, skill by skill, one panel per furniture.

    ``episodes[(method, furniture)]`` holds per-episode metric dicts (the ``"episodes"`` of the
    evaluation files, as :func:`~torchrl_test.evaluation.report.table1_rows` reads them);
    ``furniture`` names the panels' pieces (default: every piece of ``episodes``, in order). Each
    bar is the mean over the episodes, its error bar the 95% confidence interval (Student t,
    :func:`~torchrl_test.evaluation.metrics.mean_ci`); a method without episodes on a furniture
    is left out of its panel.
    """
    if furniture is None:
        furniture = list(dict.fromkeys(f for _, f in episodes))
    elif isinstance(furniture, str):
        furniture = [furniture]
    panels = [(f, [m for m in methods if episodes.get((m, f))]) for f in furniture]
    if not any(present for _, present in panels):
        raise ValueError(f"no episodes of {list(methods)} on {list(furniture)}")
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), sharey=True, squeeze=False)
    x = np.arange(len(SKILL_NAMES))
    for ax, (f, present) in zip(axes[0], panels, strict=True):
        width = 0.8 / max(len(present), 1)
        for i, method in enumerate(methods):
            if method not in present:
                continue
            stats = skill_steps(episodes, method, f)
            means, half = ([stats[s][k] for s in SKILL_NAMES] for k in (0, 1))
            label = METHODS[method].label if method in METHODS else method
            ax.bar(x + (present.index(method) - (len(present) - 1) / 2) * width, means, width, yerr=half,
                   capsize=3, color=f"C{i}", label=f"{label} (n={len(episodes[(method, f)])})")
        ax.set_xticks(x, SKILL_NAMES)
        ax.set_title(f.replace("_", " ").title())
        if present:
            ax.legend(fontsize=7)
    axes[0][0].set_ylabel("mean steps per episode (↓)")
    fig.suptitle("Steps per skill (error bars: 95% CI over episodes)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_token_tsne(points: np.ndarray, skills: np.ndarray, furniture: Sequence[str], path: str | Path, *,
                    source: Sequence[str] | None = None, title: str = "", caption: str = "") -> Path:
    """Scatter of t-SNE ``points`` coloured by skill, one marker per furniture and source.

    ``source`` names the policy that produced each point: ``"test"`` points (TEST's own episodes)
    are drawn as crosses (``x`` square table, ``+`` stool), the others (the demonstrator's) as
    filled circles and triangles. ``caption`` is written under the axes.
    """
    plt = _pyplot()
    points, skills = np.asarray(points), np.asarray(skills).reshape(-1)
    furniture = np.asarray(furniture)
    source = np.asarray(source) if source is not None else np.full(len(points), "")
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    others = [str(f) for f in np.unique(furniture) if str(f) not in _FURNITURE_MARKERS]
    for own in (False, True):
        for f in np.unique(furniture):
            heuristic_marker, own_marker = _FURNITURE_MARKERS.get(
                str(f)) or _OTHER_MARKERS[others.index(str(f)) % len(_OTHER_MARKERS)]
            for z, name in enumerate(SKILL_NAMES):
                sel = (skills == z) & (furniture == f) & ((source == "test") == own)
                if not sel.any():
                    continue
                who = "TEST" if own else "heuristic"
                ax.scatter(points[sel, 0], points[sel, 1], s=14 if own else 9, color=f"C{z}",
                           marker=own_marker if own else heuristic_marker, alpha=0.9 if own else 0.6,
                           linewidths=0.8 if own else None,
                           label=f"{name} ({str(f).replace('_', ' ')}, {who})")
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=5.5, ncol=2, markerscale=1.5)
    if caption:
        fig.text(0.5, 0.0, caption, ha="center", va="top", fontsize=7, wrap=True)
    fig.tight_layout()
    return _save(fig, path)


def tsne_figures(embeddings: Mapping[str, np.ndarray], skills: np.ndarray, furniture: Sequence[str],
                 root: str | Path, *, source: Sequence[str] | None = None, seed: int = 0) -> dict[str, Path]:
    """One t-SNE figure per token of ``embeddings`` (``{"observation": [N, D], "skill": [N, D]}``,
    from :meth:`~torchrl_test.modules.TESTModel.embeddings`) under ``root``, named by
    :data:`TSNE_FILES` and titled and captioned by :data:`TSNE_CAPTIONS`. Returns the paths.

    Examples:
        >>> import tempfile
        >>> rng = np.random.default_rng(0)
        >>> emb = {"observation": rng.normal(size=(12, 4)), "skill": rng.normal(size=(12, 4))}
        >>> paths = tsne_figures(emb, np.arange(12) % 5, ["stool"] * 12, tempfile.mkdtemp())
        >>> sorted(p.name for p in paths.values())
        ['tsne_observation.png', 'tsne_skill_token.png']
    """
    unknown = sorted(set(embeddings) - set(TSNE_FILES))
    if unknown:
        raise ValueError(f"no t-SNE figure for tokens {unknown}: expected some of {sorted(TSNE_FILES)}")
    paths = {}
    for token, values in embeddings.items():
        title, caption = TSNE_CAPTIONS[token]
        paths[token] = plot_token_tsne(tsne_embedding(values, seed=seed), skills, furniture,
                                       Path(root) / TSNE_FILES[token], source=source, title=title, caption=caption)
    return paths


def plot_tactile_episode(tactile: np.ndarray, skills: np.ndarray, path: str | Path, *,
                         pad_force: np.ndarray | None = None, title: str = "") -> Path:
    """One episode's touch over its policy steps, on coloured bands of the skill each step executed.

    ``tactile`` is the episode's ``[T, 2, 4, rows, cols]`` tactile images (per pad: depth in mm,
    marker displacement along x and y in mm, slip speed in mm/s; the cell's own observation, not a
    standardized one), ``skills`` the ``[T]`` skill indices, ``pad_force`` optionally the ``[T, 2]``
    normal force on each pad (N). Panels: the pads' summed contact depth, their mean marker shear
    (the displacement's magnitude over the taxels in contact), their peak slip speed and, with
    ``pad_force``, the normal forces.
    """
    tactile, skills = np.asarray(tactile, dtype=np.float64), np.asarray(skills).reshape(-1)
    if tactile.ndim != 5 or tactile.shape[1:3] != (2, 4):
        raise ValueError(f"tactile must be [T, 2, 4, rows, cols] (pads, channels), got shape {tactile.shape}")
    if skills.shape[0] != tactile.shape[0]:
        raise ValueError(f"skills has {skills.shape[0]} steps, tactile {tactile.shape[0]}")
    depth, slip = tactile[:, :, 0], tactile[:, :, 3]
    shear = np.linalg.norm(tactile[:, :, 1:3], axis=2)
    touching = depth > 0
    mean_shear = np.where(touching.any(axis=(2, 3)),
                          (shear * touching).sum(axis=(2, 3)) / np.maximum(touching.sum(axis=(2, 3)), 1), 0.0)
    panels = [("contact depth, summed (mm)", depth.sum(axis=(2, 3))), ("marker shear in contact (mm)", mean_shear),
              ("peak slip speed (mm/s)", slip.max(axis=(2, 3)))]
    if pad_force is not None:
        panels.append(("normal force (N)", np.asarray(pad_force, dtype=np.float64).reshape(-1, 2)))
    plt = _pyplot()
    fig, axes = plt.subplots(len(panels), 1, figsize=(8.0, 1.7 * len(panels) + 0.8), sharex=True, squeeze=False)
    steps = np.arange(len(skills))
    colours = plt.get_cmap("tab10")
    starts = np.flatnonzero(np.r_[True, skills[1:] != skills[:-1]])
    ends = np.r_[starts[1:], len(skills)]
    for ax, (label, values) in zip(axes[:, 0], panels, strict=True):
        for a, b in zip(starts, ends, strict=True):
            ax.axvspan(a - 0.5, b - 0.5, color=colours(int(skills[a])), alpha=0.15, lw=0)
        for pad, style in ((0, "-"), (1, "--")):
            ax.plot(steps, values[:, pad], style, color="k", lw=1.0, label=f"pad {pad}")
        ax.set_ylabel(label, fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours(i), alpha=0.3) for i in range(len(SKILL_NAMES))]
    axes[-1, 0].set_xlabel("policy step")
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.suptitle(title, y=0.985, fontsize=10)
    fig.legend(handles, SKILL_NAMES, loc="upper center", bbox_to_anchor=(0.5, 0.955), ncol=len(SKILL_NAMES),
               fontsize=8, frameon=False)
    return _save(fig, path)
