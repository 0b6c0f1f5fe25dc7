"""Render the docs' picture of a generated furniture family: eight pieces of the report range,
each with its leg held 2 cm above the target hole. Run from the repository root:
``python docs/scripts/render_family.py``."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from render_cell import pose_for_picture  # noqa: E402

from torchrl_test.envs.cell import AssemblyCell  # noqa: E402
from torchrl_test.envs.family import REPORT_SEEDS, sample_furniture  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "_static" / "family.png"


def main(count: int = 8) -> None:
    fig, axes = plt.subplots(2, count // 2, figsize=(3.0 * count // 2, 5.2))
    for ax, seed in zip(axes.flat, REPORT_SEEDS[:count], strict=True):
        spec = sample_furniture(seed)
        cell = AssemblyCell(spec, render_quality="pretty")
        cell.reset(np.random.default_rng(0))
        pose_for_picture(cell)
        frame = cell.render(width=400, height=300)
        ax.imshow(frame[30:270, 40:360])
        ax.set_axis_off()
        ax.set_title(f"seed {seed}: {len(spec.holes)} holes, {spec.leg_profile} leg,\n"
                     f"{spec.thread_turns:.1f} turns, tilt {spec.hole.tilt:.0f}°, slant {spec.leg_slant:.0f}°",
                     fontsize=8)
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
