"""Offline training of TEST on :class:`torchrl.trainers.Trainer`.

- :class:`OfflineBatches`: the iterable the Trainer reads in place of a collector;
- :func:`make_offline_trainer`: AdamW + warmup, gradient clipping, logger, progress bar,
  evaluation hook point and checkpoints (:func:`save_checkpoint`, :func:`load_checkpoint`);
- :mod:`~torchrl_test.trainers.logs`: loggers (:func:`make_logger`), what they keep on resume
  (:func:`flush_logs`, :func:`truncate_logs`) and the progress bar in batches
  (:class:`BatchProgress`);
"""

from torchrl_test.trainers.logs import (
    BatchProgress,
    LearningRateLog,
    flush_logs,
    make_logger,
    truncate_logs,
)
from torchrl_test.trainers.offline import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointHook,
    EvaluationHook,
    OfflineBatches,
    WarmupCosine,
    load_checkpoint,
    make_offline_trainer,
    make_optimizer,
    save_checkpoint,
)

__all__ = [
    "BatchProgress",
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointHook",
    "EvaluationHook",
    "LearningRateLog",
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
