"""Train one method offline: ``python -m recipes.train [hydra overrides]``.

Reads the dataset (``dataset=...``; collect it first with ``python -m recipes.collect``) and trains
``method`` on it with the reproduction's settings (``recipes/config/training.yaml``) through
:func:`torchrl_test.methods.train_method`, the one training path: context windows from a replay
buffer, the method's frame and standardization as transforms, TorchRL's ``Trainer``. The run ends
with ``${run_dir}/policy.pt`` for :func:`torchrl_test.methods.load_policy` and
``python -m recipes.evaluate``. Configuration: ``recipes/config/train.yaml``.

The command is safe to rerun on the same ``run_dir`` (``${run_dir}/run.json`` records the
configuration of the run there: method, seed, dataset and the training sections): with nothing
there it starts; with a run of the same configuration it resumes from ``checkpoint.pt`` (a larger
``train.num_batches`` extends it), or, if that run is finished (``policy.pt``), says so and does
nothing; with a run of another configuration it refuses (:class:`RunFolderError`, naming the
folder and the differing fields) unless ``overwrite=true``, which deletes that run's files first.

Data-parallel: ``torchrun --nproc_per_node=N -m recipes.train ...`` (gloo on CPU, NCCL on GPU;
``data.batch_size`` is per rank): each rank samples its own shard of windows, gradients are
averaged over the ranks, rank 0 writes the logs and the checkpoints (see docs/scaling.rst).

``furniture_module=my_pieces`` imports a module first (on every rank), so the pieces it
registers can be named in ``eval.furniture``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from recipes.utils import as_dict, load_furniture_modules, log, make_dataset, training_sections
from torchrl_test._atomic import write_json_atomically
from torchrl_test.evaluation import check_furniture, rollout_evaluator
from torchrl_test.methods import train_method
from torchrl_test.modules import resolve_device
from torchrl_test.trainers import make_logger
from torchrl_test.trainers.distributed import init_distributed

RUN_RECORD = "run.json"


class RunFolderError(RuntimeError):
    """``run_dir`` holds a run of another configuration (or files of an unknown run)."""


def run_record(cfg: Mapping) -> dict:
    """What makes two runs the same run: the method, seed, dataset and training sections (not the
    device, logger, progress, evaluation or checkpoint interval)."""
    return json.loads(json.dumps({"method": cfg["method"], "seed": cfg["seed"], "dataset": cfg["dataset"],
                                  **training_sections(cfg)}, sort_keys=True, default=str))


def _flat(d, prefix: str = "") -> dict:
    if not isinstance(d, Mapping):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, Mapping) and v else {f"{prefix}{k}": v})
    return out


def _differing(saved: Mapping, current: Mapping) -> dict:
    a, b = _flat(saved), _flat(current)
    return {k: (a.get(k, "<unset>"), b.get(k, "<unset>")) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def _batches_done(checkpoint: Path) -> int:
    try:
        return int(torch.load(checkpoint, weights_only=True, map_location="cpu")["trainer"]["collector"]["batches_done"])
    except Exception:  # an unreadable checkpoint: the trainer's load_checkpoint reports it by name
        return -1


def plan_run(cfg: Mapping) -> str:
    """What a run of ``cfg`` does with ``cfg["run_dir"]``: ``"fresh"`` (start), ``"resume"`` (from its
    checkpoint) or ``"done"`` (the same run finished there); raises :class:`RunFolderError` for a
    run of another configuration there, unless ``cfg["overwrite"]`` (then its files are deleted
    and the run starts)."""
    run_dir = Path(cfg["run_dir"])
    policy, checkpoint, record = run_dir / "policy.pt", run_dir / "checkpoint.pt", run_dir / RUN_RECORD
    present = [p for p in (policy, checkpoint) if p.exists()]  # a record alone: a run that never checkpointed
    if cfg.get("overwrite"):
        for p in (*present, record):
            p.unlink(missing_ok=True)
        shutil.rmtree(run_dir / "logs", ignore_errors=True)
        if present:
            log(f"overwrite=true: deleted the run in {run_dir}")
        return "fresh"
    if not present:
        return "fresh"  # also a job killed before its first checkpoint
    current = run_record(cfg)
    if not record.exists():
        if checkpoint.exists():
            return "resume"  # a run of an older version: the trainer checks the checkpoint's configuration
        raise RunFolderError(f"{run_dir} holds {policy.name} of a run with no {RUN_RECORD}: its configuration is "
                             f"unknown; choose another run_dir, or pass overwrite=true to replace it")
    try:
        saved = json.loads(record.read_text())
    except (OSError, ValueError) as err:
        raise RunFolderError(f"{record} is not a run record ({err}); pass overwrite=true to replace the run") from err
    differ = _differing(saved, current)
    num_batches = int(current["train"]["num_batches"])
    done = _batches_done(checkpoint) if checkpoint.exists() else None
    if not differ:
        if policy.exists() and (done is None or done >= num_batches):
            return "done"
        return "resume" if checkpoint.exists() else "fresh"
    if set(differ) == {"train.num_batches"} and done is not None and num_batches >= done >= 0:
        return "resume"  # the same run, extended (or shortened to no fewer batches than it has done)
    fields = "; ".join(f"{k}: {a!r} there, {b!r} here" for k, (a, b) in differ.items())
    raise RunFolderError(f"{run_dir} holds a run of another configuration (differs in {sorted(differ)}: {fields}); "
                         f"choose another run_dir, or pass overwrite=true to replace it")


def train(cfg: Mapping) -> Path:
    """Train ``cfg["method"]`` as ``cfg`` says; returns the policy checkpoint's path. Safe to rerun
    (see :func:`plan_run`)."""
    load_furniture_modules(cfg)
    if cfg["eval"]["interval"]:
        check_furniture(cfg["eval"]["furniture"])
    ctx = init_distributed(cfg["distributed"]["backend"], device=cfg["device"])  # a world of one without torchrun
    run_dir = Path(cfg["run_dir"])
    box = [None, None]
    if ctx.is_main:
        try:
            box[0] = plan_run(cfg)
        except RunFolderError as err:
            box[1] = err
    if ctx.enabled:  # rank 0 decides from its files; every rank acts (or raises) alike
        torch.distributed.broadcast_object_list(box, src=0)
    plan, error = box
    if error is not None:
        raise error
    if plan == "done":
        log(f"{run_dir} already holds the finished run of this configuration ({run_dir / 'policy.pt'}): "
            f"nothing to do (overwrite=true trains it again)")
        return run_dir / "policy.pt"
    if ctx.is_main:
        if plan == "fresh":  # rows a killed run logged before its first checkpoint
            shutil.rmtree(run_dir / "logs" / str(cfg["method"]), ignore_errors=True)
        else:
            log(f"resuming the run in {run_dir} from {run_dir / 'checkpoint.pt'}")
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomically(run_dir / RUN_RECORD, run_record(cfg))
    steps, schema = make_dataset(cfg["dataset"], progress=cfg["progress"], collect=False)
    logger = make_logger(cfg["logger"]["backend"] if ctx.is_main else "none", run_dir / "logs", str(cfg["method"]))
    ev = cfg["eval"]
    evaluate = (lambda policy: rollout_evaluator(policy, ev["furniture"], num_episodes=ev["episodes"])) if ev[
        "interval"] else None
    return train_method(cfg["method"], steps, run_dir / "policy.pt", training_sections(cfg), seed=cfg["seed"],
                        dataset_schema=schema, progress=cfg["progress"] and ctx.is_main, logger=logger,
                        log_interval=cfg["logger"]["log_interval"], checkpoint_path=run_dir / "checkpoint.pt",
                        checkpoint_interval=cfg["checkpoint_interval"], resume=plan == "resume",
                        evaluate=evaluate, eval_interval=ev["interval"],
                        device=ctx.device(resolve_device(cfg["device"])), ctx=ctx)


@hydra.main(config_path="config", config_name="train", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        train(as_dict(cfg))
    finally:
        if torch.distributed.is_initialized():  # under torchrun
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
