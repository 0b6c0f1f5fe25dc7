"""Write ``docs/results.rst`` from a finished reproduction folder (tables, figures, timings).

    python docs/scripts/results_page.py results/reproduce "<what was scaled>" "<findings text file>"
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from torchrl_test.evaluation.report import markdown_to_rst

DOCS = Path(__file__).resolve().parents[1]


def main(results: str, scaled: str, notes_file: str | None = None) -> None:
    root = Path(results)
    summary = json.loads((root / "summary.json").read_text())
    static = DOCS / "_static" / "results"
    static.mkdir(parents=True, exist_ok=True)
    for name in ("tsne_skills.png", "barplot_steps_per_skill.png"):
        if (root / name).exists():
            shutil.copy(root / name, static / name)
    for name in ("table1.md", "table1.csv", "table2.md", "table2.csv"):
        if (root / name).exists():
            shutil.copy(root / name, static / name)
    cfg = summary["config"]
    runs = summary["runs"]
    total = sum(r["timings"].get("total_s", 0.0) for r in runs)
    commits = sorted({r["commit"] for r in runs})
    notes = Path(notes_file).read_text() if notes_file else ""
    text = f"""Results in simulation
=====================

The tables and figures below were produced by this project's own run of the reproduction in the
simulated cell (not the paper's real robot), on 2 shared CPU cores, with::

    {scaled}

at commit(s) {", ".join(f"``{c}``" for c in commits)} ({len(runs)} invocation(s) of the resumable
recipe, {total / 60:.0f} minutes in all). Training seeds: {cfg["seeds"]}; {cfg["eval"]["episodes"]} fixed
initial states per furniture (seed {cfg["eval"]["state_seed"]}), the same for every method and seed,
so each cell of Table 1 pools {cfg["eval"]["episodes"] * len(cfg["seeds"])} episodes. Each cell is the
mean ± the half-width of its 95% Student-t confidence interval over those episodes. The heuristic's
mean returns on the same states (the AR reference) were
{", ".join(f"{k}: {v:.2f}" for k, v in summary["references"].items())}.

Metrics: ASR is the success rate; AS the policy steps per episode, a failed episode counted at
the 80-step cap; AR the return normalized by the heuristic's mean return ``R_h`` as
``1 + (R - R_h) / |R_h|`` (the paper's ``R / R_h`` when ``R_h > 0``; higher is better for either
sign, see :mod:`torchrl_test.evaluation.metrics`).

Table 1: square table (in distribution) / stool (zero-shot)
-----------------------------------------------------------

{markdown_to_rst((root / "table1.md").read_text())}
Table 2: TEST under vision noise (square table)
-----------------------------------------------

Gaussian noise of the given standard deviation on the camera's position estimates; "Reward" is
AR against the heuristic without noise.

{markdown_to_rst((root / "table2.md").read_text()) if (root / "table2.md").exists() else "(not run)"}
Figures
-------

.. figure:: _static/results/barplot_steps_per_skill.png
   :width: 90%

   Average policy steps per skill on the square table (the skill each policy announced to the cell).

.. figure:: _static/results/tsne_skills.png
   :width: 70%

   t-SNE of TEST's skill-token embeddings along the heuristic's rollouts (circles: square table,
   triangles: stool) and TEST's own (crosses) on both furniture, coloured by the skill executed.

Evaluation videos (GIF or MP4) are written to ``{cfg["results_dir"]}/videos/``.

{notes}
"""
    (DOCS / "results.rst").write_text(text)


if __name__ == "__main__":
    main(*sys.argv[1:])
