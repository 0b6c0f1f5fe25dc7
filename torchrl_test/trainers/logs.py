"""Logs and progress of an offline training run: TorchRL loggers, what they hold on resume, a
progress bar in batches.

- :func:`make_logger`: a TorchRL logger by name (CSV, TensorBoard, wandb or none);
- :func:`flush_logs` / :func:`truncate_logs`: a logger's files on disk before a checkpoint, and
  what a run resumed from that checkpoint keeps of them;
- :class:`BatchProgress`: the run's progress bar, counting batches, and its last line.

Examples:
    >>> make_logger("none", "logs", "run") is None
    True
"""

from __future__ import annotations

import importlib.util
import pathlib
import time

import torch
from tensordict import TensorDictBase
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger
from torchrl.trainers import Trainer

from torchrl_test._atomic import fsync_tree, write_atomically

__all__ = ["BatchProgress", "LearningRateLog", "flush_logs", "make_logger", "truncate_logs"]


def make_logger(backend: str | None, log_dir: str | pathlib.Path, exp_name: str) -> Logger | None:
    """A TorchRL logger: ``"csv"`` (default, no dependency), ``"tensorboard"``, ``"wandb"`` or ``"none"``.

    Examples:
        >>> make_logger("none", "logs", "run") is None
        True
    """
    backend = (backend or "none").lower()
    if backend == "none":
        return None
    if backend == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    if backend == "tensorboard":
        if importlib.util.find_spec("tensorboard") is None:
            raise ImportError("logger 'tensorboard' needs the tensorboard package: pip install 'torchrl_test[tensorboard]'")
        return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
    if backend == "wandb":
        if importlib.util.find_spec("wandb") is None:
            raise ImportError("logger 'wandb' needs the wandb package: pip install 'torchrl_test[wandb]'")
        from torchrl.record.loggers import WandbLogger

        return WandbLogger(exp_name=exp_name, save_dir=str(log_dir))
    raise ValueError(f"unknown logger backend {backend!r}; choose csv, tensorboard, wandb or none")


def _log_dir(logger: Logger | None) -> pathlib.Path | None:
    """The local directory ``logger`` writes its files to (CSV, TensorBoard); None for another."""
    if isinstance(logger, (CSVLogger, TensorboardLogger)):
        return pathlib.Path(logger.experiment.log_dir)
    return None


def flush_logs(logger: Logger | None) -> None:
    """Write what ``logger`` holds to disk: its pending events flushed (TensorBoard queues them for
    up to two minutes), then the files of a local logger fsynced. :func:`save_checkpoint` calls it
    before writing a checkpoint."""
    if logger is None:
        return
    logger.flush()
    directory = _log_dir(logger)
    if directory is not None and directory.exists():
        fsync_tree(directory)


def truncate_logs(logger: Logger | None, step: int) -> list[pathlib.Path]:
    """Discard what ``logger`` recorded past ``step`` (the Trainer's ``collected_frames`` at a
    checkpoint), so that a run resumed from that checkpoint has one value per step instead of
    repeating the steps a killed run logged after it. What each TorchRL logger does:

    * :class:`~torchrl.record.loggers.CSVLogger`: the rows past ``step`` are removed from every
      ``.csv`` file of the run, each file rewritten atomically; returns the files changed.
    * :class:`~torchrl.record.loggers.TensorboardLogger`: event files are append-only, so the
      logger's writer is replaced by a ``SummaryWriter(purge_step=step + 1)`` on the same
      directory, whose first event tells TensorBoard (and its ``EventAccumulator``) to drop the
      events of every tag at steps past ``step`` that earlier files of the run hold; the files
      themselves are unchanged. Returns ``[]``.
    * :class:`~torchrl.record.loggers.WandbLogger`: nothing is discarded (returns ``[]``). Each
      process starts its own W&B run (unless ``WANDB_RUN_ID`` names one), so a resumed run logs
      into a new W&B run from the checkpoint's next step on, and the killed run's W&B history
      keeps what it logged past the checkpoint (with ``WANDB_RUN_ID``, one W&B run holds those
      steps twice); rewinding a W&B run (``wandb.init(resume_from=...)``) needs the W&B server
      and is not attempted.
    * any other logger (or None): nothing, ``[]``.
    """
    if isinstance(logger, TensorboardLogger):  # it exists, so tensorboard is installed
        from torch.utils.tensorboard import SummaryWriter

        log_dir = logger.experiment.log_dir
        logger.experiment.close()
        logger.experiment = SummaryWriter(log_dir=log_dir, purge_step=int(step) + 1)
        return []
    if not isinstance(logger, CSVLogger):
        return []
    changed = []
    for csv in sorted(pathlib.Path(logger.experiment.log_dir).rglob("*.csv")):
        lines = csv.read_text().splitlines(keepends=True)
        keep = []
        for line in lines:
            head = line.split(",", 1)[0]
            try:
                past = float(head) > step
            except ValueError:
                past = False  # not a step row: kept as it is
            if not past:
                keep.append(line)
        if len(keep) != len(lines):
            text = "".join(keep)
            write_atomically(csv, lambda tmp, text=text: pathlib.Path(tmp).write_text(text))
            changed.append(csv)
    return changed


class LearningRateLog:
    """Log the learning rate and the summed loss after each batch (kept for the progress bar)."""

    def __init__(self, optimizer: torch.optim.Optimizer) -> None:
        self.optimizer = optimizer
        self.last: dict = {}

    def __call__(self, optim_steps: int, average_losses: TensorDictBase | None) -> dict:
        out = {"lr": self.optimizer.param_groups[0]["lr"]}
        if average_losses is not None:
            losses = [v for k, v in average_losses.items() if k.startswith("loss_") and v.ndim == 0]
            out["loss"] = float(sum(losses)) if losses else float("nan")
        self.last = out
        return out


class BatchProgress:
    """A progress bar of a training run in batches (TorchRL's Trainer counts frames): ``i/N``
    batches with the summed loss and the learning rate of the last one; a run restored from a
    checkpoint starts the bar at the batches it has done. At the end it logs one line with the
    run's wall time. :func:`make_offline_trainer` registers one when ``progress_bar=True``.

    Examples:
        >>> import torch
        >>> from torchrl_test.data import window_replay_buffer
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> from torchrl_test.trainers import OfflineBatches
        >>> source = OfflineBatches(window_replay_buffer(synthetic_trajectories(2), 5, 3), num_batches=2)
        >>> progress = BatchProgress(source, desc="train", disable=True)
        >>> for _ in source:
        ...     progress()
        >>> progress.shown, progress.bar.total
        (2, 2)
    """

    def __init__(self, source, desc: str = "train", losses: LearningRateLog | None = None,
                 disable: bool = False) -> None:
        self.source, self.desc, self.losses, self.disable = source, desc, losses, disable
        self.bar, self.start, self.initial, self.shown = None, None, 0, 0

    def register(self, trainer: Trainer) -> None:
        trainer.register_op("post_steps", self)
        trainer.register_op("shutdown", self.close)

    def __call__(self) -> None:
        if self.bar is None:
            from tqdm.auto import tqdm

            self.start, self.initial = time.perf_counter(), self.source.batches_done - 1
            self.shown = self.initial
            self.bar = tqdm(total=self.source.num_batches, initial=self.initial, unit="batch",
                            desc=self.desc, dynamic_ncols=True, mininterval=1.0, disable=self.disable)
        if self.losses is not None and self.losses.last:
            self.bar.set_postfix({k: f"{v:.3g}" for k, v in self.losses.last.items()}, refresh=False)
        self.bar.update(self.source.batches_done - self.shown)
        self.shown = self.source.batches_done

    def close(self) -> None:
        if self.bar is None:
            return
        self.bar.close()
        if not self.disable:
            seconds = time.perf_counter() - self.start
            print(f"{self.desc}: batches {self.initial}-{self.source.batches_done} of {self.source.num_batches} "
                  f"in {seconds:.0f} s", flush=True)
