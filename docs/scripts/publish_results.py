"""Copy a finished reproduction's tables and figures into ``docs/_static/results/``, where
``docs/results.rst`` shows them:

    python docs/scripts/publish_results.py results/reproduce
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1]
FILES = ("table1.md", "table1.csv", "table2.md", "table2.csv", "return_sweep.md", "return_sweep.csv",
         "return_sweep.png", "correlation.md", "return_vs_steps.png", "tsne_observation.png", "tsne_skill_token.png",
         "barplot_skill_steps.png")


def main(results: str) -> list[Path]:
    root = Path(results)
    if not (root / "table1.md").exists():
        raise SystemExit(f"{root} holds no table1.md: run python -m recipes.reproduce (results_dir={root}) first")
    static = DOCS / "_static" / "results"
    static.mkdir(parents=True, exist_ok=True)
    copied = []
    for name in FILES:
        if (root / name).exists():
            copied.append(Path(shutil.copy(root / name, static / name)))
    return copied


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    for path in main(sys.argv[1]):
        print(path)
