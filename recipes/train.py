"""Train one method offline: ``python -m recipes.train [hydra overrides]``.

Reads the dataset (``dataset=...``; collect it first with ``python -m recipes.collect``) and trains
``method`` on it with the reproduction's settings (``recipes/config/training.yaml``) through
:func:`torchrl_test.methods.train_method`, the one training path: context windows from a replay
buffer, the method's frame and standardization as transforms, TorchRL's ``Trainer``. The run ends
with ``${run_dir}/policy.pt`` for :func:`torchrl_test.methods.load_policy` and
``python -m recipes.evaluate``. ``resume=true`` continues from ``${run_dir}/checkpoint.pt``.
Configuration: ``recipes/config/train.yaml``.

Data-parallel: ``torchrun --nproc_per_node=N -m recipes.train ...`` (gloo on CPU, NCCL on GPU;
``data.batch_size`` is per rank): each rank samples its own shard of windows, gradients are
averaged over the ranks, rank 0 writes the logs and the checkpoints (see docs/scaling.rst).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from recipes.utils import as_dict, make_dataset, training_sections
from torchrl_test.evaluation import rollout_evaluator
from torchrl_test.methods import train_method
from torchrl_test.modules import resolve_device
from torchrl_test.trainers import make_logger
from torchrl_test.trainers.distributed import init_distributed


def train(cfg: Mapping) -> Path:
    """Train ``cfg["method"]`` as ``cfg`` says; returns the policy checkpoint's path."""
    ctx = init_distributed(cfg["distributed"]["backend"], device=cfg["device"])  # a world of one without torchrun
    run_dir = Path(cfg["run_dir"])
    steps, schema = make_dataset(cfg["dataset"], progress=cfg["progress"], collect=False)
    logger = make_logger(cfg["logger"]["backend"] if ctx.is_main else "none", run_dir / "logs", str(cfg["method"]))
    ev = cfg["eval"]
    evaluate = (lambda policy: rollout_evaluator(policy, ev["furniture"], num_episodes=ev["episodes"])) if ev[
        "interval"] else None
    return train_method(cfg["method"], steps, run_dir / "policy.pt", training_sections(cfg), seed=cfg["seed"],
                        dataset_schema=schema, progress=cfg["progress"] and ctx.is_main, logger=logger,
                        log_interval=cfg["logger"]["log_interval"], checkpoint_path=run_dir / "checkpoint.pt",
                        checkpoint_interval=cfg["checkpoint_interval"], resume=cfg["resume"],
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
