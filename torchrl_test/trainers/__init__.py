"""Offline training of TEST on :class:`torchrl.trainers.Trainer`.

- :class:`OfflineBatches`: the iterable the Trainer reads in place of a collector;
- :func:`make_offline_trainer`: AdamW + warmup, gradient clipping, logger, progress bar,
  evaluation hook point and checkpoints (:func:`save_checkpoint`, :func:`load_checkpoint`);
"""

from torchrl_test.trainers.offline import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointHook,
    EvaluationHook,
    OfflineBatches,
    WarmupCosine,
    flush_logs,
    load_checkpoint,
    make_logger,
    make_offline_trainer,
    make_optimizer,
    save_checkpoint,
    truncate_logs,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointHook",
    "EvaluationHook",
    "OfflineBatches",
    "WarmupCosine",
    "flush_logs",
    "load_checkpoint",
    "make_logger",
    "make_offline_trainer",
    "make_optimizer",
    "save_checkpoint",
    "truncate_logs",
]
