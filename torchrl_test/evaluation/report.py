"""Tables and figures in the paper's layout: Table 1 / Table 2 (Markdown + CSV), the return-to-go
sweep, the t-SNE projection, return against steps (the bar plot and the t-SNE figures:
:mod:`~torchrl_test.evaluation.figures`).

The tables take the episodes of each row grouped by training seed (``{seed: [episode, ...]}``; an
ensemble deployed as one policy is one "seed"). Each cell of a Markdown table reads
``mean ± a (± b)``: ``a`` the half-width of the 95% CI over the pooled episodes, ``b`` that over
the training seeds' means (``n/a`` for one seed), by
:func:`~torchrl_test.evaluation.metrics.aggregate_seeds`; the CSV holds them as ``<metric>``,
``<metric>_ci`` and ``<metric>_seed_ci``.

Examples:
    >>> eps = {("test", "square_table"): {0: [{"success": 1.0, "steps": 20.0, "return": -4.0}],
    ...                                   1: [{"success": 1.0, "steps": 30.0, "return": -6.0}]},
    ...        ("test", "stool"): {0: [{"success": 0.0, "steps": 80.0, "return": -12.0}]}}
    >>> refs = {"square_table": -8.0, "stool": -8.0}
    >>> rows = table1_rows(eps, refs)
    >>> rows[0]["method"], rows[0]["AR_square_table"], rows[0]["AS_stool"], rows[0]["seeds_square_table"]
    ('TEST (Ours)', 1.375, 80.0, 2)
    >>> print(markdown_table1(rows).splitlines()[2])
    | TEST (Ours) | 1.38 ± 1.59 (± 1.59) / 0.50 ± 0.00 (± n/a) | 1.00 ± 0.00 (± 0.00) / 0.00 ± 0.00 (± n/a) | 25.0 ± 63.5 (± 63.5) / 80.0 ± 0.0 (± n/a) | 2 / 1 |
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchrl_test.evaluation.metrics import aggregate_seeds, return_steps_correlation
from torchrl_test.methods import METHODS
from torchrl_test.skills import SKILL_NAMES

__all__ = ["markdown_sweep", "markdown_table1", "markdown_table2", "plot_return_vs_steps",
           "plot_sweep", "sweep_rows", "table1_rows", "table2_rows", "tsne_embedding", "write_csv"]

_METRICS = (("AR", "{:.2f}"), ("ASR", "{:.2f}"), ("AS", "{:.1f}"))
#: The note under every Markdown table.
_LEGEND = ("Each cell: mean ± half-width of the 95% CI over the pooled episodes "
           "(± that over the training seeds' means; n/a for one seed).")


def _by_seed(episodes: Mapping | Sequence[Mapping]) -> Mapping:
    """``episodes`` as ``{seed: [episode, ...]}``; a plain list of episodes is one seed's."""
    return episodes if isinstance(episodes, Mapping) else {0: list(episodes)}


def _metric_columns(agg: Mapping, suffix: str = "", names: Sequence[str] = ("AR", "ASR", "AS")) -> dict:
    """``<name>``, ``<name>_ci`` and ``<name>_seed_ci`` (each followed by ``suffix``) of ``agg``'s metrics."""
    out = {}
    for name in names:
        if name in agg:
            out[f"{name}{suffix}"], out[f"{name}_ci{suffix}"] = agg[name]
            out[f"{name}_seed_ci{suffix}"] = agg[f"{name}_seed"][1]
    return out


def _interval(row: Mapping, name: str, fmt: str, suffix: str = "") -> str:
    """``"mean ± episode CI (± seed CI)"`` of metric ``name`` in ``row`` (``–`` when absent)."""
    if f"{name}{suffix}" not in row:
        return "–"
    seed = row.get(f"{name}_seed_ci{suffix}", float("nan"))
    seed = "n/a" if seed is None or not math.isfinite(seed) else fmt.format(seed)
    return f"{fmt.format(row[f'{name}{suffix}'])} ± {fmt.format(row[f'{name}_ci{suffix}'])} (± {seed})"


def table1_rows(episodes: Mapping[tuple[str, str], Mapping[object, Sequence[Mapping]]], references: Mapping[str, float],
                furniture: Sequence[str] | None = None, labels: Mapping[str, str] | None = None) -> list[dict]:
    """One row per method (paper order) with AR, ASR, AS per furniture, each with both intervals.

    ``episodes[(method, furniture)]`` maps each training seed to its per-episode metrics (a plain
    list counts as one seed); ``references[furniture]`` is the heuristic's mean return on the same
    initial states; ``furniture`` names the columns' pieces, in order (default: those of
    ``references``); ``labels`` (default: the labels of :data:`~torchrl_test.methods.METHODS`) names
    the rows' keys, in the rows' order. A row holds, per furniture ``f``, ``episodes_f``,
    ``seeds_f``, ``<metric>_f``, ``<metric>_ci_f``, ``<metric>_seed_ci_f`` and ``steps_<skill>_f``.
    """
    labels = {name: spec.label for name, spec in METHODS.items()} if labels is None else labels
    furniture = list(references) if furniture is None else [furniture] if isinstance(furniture, str) else furniture
    rows = []
    for method, label in labels.items():
        if not any((method, f) in episodes for f in furniture):
            continue
        row = {"method": label, "key": method}
        for f in furniture:
            eps = episodes.get((method, f))
            if not eps or not any(_by_seed(eps).values()):
                continue
            agg = aggregate_seeds(_by_seed(eps), reference_return=references[f])
            row[f"episodes_{f}"], row[f"seeds_{f}"] = agg["episodes"], agg["seeds"]
            row.update(_metric_columns(agg, f"_{f}"))
            for skill in SKILL_NAMES:
                row[f"steps_{skill}_{f}"] = agg[f"steps_{skill}"][0] if f"steps_{skill}" in agg else float("nan")
        rows.append(row)
    return rows


def _row_furniture(rows: Sequence[Mapping]) -> list[str]:
    """The pieces of :func:`table1_rows` rows, in the order their columns first appear."""
    seen: dict[str, None] = {}
    for row in rows:
        for key in row:
            if key.startswith("episodes_"):
                seen.setdefault(key[len("episodes_"):])
    return list(seen)


def markdown_table1(rows: Sequence[Mapping], furniture: Sequence[str] | None = None) -> str:
    """Table 1 ("generalization") as Markdown: one value per piece of ``furniture`` in every cell
    (``Square Table / Stool`` for the paper's; default: the rows' pieces, in order), and the number
    of training seeds of each."""
    furniture = _row_furniture(rows) if furniture is None else [furniture] if isinstance(furniture, str) else furniture
    title = " / ".join(f.replace("_", " ").title() for f in furniture)
    lines = [f"| Method ({title}) | AR (↑) | ASR (↑) | AS (↓) | Seeds |", "|---|---|---|---|---|"]
    for row in rows:
        cells = [" / ".join(_interval(row, name, fmt, f"_{f}") for f in furniture) for name, fmt in _METRICS]
        cells.append(" / ".join(str(row.get(f"seeds_{f}", "–")) for f in furniture))
        lines.append(f"| {row['method']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n{_LEGEND}\n"


def table2_rows(episodes: Mapping[float, Mapping[object, Sequence[Mapping]]], reference: float,
                furniture: str | None = None) -> list[dict]:
    """One row per noise level (cm; the paper's order: increasing, then 0.0 last).

    ``episodes[level]`` maps each training seed to its episodes (a plain list counts as one seed);
    ``reference`` is the heuristic's mean return on that furniture (AR's normalizer). With
    ``furniture`` every row also carries it (``markdown_table2`` then adds a column for it).
    """
    levels = sorted(k for k in episodes if k > 0) + [k for k in episodes if k == 0]
    rows = []
    for level in levels:
        agg = aggregate_seeds(_by_seed(episodes[level]), reference_return=reference)
        row = {"furniture": furniture} if furniture is not None else {}
        rows.append({**row, "noise_cm": level, "episodes": agg["episodes"], "seeds": agg["seeds"],
                     **_metric_columns(agg)})
    return rows


def markdown_table2(rows: Sequence[Mapping]) -> str:
    """Table 2 ("robustness") as Markdown; a first column names the furniture when the rows carry it."""
    named = any("furniture" in row for row in rows)
    head = "| Furniture " * named + "| Noise level (cm) | Reward (↑) | ASR (↑) | AS (↓) | Seeds |"
    lines = [head, "|---" * (5 + named) + "|"]
    for row in rows:
        cells = [_interval(row, name, fmt) for name, fmt in _METRICS]
        first = f"| {row['furniture'].replace('_', ' ')} " if named else ""
        lines.append(first + f"| {row['noise_cm']:.1f} | " + " | ".join(cells) + f" | {row['seeds']} |")
    return "\n".join(lines) + f"\n\n{_LEGEND}\n"


def sweep_rows(episodes: Mapping[str, Mapping[object, Sequence[Mapping]]], reference_return: float) -> list[dict]:
    """One row per target return-to-go ``R_0`` of the sweep, in ``episodes``' order.

    ``episodes[label]`` (``label``: e.g. ``"q0.5"``, ``"q0.9"``, ``"q0.99"``, ``"max"``,
    ``"constant"``) maps each training seed to the episodes run with that target. A row holds
    ``R0``, ``episodes``, ``seeds`` and ``<metric>``, ``<metric>_ci``, ``<metric>_seed_ci`` for
    ASR, AS and AR (against ``reference_return``, the heuristic's mean return).

    Examples:
        >>> eps = {"q0.5": {0: [{"success": 0.0, "steps": 80.0, "return": -9.0}]},
        ...        "max": {0: [{"success": 1.0, "steps": 30.0, "return": -3.0}]}}
        >>> print(markdown_sweep(sweep_rows(eps, reference_return=-6.0)).splitlines()[3])
        | max | 1.00 ± 0.00 (± n/a) | 30.0 ± 0.0 (± n/a) | 1.50 ± 0.00 (± n/a) | 1 |
    """
    rows = []
    for label, eps in episodes.items():
        agg = aggregate_seeds(_by_seed(eps), reference_return=reference_return)
        rows.append({"R0": str(label), "episodes": agg["episodes"], "seeds": agg["seeds"],
                     **_metric_columns(agg, names=("ASR", "AS", "AR"))})
    return rows


def markdown_sweep(rows: Sequence[Mapping]) -> str:
    """The return-to-go sweep as Markdown: one row per target ``R_0``."""
    lines = ["| Target R_0 | ASR (↑) | AS (↓) | AR (↑) | Seeds |", "|---|---|---|---|---|"]
    fmt = dict(_METRICS)
    for row in rows:
        cells = [_interval(row, name, fmt[name]) for name in ("ASR", "AS", "AR")]
        lines.append(f"| {row['R0']} | " + " | ".join(cells) + f" | {row['seeds']} |")
    return "\n".join(lines) + f"\n\n{_LEGEND}\n"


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


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_return_vs_steps(episodes: Mapping[tuple[str, str], Mapping[object, Sequence[Mapping]]], path: str | Path,
                         labels: Mapping[str, str] | None = None) -> Path:
    """Scatter of every episode's return (y) against its steps (x; AS's, failures at the cap).

    ``episodes[(method, furniture)]`` as :func:`table1_rows` reads it; one colour per method (in
    ``labels``' order, default :data:`~torchrl_test.methods.METHODS`), one marker per furniture.
    The title gives Pearson's r over all the episodes.
    """
    plt = _pyplot()
    labels = {name: spec.label for name, spec in METHODS.items()} if labels is None else labels
    methods = [m for m in labels if any(k[0] == m for k in episodes)]
    methods += sorted({k[0] for k in episodes} - set(methods))
    furniture = sorted({k[1] for k in episodes})
    markers = dict(zip(furniture, "o^sDv<>", strict=False))
    pooled = []
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for i, method in enumerate(methods):
        for f in furniture:
            eps = [e for g in _by_seed(episodes.get((method, f), [])).values() for e in g]
            if eps:
                pooled += eps
                ax.scatter([e["steps"] for e in eps], [e["return"] for e in eps], s=14, alpha=0.6, color=f"C{i % 10}",
                           marker=markers[f])
    if not pooled:
        plt.close(fig)
        raise ValueError("no episodes to plot")
    for i, method in enumerate(methods):
        ax.scatter([], [], color=f"C{i % 10}", marker="o", label=labels.get(method, method))
    for f in furniture:
        ax.scatter([], [], color="k", marker=markers[f], label=f.replace("_", " "))
    r = return_steps_correlation({"all": pooled})["pooled"]["r"]
    ax.set_xlabel("steps (failures at the cap)")
    ax.set_ylabel("return")
    r = f"{r:.2f}" if math.isfinite(r) else "n/a"
    ax.set_title(f"Return against steps (Pearson r = {r}, {len(pooled)} episodes)")
    ax.legend(fontsize=6)
    return _save_figure(fig, path)


def plot_sweep(rows: Sequence[Mapping], path: str | Path) -> Path:
    """AS and ASR of :func:`sweep_rows` against the target ``R_0``, in two panels.

    Thin capped bars: the 95% CI over the pooled episodes; thick bars: that over the training
    seeds (where there are several).
    """
    if not rows:
        raise ValueError("no sweep rows to plot")
    plt = _pyplot()
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.5), sharex=True)
    for ax, (name, title) in zip(axes, (("AS", "AS (↓)"), ("ASR", "ASR (↑)")), strict=True):
        mean = np.array([r[name] for r in rows], dtype=float)
        ax.errorbar(x, mean, yerr=[r[f"{name}_ci"] for r in rows], fmt="o-", capsize=4, lw=1, label="over episodes")
        seed = np.array([r.get(f"{name}_seed_ci", np.nan) for r in rows], dtype=float)
        ok = np.isfinite(seed)
        if ok.any():
            ax.errorbar(x[ok], mean[ok], yerr=seed[ok], fmt="none", elinewidth=4, alpha=0.4, color="C1",
                        label="over seeds")
        ax.set_xticks(x, [r["R0"] for r in rows])
        ax.set_xlabel("target return-to-go R_0")
        ax.set_title(title)
        ax.legend(fontsize=7)
    return _save_figure(fig, path)
