"""``python -m torchrl_test.viz SOURCE [options]``: one episode as a Rerun recording (``.rrd``).

``SOURCE`` is a dataset directory (:func:`~torchrl_test.data.load_dataset`; ``--episode`` picks
the episode by its ``"episode"`` entry), a policy checkpoint
(:func:`~torchrl_test.methods.load_policy`; ``pretrained:test`` for the one shipped with the
package) or ``heuristic`` (the demonstrator). A policy is rolled out on ``--furniture``'s
initial state ``--episode`` of the seeded list that ``recipes.evaluate`` uses (:func:`~torchrl_test.evaluation.initial_state_list` with
``--state-seed``), seeded as the evaluation seeds that episode; ``--render`` adds the camera's
frames. ``--furniture`` is any registered piece: ``--furniture-module`` imports a module that
registers yours first (a dataset of such a piece records its spec and needs no module). The recording goes to ``--out`` (default ``outputs/viz/<source>_episode<K>.rrd``) and an
existing file is kept unless ``--overwrite``. Every argument is checked before anything is
rolled out or written; a bad one exits with status 2 and a message naming it.

Open the file with Rerun's viewer: ``rerun outputs/viz/<file>.rrd`` (the ``rerun`` command comes
with ``rerun-sdk``) or drop it on https://app.rerun.io.

Examples:
    >>> import tempfile
    >>> from torchrl_test.data import collect_dataset
    >>> root = tempfile.mkdtemp()
    >>> _ = collect_dataset(root + "/demo", num_episodes=1, seed=0, progress=False)
    >>> path = main([root + "/demo", "--out", root + "/demo.rrd", "--no-progress"])
    wrote .../demo.rrd (... steps, success True, ... MB); open it with: rerun .../demo.rrd
    >>> path.name
    'demo.rrd'
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from torchrl_test.data.dataset import DatasetError, read_manifest
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs.furniture import furniture_names
from torchrl_test.envs.rendering import render_frame
from torchrl_test.evaluation import check_furniture, import_furniture_modules, initial_state_list
from torchrl_test.methods import load_policy, read_checkpoint
from torchrl_test.methods.pretrained import PRETRAINED_PREFIX
from torchrl_test.viz.recording import write_recording
from torchrl_test.viz.sources import RecordedEpisode, dataset_episode, policy_episode

__all__ = ["HEURISTIC", "build_parser", "main"]

#: The ``SOURCE`` that rolls out the demonstrator instead of a checkpoint.
HEURISTIC = "heuristic"
#: Options that only a rolled-out policy reads (a dataset's episode is as it was recorded).
_POLICY_OPTIONS = {"furniture": "--furniture", "state_seed": "--state-seed", "seed": "--seed",
                   "vision_noise_cm": "--vision-noise-cm", "max_steps": "--max-steps", "render": "--render",
                   "width": "--width", "height": "--height"}
_POLICY_DEFAULTS = {"furniture": "square_table", "state_seed": 1234, "seed": 0, "vision_noise_cm": 0.0,
                    "max_steps": None, "render": False, "width": 320, "height": 240}


def build_parser() -> argparse.ArgumentParser:
    """The command line's parser (policy options default to ``None``: given or not is known)."""
    parser = argparse.ArgumentParser(prog="python -m torchrl_test.viz", description=__doc__.splitlines()[0],
                                     epilog="Open the file with `rerun FILE.rrd`.")
    parser.add_argument("source", help=f"dataset directory, policy checkpoint (.pt, or {PRETRAINED_PREFIX}<name> for "
                                       f"a shipped one), or {HEURISTIC!r}")
    parser.add_argument("--episode", type=int, default=0,
                        help="dataset: the episode's 'episode' entry; policy: the index of its seeded initial state "
                             "(default 0)")
    parser.add_argument("--out", default=None, help="the .rrd file (default outputs/viz/<source>_episode<K>.rrd)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--verify", action="store_true", help="dataset: recompute its checksums first (reads it all)")
    parser.add_argument("--furniture-module", action="append", default=None, metavar="MODULE",
                        help="import MODULE first (it registers pieces with torchrl_test.envs.register_furniture); "
                             "repeat for several")
    policy = parser.add_argument_group("policy rollouts (a checkpoint or the heuristic)")
    policy.add_argument("--furniture", default=None,
                        help=f"registered furniture to assemble (default {_POLICY_DEFAULTS['furniture']}; "
                             f"registered now: {', '.join(furniture_names())}; --furniture-module adds yours)")
    policy.add_argument("--state-seed", type=int, default=None,
                        help="seed of the initial-state list (default 1234, recipes.evaluate's)")
    policy.add_argument("--seed", type=int, default=None, help="sensor-noise seed (default 0, recipes.evaluate's)")
    policy.add_argument("--vision-noise-cm", type=float, default=None, help="pose-estimate noise, cm (default 0)")
    policy.add_argument("--max-steps", type=int, default=None, help="step budget (default: the env's episode cap)")
    policy.add_argument("--render", action="store_true", default=None,
                        help="log the camera's frames (needs MUJOCO_GL=egl or osmesa)")
    policy.add_argument("--width", type=int, default=None, help="frame width in pixels (default 320)")
    policy.add_argument("--height", type=int, default=None, help="frame height in pixels (default 240)")
    return parser


def _source_kind(parser: argparse.ArgumentParser, source: str) -> str:
    path = Path(source)
    if source.startswith(PRETRAINED_PREFIX):
        try:
            read_checkpoint(source)
        except (FileNotFoundError, KeyError, ValueError) as e:
            parser.error(f"argument source: {e.args[0] if isinstance(e, KeyError) else e}")
        return "checkpoint"
    if not path.exists():
        if source == HEURISTIC:
            return HEURISTIC
        parser.error(f"argument source: {source} does not exist (a dataset directory, a policy checkpoint or "
                     f"{HEURISTIC!r})")
    if path.is_dir():
        try:
            read_manifest(path)
        except (FileNotFoundError, DatasetError) as e:
            parser.error(f"argument source: {source} is a directory but not a dataset: {e}")
        return "dataset"
    try:
        read_checkpoint(path)
    except (FileNotFoundError, ValueError) as e:
        parser.error(f"argument source: {source} is neither a dataset directory nor a policy checkpoint: {e}")
    return "checkpoint"


def _check_options(parser: argparse.ArgumentParser, args: argparse.Namespace, kind: str) -> None:
    if args.episode < 0:
        parser.error(f"argument --episode: must be >= 0, got {args.episode}")
    given = [opt for name, opt in _POLICY_OPTIONS.items() if getattr(args, name) is not None]
    if kind == "dataset":
        if given:
            parser.error(f"argument {given[0]}: only a policy rollout reads it; a dataset's episode is replayed as "
                         "it was recorded (it stores no camera frames)")
        return
    if args.verify:
        parser.error("argument --verify: only a dataset source reads it")
    for name, default in _POLICY_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    try:
        check_furniture(args.furniture)
    except ValueError as e:
        parser.error(f"argument --furniture: {e}")
    for name in ("max_steps", "width", "height"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"argument {_POLICY_OPTIONS[name]}: must be >= 1, got {getattr(args, name)}")
    if args.vision_noise_cm < 0:
        parser.error(f"argument --vision-noise-cm: must be >= 0, got {args.vision_noise_cm}")
    if args.render:
        try:  # before a rollout that would fail at its first frame
            render_frame(FurnitureEnv(args.furniture), width=16, height=16)
        except Exception as e:  # no OpenGL backend: what fails depends on the one MUJOCO_GL names
            parser.error(f"argument --render: the cell cannot be rendered here (MUJOCO_GL="
                         f"{os.environ.get('MUJOCO_GL', '')!r}; try egl or osmesa): {type(e).__name__}: {e}")


def _output(parser: argparse.ArgumentParser, args: argparse.Namespace, kind: str) -> Path:
    if args.out is None:
        name = Path(args.source).name if kind == "dataset" else (
            HEURISTIC if kind == HEURISTIC else Path(args.source).stem.replace(":", "_"))
        if kind != "dataset":
            name += f"_{args.furniture}"
        out = Path("outputs") / "viz" / f"{name}_episode{args.episode}.rrd"
    else:
        out = Path(args.out)
    if out.suffix != ".rrd":
        parser.error(f"argument --out: {out} must end in .rrd (Rerun's recording files)")
    if out.is_dir():
        parser.error(f"argument --out: {out} is a directory")
    if out.exists() and not args.overwrite:
        parser.error(f"argument --out: {out} exists (pass --overwrite to replace it)")
    if out.parent.exists() and not os.access(out.parent, os.W_OK):
        parser.error(f"argument --out: cannot write into {out.parent}")
    return out


def main(argv: list[str] | None = None) -> Path:
    """Command line: write the recording of one episode and print where it went; returns its path."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        import_furniture_modules(args.furniture_module, field="--furniture-module")
    except (ImportError, TypeError, ValueError) as e:
        parser.error(f"argument {e}")
    kind = _source_kind(parser, args.source)
    _check_options(parser, args, kind)
    out = _output(parser, args, kind)
    progress = not args.no_progress
    if kind == "dataset":
        try:
            recorded = dataset_episode(args.source, args.episode, verify=args.verify)
        except IndexError as e:
            parser.error(f"argument --episode: {e}")
        except (FileNotFoundError, DatasetError) as e:
            parser.error(f"argument source: {e}")
        name = f"{Path(args.source).name} episode {args.episode}"
    else:
        recorded = _rollout(parser, args, kind, progress)
        name = f"{Path(args.source).stem} {args.furniture} episode {args.episode}"
    properties = {"source": str(args.source), "episode": args.episode, **recorded.metrics}
    path = write_recording(out, recorded.episode, furniture=recorded.furniture, sim_time=recorded.sim_time,
                           frames=recorded.frames, name=name, properties=properties, progress=progress)
    steps = recorded.episode.shape[0]
    print(f"wrote {path} ({steps} steps, success {bool(recorded.metrics.get('success'))}, "
          f"{path.stat().st_size / 1e6:.1f} MB); open it with: rerun {path}")
    return path


def _rollout(parser: argparse.ArgumentParser, args: argparse.Namespace, kind: str, progress: bool) -> RecordedEpisode:
    if kind == HEURISTIC:
        policy = HeuristicPolicy(args.furniture, seed=args.seed)
    else:
        try:
            policy = load_policy(args.source)
        except (FileNotFoundError, ValueError) as e:
            parser.error(f"argument source: {e}")
    states = initial_state_list(args.furniture, args.episode + 1, args.state_seed)
    noise = args.vision_noise_cm / 100.0 if args.vision_noise_cm else None
    return policy_episode(policy, args.furniture, states, args.episode, seed=args.seed, vision_noise=noise,
                          max_steps=args.max_steps, render=args.render, width=args.width, height=args.height,
                          progress=f"rollout {args.furniture}" if progress else False)
