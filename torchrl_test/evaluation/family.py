"""Results over a family of furniture pieces: a per-piece table, a summary with intervals, a plot.

A zero-shot evaluation (``python -m recipes.zero_shot``) rolls each policy out on every piece of a
generated family (:mod:`torchrl_test.envs.family`); ``episodes[(policy, piece)]`` holds the
per-episode records of :func:`~torchrl_test.evaluation.evaluate_policy`. Generalization is
measured over pieces, so the summary's headline interval is the Student-t interval of the mean
of the per-piece success rates (pieces are the sampled unit); the pooled per-episode interval
sits beside it.

Examples:
    >>> eps = {("a", "p0"): [{"success": 1.0, "steps": 50.0, "return": -60.0}],
    ...        ("a", "p1"): [{"success": 0.0, "steps": 300.0, "return": -400.0}]}
    >>> rows = piece_rows(eps, {"p0": {}, "p1": {}}, ["a"])
    >>> [r["ASR_a"] for r in rows]
    [1.0, 0.0]
    >>> family_summary(eps, ["p0", "p1"], ["a"])["a"]["ASR_pieces"][0]
    0.5
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchrl_test.envs.task import step_cap
from torchrl_test.evaluation.metrics import aggregate, mean_ci, normalized_return

__all__ = ["describe_piece", "piece_rows", "family_summary", "markdown_pieces", "markdown_family_summary",
           "write_piece_csv", "plot_family"]


def describe_piece(spec) -> dict:
    """The columns that tell pieces apart: holes, leg profile, turns, tilt, slant, step cap."""
    return {"holes": len(spec.holes), "layout": spec.description.split(": ")[-1].split(" of")[0]
            if spec.description.startswith("generated") else "custom",
            "leg": spec.leg_profile, "turns": round(spec.thread_turns, 2), "tilt": round(spec.hole.tilt, 1),
            "slant": round(spec.leg_slant, 1), "leg_width_mm": round(spec.leg_width * 1000, 1),
            "cap": step_cap(spec)}


def _reference_return(episodes, reference: str | None, piece: str) -> float | None:
    """The ``reference`` policy's mean return on ``piece`` (AR's normalizer), None without one."""
    eps = episodes.get((reference, piece)) if reference is not None else None
    return float(np.mean([e["return"] for e in eps])) if eps else None


def piece_rows(episodes: Mapping[tuple[str, str], Sequence[Mapping]], pieces: Mapping[str, Mapping],
               policies: Sequence[str], reference: str | None = None) -> list[dict]:
    """One row per piece: its description (``pieces[name]``) and, per policy ``p``, ``ASR_p``,
    ``AS_p``, ``assembled_p``, ``episodes_p`` and (with a ``reference`` policy, AR's normalizer)
    ``AR_p``."""
    rows = []
    for name, description in pieces.items():
        row = {"piece": name, **description}
        ref = _reference_return(episodes, reference, name)
        for policy in policies:
            eps = episodes.get((policy, name))
            if not eps:
                continue
            row[f"episodes_{policy}"] = len(eps)
            row[f"assembled_{policy}"] = int(sum(e["success"] for e in eps))
            row[f"ASR_{policy}"] = float(np.mean([e["success"] for e in eps]))
            row[f"AS_{policy}"] = float(np.mean([e["steps"] for e in eps]))
            if ref is not None:
                row[f"AR_{policy}"] = float(np.mean([normalized_return(e["return"], ref) for e in eps]))
        rows.append(row)
    return rows


def family_summary(episodes: Mapping[tuple[str, str], Sequence[Mapping]], pieces: Sequence[str],
                   policies: Sequence[str], reference: str | None = None, *, worst: int = 3) -> dict:
    """Per policy: ``ASR_pieces`` / ``AS_pieces`` / ``AR_pieces`` (mean over pieces of the per-piece
    means, with the Student-t half-width over pieces), the pooled per-episode ``ASR`` / ``AS`` /
    ``AR`` (with their per-episode intervals), ``pieces``, ``episodes``, ``min_ASR`` and the
    ``worst`` pieces by success."""
    summary = {}
    for policy in policies:
        names = [p for p in pieces if episodes.get((policy, p))]
        if not names:
            continue
        per_piece = {}
        pooled = []
        for p in names:
            eps = list(episodes[(policy, p)])
            ref = _reference_return(episodes, reference, p)
            if ref is not None:
                eps = [{**e, "AR": normalized_return(e["return"], ref)} for e in eps]
            per_piece[p] = aggregate(eps)
            pooled.extend(eps)
        entry = {"pieces": len(names), "episodes": len(pooled)}
        for metric, key in (("ASR", "success"), ("AS", "steps"), ("AR", "AR")):
            if all(key in e for e in pooled):
                entry[f"{metric}_pieces"] = mean_ci([per_piece[p][key][0] for p in names])
                entry[metric] = mean_ci([e[key] for e in pooled])
        rates = {p: per_piece[p]["success"][0] for p in names}
        entry["min_ASR"] = min(rates.values())
        entry["worst"] = sorted(rates, key=lambda p: (rates[p], p))[:worst]
        summary[policy] = entry
    return summary


def _fmt(value, spec: str) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def markdown_pieces(rows: Sequence[Mapping], policies: Sequence[str], labels: Mapping[str, str] | None = None) -> str:
    """The per-piece table: the piece's columns, then assembled/episodes and AS per policy."""
    labels = labels or {}
    head = ["Piece", "Holes", "Leg", "Turns", "Tilt (°)", "Slant (°)", "Cap"]
    head += [f"{labels.get(p, p)} assembled" for p in policies] + [f"{labels.get(p, p)} AS" for p in policies]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["piece"], f"{row['holes']} ({row['layout']})", row["leg"], _fmt(row["turns"], ".2f"),
                 _fmt(row["tilt"], ".1f"), _fmt(row["slant"], ".1f"), str(row["cap"])]
        cells += [f"{row[f'assembled_{p}']}/{row[f'episodes_{p}']}" if f"episodes_{p}" in row else "–" for p in policies]
        cells += [_fmt(row.get(f"AS_{p}"), ".1f") for p in policies]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def markdown_family_summary(summary: Mapping[str, Mapping], labels: Mapping[str, str] | None = None) -> str:
    """The summary: per policy, ASR / AS / AR over pieces (± t-interval over pieces) and pooled
    (± per-episode interval), the worst piece's rate and the worst pieces."""
    labels = labels or {}
    lines = ["| Policy | Pieces | Episodes | ASR over pieces | ASR pooled | AS over pieces | AR over pieces | "
             "Worst piece ASR | Worst pieces |", "|---|---|---|---|---|---|---|---|---|"]
    def cell(s, name, spec):
        return f"{s[name][0]:{spec}} ± {s[name][1]:{spec}}" if name in s else "–"

    for policy, s in summary.items():
        lines.append(f"| {labels.get(policy, policy)} | {s['pieces']} | {s['episodes']} | {cell(s, 'ASR_pieces', '.2f')} | "
                     f"{cell(s, 'ASR', '.2f')} | {cell(s, 'AS_pieces', '.1f')} | {cell(s, 'AR_pieces', '.2f')} | "
                     f"{s['min_ASR']:.2f} | {', '.join(s['worst'])} |")
    return "\n".join(lines) + ("\n\nMeans ± half-widths of 95% Student-t intervals: over pieces (each piece's mean "
                               "counts once) and pooled over episodes. AR is normalized per piece by the "
                               "reference demonstrator's mean return on the same states.\n")


def write_piece_csv(rows: Sequence[Mapping], path: str | Path) -> None:
    """``rows`` as CSV (every column any row has, in first-seen order)."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def plot_family(rows: Sequence[Mapping], policies: Sequence[str], path: str | Path,
                labels: Mapping[str, str] | None = None, title: str = "") -> None:
    """Per-piece success of each policy as grouped bars, pieces sorted by the first policy's rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = labels or {}
    order = sorted(rows, key=lambda r: (-r.get(f"ASR_{policies[0]}", 0.0), r["piece"]))
    x = np.arange(len(order))
    width = 0.8 / len(policies)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(order) + 2), 3.6))
    for k, policy in enumerate(policies):
        ax.bar(x + (k - (len(policies) - 1) / 2) * width, [r.get(f"ASR_{policy}", np.nan) for r in order], width,
               label=labels.get(policy, policy))
    ax.set_xticks(x, [f"{r['piece'].removeprefix('family_')}\n{r['leg'][0]}{r['turns']:.1f}" for r in order],
                  fontsize=7)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("piece (seed; leg s/r and thread turns)")
    ax.legend(fontsize=8, loc="lower left")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
