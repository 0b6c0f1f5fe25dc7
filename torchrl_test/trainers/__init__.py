"""Offline training of TEST on :class:`torchrl.trainers.Trainer`.

- :class:`ContextWindows`: left-padded ``[B, H]`` windows from an in-memory flat dataset;
- :class:`OfflineBatches`: the iterable the Trainer reads in place of a collector;
- :func:`make_offline_trainer`: AdamW + warmup, gradient clipping, logger, progress bar,
  evaluation hook point and checkpoints (:func:`save_checkpoint`, :func:`load_checkpoint`);
- :class:`WeightAveragingHook`: an exponential moving average of the weights.
"""

from torchrl_test.trainers.offline import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointHook,
    EvaluationHook,
    OfflineBatches,
    WarmupCosine,
    WeightAveragingHook,
    load_checkpoint,
    make_logger,
    make_offline_trainer,
    make_optimizer,
    save_checkpoint,
)
from torchrl_test.trainers.windows import ContextWindows

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointHook",
    "ContextWindows",
    "EvaluationHook",
    "OfflineBatches",
    "WarmupCosine",
    "WeightAveragingHook",
    "load_checkpoint",
    "make_logger",
    "make_offline_trainer",
    "make_optimizer",
    "save_checkpoint",
]
