"""Tables and figures in the paper's layout: Table 1 / Table 2 (Markdown + CSV), t-SNE, bar plot.

Each cell of a table is ``mean ± half-width of the 95% CI`` over the evaluated episodes
(:func:`~torchrl_test.evaluation.metrics.aggregate`).

Examples:
    >>> eps = {("test", "square_table"): [{"success": 1.0, "steps": 20.0, "return": -4.0}],
    ...        ("test", "stool"): [{"success": 0.0, "steps": 80.0, "return": -12.0}]}
    >>> refs = {"square_table": -8.0, "stool": -8.0}
    >>> rows = table1_rows(eps, refs)
    >>> rows[0]["method"], rows[0]["AR_square_table"], rows[0]["AS_stool"]
    ('TEST (Ours)', 1.5, 80.0)
    >>> print(markdown_table1(rows).splitlines()[2])
    | TEST (Ours) | 1.50 ± 0.00 / 0.50 ± 0.00 | 1.00 ± 0.00 / 0.00 ± 0.00 | 20.0 ± 0.0 / 80.0 ± 0.0 |
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchrl_test.evaluation.metrics import aggregate
from torchrl_test.methods import METHODS
from torchrl_test.skills import SKILL_NAMES

__all__ = ["barplot_steps_per_skill", "markdown_table1", "markdown_table2", "table1_rows", "table2_rows",
           "tsne_embedding", "write_csv"]

_METRICS = (("AR", "{:.2f}"), ("ASR", "{:.2f}"), ("AS", "{:.1f}"))


def table1_rows(episodes: Mapping[tuple[str, str], Sequence[Mapping]], references: Mapping[str, float],
                furniture: Sequence[str] = ("square_table", "stool"), labels: Mapping[str, str] | None = None) -> list[dict]:
    """One row per method (paper order) with mean and CI of AR, ASR, AS per furniture.

    ``episodes[(method, furniture)]`` holds per-episode metrics; ``references[furniture]`` the
    heuristic's mean return on the same initial states; ``labels`` (default: the labels of
    :data:`~torchrl_test.methods.METHODS`) names the rows' keys, in the rows' order.
    """
    labels = {name: spec.label for name, spec in METHODS.items()} if labels is None else labels
    rows = []
    for method, label in labels.items():
        if not any((method, f) in episodes for f in furniture):
            continue
        row = {"method": label, "key": method}
        for f in furniture:
            eps = episodes.get((method, f))
            if not eps:
                continue
            agg = aggregate(eps, reference_return=references[f])
            row[f"episodes_{f}"] = agg["episodes"]
            for name, _ in _METRICS:
                row[f"{name}_{f}"], row[f"{name}_ci_{f}"] = agg[name]
            for skill in SKILL_NAMES:
                row[f"steps_{skill}_{f}"] = agg[f"steps_{skill}"][0] if f"steps_{skill}" in agg else float("nan")
        rows.append(row)
    return rows


def _cell(row: Mapping, name: str, fmt: str, furniture: Sequence[str]) -> str:
    parts = []
    for f in furniture:
        if f"{name}_{f}" in row:
            parts.append(f"{fmt.format(row[f'{name}_{f}'])} ± {fmt.format(row[f'{name}_ci_{f}'])}")
        else:
            parts.append("–")
    return " / ".join(parts)


def markdown_table1(rows: Sequence[Mapping], furniture: Sequence[str] = ("square_table", "stool")) -> str:
    """Table 1 ("generalization") as Markdown: ``Square Table / Stool`` in every cell."""
    title = " / ".join(f.replace("_", " ").title() for f in furniture)
    lines = [f"| Method ({title}) | AR (↑) | ASR (↑) | AS (↓) |", "|---|---|---|---|"]
    for row in rows:
        cells = [_cell(row, name, fmt, furniture) for name, fmt in _METRICS]
        lines.append(f"| {row['method']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table2_rows(episodes: Mapping[float, Sequence[Mapping]], reference: float) -> list[dict]:
    """One row per noise level (cm; the paper's order: increasing, then 0.0 last)."""
    levels = sorted(k for k in episodes if k > 0) + [k for k in episodes if k == 0]
    rows = []
    for level in levels:
        agg = aggregate(episodes[level], reference_return=reference)
        row = {"noise_cm": level, "episodes": agg["episodes"]}
        for name, _ in _METRICS:
            row[name], row[f"{name}_ci"] = agg[name]
        rows.append(row)
    return rows


def markdown_table2(rows: Sequence[Mapping]) -> str:
    """Table 2 ("robustness") as Markdown."""
    lines = ["| Noise level (cm) | Reward (↑) | ASR (↑) | AS (↓) |", "|---|---|---|---|"]
    for row in rows:
        cells = [f"{fmt.format(row[name])} ± {fmt.format(row[name + '_ci'])}" for name, fmt in _METRICS]
        lines.append(f"| {row['noise_cm']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: Sequence[Mapping], path: str | Path) -> Path:
    """Rows as CSV (columns: the union of the rows' keys, in first-seen order)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


def tsne_embedding(embeddings: np.ndarray, *, seed: int = 0, perplexity: float = 30.0) -> np.ndarray:
    """2-D t-SNE (scikit-learn) of ``[N, D]`` embeddings."""
    from sklearn.manifold import TSNE

    embeddings = np.asarray(embeddings, dtype=np.float32)
    if embeddings.ndim != 2 or embeddings.shape[0] < 3:
        raise ValueError(f"t-SNE needs [N >= 3, D] embeddings, got shape {embeddings.shape}")
    perplexity = min(perplexity, (embeddings.shape[0] - 1) / 3)
    return TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(embeddings)


def _save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` (parents created) and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def plot_tsne(points: np.ndarray, skills: np.ndarray, furniture: Sequence[str], path: str | Path,
              source: Sequence[str] | None = None) -> Path:
    """Scatter of t-SNE ``points`` coloured by skill, one marker per furniture.

    With ``source`` (the policy that produced each point), points of ``"test"`` rollouts are drawn
    as black-edged crosses over the others.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = {"square_table": "o", "stool": "^"}
    fig, ax = plt.subplots(figsize=(6, 4.8))
    furniture = np.asarray(furniture)
    source = np.asarray(source) if source is not None else np.full(len(points), "")
    for z, name in enumerate(SKILL_NAMES):
        for f in np.unique(furniture):
            sel = (skills == z) & (furniture == f) & (source != "test")
            if sel.any():
                ax.scatter(points[sel, 0], points[sel, 1], s=9, marker=markers.get(str(f), "s"), color=f"C{z}",
                           alpha=0.7, label=f"{name} ({str(f).replace('_', ' ')})")
    own = source == "test"
    if own.any():
        ax.scatter(points[own, 0], points[own, 1], s=14, marker="x", c=[f"C{int(z)}" for z in skills[own]],
                   linewidths=0.8, label="TEST's own rollouts")
    ax.set_title("t-SNE of TEST's skill-token embeddings")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=6, ncol=2, markerscale=1.5)
    return _save_figure(fig, path)


def barplot_steps_per_skill(rows: Sequence[Mapping], path: str | Path, furniture: str = "square_table") -> Path:
    """Grouped bar plot of the average policy steps per skill of each method (Table 1 rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if f"steps_pick_{furniture}" in r]
    if not rows:
        raise ValueError(f"no rows with steps per skill on {furniture!r}")
    x = np.arange(len(SKILL_NAMES))
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(6.5, 3.5))
    for i, row in enumerate(rows):
        values = [row[f"steps_{s}_{furniture}"] for s in SKILL_NAMES]
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, values, width, label=row["method"])
    ax.set_xticks(x, SKILL_NAMES)
    ax.set_ylabel("average steps (↓)")
    ax.set_title(f"Average steps per skill ({furniture.replace('_', ' ')})")
    ax.legend(fontsize=7)
    return _save_figure(fig, path)
