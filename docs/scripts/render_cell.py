"""Render the docs' pictures of the cell: each furniture with each embodiment, leg in the gripper
above the hole. Run from the repository root: ``python docs/scripts/render_cell.py`` (the tables'
pieces); ``--furniture NAME ...`` renders other registered pieces, ``--furniture-module my_pieces``
imports a module that registers yours first."""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from torchrl_test.envs.cell import AssemblyCell
from torchrl_test.envs.geometry import quat_rotate
from torchrl_test.envs.scene import grasp_candidates
from torchrl_test.evaluation import TABLE_FURNITURE, check_furniture, import_furniture_modules

OUT = Path(__file__).resolve().parents[1] / "_static"


def pose_for_picture(cell: AssemblyCell) -> None:
    """Pick the leg and hold it 2 cm above its hole."""
    grasp, candidates = grasp_candidates(cell.spec, cell.body_pose(cell.leg_body))
    quat = min(candidates, key=lambda q: abs(cell.driver.twist_of(q)))
    for target, grip in ((grasp + [0, 0, 0.06], -1.0), (grasp, -1.0), (grasp, 0.3), (grasp + [0, 0, 0.06], 0.3)):
        cell.move(target, quat, grip)
    hole_pos, hole_quat = cell.hole_pose
    tip = cell.data.xpos[cell.leg_body]
    cell.move(hole_pos + quat_rotate(hole_quat, [0, 0, 0.02]) + (cell.tcp_pos - tip), cell.tcp_quat, 0.3)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--furniture", nargs="+", default=list(TABLE_FURNITURE), metavar="NAME",
                        help="registered pieces to render (default: the tables', %(default)s)")
    parser.add_argument("--furniture-module", action="append", default=None, metavar="MODULE",
                        help="import MODULE first (it registers pieces with torchrl_test.envs.register_furniture)")
    args = parser.parse_args(argv)
    try:
        import_furniture_modules(args.furniture_module, field="--furniture-module")
        for furniture in args.furniture:
            check_furniture(furniture)
    except (ImportError, TypeError, ValueError) as e:
        parser.error(str(e))
    OUT.mkdir(parents=True, exist_ok=True)
    for furniture in args.furniture:
        for embodiment in ("floating", "jaco"):
            cell = AssemblyCell(furniture, embodiment, render_quality="pretty")
            cell.reset(np.random.default_rng(0))
            pose_for_picture(cell)
            frame = cell.render(width=480, height=360)
            path = OUT / f"cell_{furniture}_{embodiment}.png"
            iio.imwrite(path, frame)
            print("wrote", path)


if __name__ == "__main__":
    main()
