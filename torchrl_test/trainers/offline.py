"""Offline training on :class:`torchrl.trainers.Trainer`: buffer batches instead of a collector.

:class:`OfflineBatches` is the small iterable the Trainer iterates in place of a data collector;
:func:`make_offline_trainer` assembles a Trainer with AdamW, linear warmup (then cosine decay),
gradient clipping, a logger, a progress bar in batches (:mod:`~torchrl_test.trainers.logs`), an
evaluation hook point and checkpoints (:func:`save_checkpoint` / :func:`load_checkpoint`,
loadable with ``weights_only=True``).

Examples:
    >>> import torch
    >>> from torchrl_test.trainers.offline import WarmupCosine
    >>> schedule = WarmupCosine(warmup_steps=10, total_steps=100, min_ratio=0.1)
    >>> [round(schedule(s), 2) for s in (0, 9, 10, 100)]
    [0.1, 1.0, 1.0, 0.1]
"""

from __future__ import annotations

import json
import math
import pathlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.record.loggers import Logger
from torchrl.trainers import DefaultOptimizationStepper, LRSchedulerHook, Trainer

from torchrl_test._atomic import save_torch_atomically
from torchrl_test.trainers.distributed import (
    DataParallelStepper,
    broadcast_module,
    distributed_context,
)
from torchrl_test.trainers.logs import BatchProgress, LearningRateLog, flush_logs

__all__ = [
    "AUTO_COMPILE_MIN_BATCHES",
    "CHECKPOINT_FORMAT",
    "COMPILE_CHOICES",
    "CheckpointError",
    "CheckpointHook",
    "EvaluationHook",
    "OfflineBatches",
    "WarmupCosine",
    "compile_loss",
    "load_checkpoint",
    "make_offline_trainer",
    "make_optimizer",
    "resolve_compile",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "torchrl_test.trainer_checkpoint"
CHECKPOINT_VERSION = 1


class OfflineBatches:
    """Iterable of ``num_batches`` batches sampled from an offline buffer, for ``Trainer(collector=...)``.

    Args:
        buffer: anything with ``sample()`` returning a batch (a TorchRL replay buffer, e.g. of
            context windows: :func:`~torchrl_test.data.window_replay_buffer`). If it has
            ``set_rng``, it samples from this object's generator, whose state is checkpointed.
        num_batches: batches in a full run.

    Keyword Args:
        seed: seed of the sampling generator (the Trainer's ``seed`` re-seeds it).
        device: where batches are sent.

    Iterating yields the batches not yet consumed, so a Trainer restored from a checkpoint
    continues where the run stopped.

    Examples:
        >>> import torch
        >>> from torchrl_test.data import window_replay_buffer
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> source = OfflineBatches(window_replay_buffer(synthetic_trajectories(2), 5, 3), num_batches=2)
        >>> [b.batch_size for b in source]
        [torch.Size([3, 5]), torch.Size([3, 5])]
    """

    init_random_frames = 0

    def __init__(
        self,
        buffer,
        num_batches: int,
        *,
        seed: int = 0,
        device: str | torch.device | None = None,
    ) -> None:
        if not callable(getattr(buffer, "sample", None)):
            raise TypeError(f"OfflineBatches needs a buffer with sample(), got {type(buffer).__name__}")
        self.buffer = buffer
        self.num_batches = int(num_batches)
        self.device = device
        self.generator = torch.Generator()
        self.generator.manual_seed(seed)
        if callable(getattr(buffer, "set_rng", None)):
            buffer.set_rng(self.generator)
        self.batches_done = 0

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[TensorDictBase]:
        while self.batches_done < self.num_batches:
            batch = self.buffer.sample()
            if self.device is not None:
                batch = batch.to(self.device)
            self.batches_done += 1
            yield batch

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Re-seed the sampling generator (called by ``Trainer(seed=...)``)."""
        self.generator.manual_seed(seed)
        return seed

    def state_dict(self) -> dict[str, Any]:
        return {"batches_done": self.batches_done, "generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.batches_done = int(state_dict["batches_done"])
        self.generator.set_state(state_dict["generator"])

    def shutdown(self) -> None:
        """Nothing to release (the Trainer calls this at the end of training)."""


class WarmupCosine:
    """Learning-rate factor: linear warmup to 1 over ``warmup_steps``, then cosine decay to ``min_ratio``.

    With ``total_steps=None`` the factor stays at 1 after warmup. Warmup starts at
    ``1 / warmup_steps``. A plain object (not a closure) so the scheduler's state is saved.

    Examples:
        >>> WarmupCosine(warmup_steps=0)(5)
        1.0
    """

    def __init__(self, warmup_steps: int = 0, total_steps: int | None = None, min_ratio: float = 0.0) -> None:
        self.warmup_steps = int(warmup_steps)
        self.total_steps = None if total_steps is None else int(total_steps)
        self.min_ratio = float(min_ratio)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        if self.total_steps is None or self.total_steps <= self.warmup_steps:
            return 1.0
        progress = min(1.0, (step - self.warmup_steps) / (self.total_steps - self.warmup_steps))
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_optimizer(module: nn.Module, lr: float = 3e-4, weight_decay: float = 0.1, betas=(0.9, 0.95)) -> torch.optim.AdamW:
    """AdamW over ``module``'s parameters; weight decay only on matrices (not biases, norms, scalars).

    Examples:
        >>> opt = make_optimizer(torch.nn.Linear(3, 2), lr=1e-3)
        >>> [len(g["params"]) for g in opt.param_groups]
        [1, 1]
    """
    decay, no_decay = [], []
    for param in module.parameters():
        if param.requires_grad:
            (decay if param.ndim >= 2 else no_decay).append(param)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=lr, betas=tuple(betas))


class CheckpointError(RuntimeError):
    """A file that is not a torchrl_test checkpoint, or one written for another configuration.

    Examples:
        >>> issubclass(CheckpointError, RuntimeError)
        True
    """


def _canonical(config: Mapping | None) -> str:
    return json.dumps(config or {}, sort_keys=True, default=str)


def save_checkpoint(trainer: Trainer, path: str | pathlib.Path, config: Mapping | None = None) -> pathlib.Path:
    """Write the trainer's state (loss module, optimizer, scheduler, sampler, counters) and RNG state.

    ``config`` (a JSON-serialisable mapping, e.g. the model and loss configuration) is stored so
    :func:`load_checkpoint` can refuse a checkpoint of another configuration. The file is written
    atomically and loads with ``torch.load(path, weights_only=True)``, after the trainer's logger
    is flushed and its local files (CSV, TensorBoard) are on disk: every row logged up to the
    checkpoint survives whatever kills the run after it.

    In a multi-rank job (:mod:`torchrl_test.trainers.distributed`) every rank must call it at the
    same point: the ranks' sampler and RNG states are gathered to rank 0, which alone writes the
    file (``"ranks"``: one entry per rank; ``"trainer"`` is rank 0's state, a plain checkpoint).
    """
    path = pathlib.Path(path)
    ctx = distributed_context()
    rng = _rng_state()
    ranks = None
    if ctx.enabled:
        ranks = [None] * ctx.world_size
        torch.distributed.all_gather_object(ranks, {"collector": trainer.collector.state_dict(), "rng": rng})
    if ctx.is_main:
        flush_logs(getattr(trainer, "logger", None))
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": _canonical(config),
            "trainer": trainer.state_dict(),
            "rng": rng,
        }
        if ranks is not None:
            payload["ranks"] = ranks
        save_torch_atomically(path, payload)
    if ctx.enabled:
        torch.distributed.barrier()  # the file exists for every rank once this returns
    return path


def _rng_state() -> dict:
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def _read_checkpoint(path: pathlib.Path, config: Mapping | None) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # torch raises several types for a non-checkpoint file
        raise CheckpointError(f"{path} is not a torchrl_test checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a torchrl_test checkpoint (no {CHECKPOINT_FORMAT!r} header)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')}, expected {CHECKPOINT_VERSION}")
    saved, current = json.loads(payload["config"]), json.loads(_canonical(config))
    if saved != current:
        differ = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
        raise CheckpointError(
            f"{path} was saved with another configuration (differs in {differ}): saved {saved}, current {current}"
        )
    return payload


def load_checkpoint(trainer: Trainer, path: str | pathlib.Path, config: Mapping | None = None) -> dict:
    """Restore a :func:`save_checkpoint` file into ``trainer`` (and the global RNG); returns the payload.

    In a multi-rank job every rank calls it: rank 0 reads the file (no shared filesystem needed)
    and sends it to the others, and each rank restores its own sampler and RNG state. A checkpoint
    of an ``N``-rank run resumes with ``N`` ranks, or in one process (as rank 0).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a torchrl_test checkpoint, saved with a different ``config``, or by
            a job with another number of ranks.
    """
    path = pathlib.Path(path)
    ctx = distributed_context()
    if not ctx.enabled:
        payload = _read_checkpoint(path, config)
    else:  # rank 0 reads; every rank raises the same error if it cannot
        box = [None, None]
        if ctx.is_main:
            try:
                box[0] = _read_checkpoint(path, config)
            except (FileNotFoundError, CheckpointError) as err:
                box[1] = err
        torch.distributed.broadcast_object_list(box, src=0)
        payload, error = box
        if error is not None:
            raise error
    ranks = payload.get("ranks")
    saved_world = 1 if ranks is None else len(ranks)
    if ctx.world_size > 1 and saved_world != ctx.world_size:
        raise CheckpointError(
            f"{path} was saved by a {saved_world}-rank job; resume it with {saved_world} ranks "
            f"(this job has {ctx.world_size})"
        )
    try:
        trainer.load_state_dict(payload["trainer"])
        if ctx.world_size > 1:
            trainer.collector.load_state_dict(ranks[ctx.rank]["collector"])
    except (KeyError, RuntimeError, ValueError) as err:
        raise CheckpointError(f"{path} does not match this trainer: {err}") from err
    rng = ranks[ctx.rank]["rng"] if ctx.world_size > 1 else payload["rng"]
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return payload


class CheckpointHook:
    """Save a checkpoint every ``interval`` batches (``0``: only at the end) and when training ends.

    It runs as the batch's last logging hook (``post_steps_log``, after an :class:`EvaluationHook`
    registered before it): the checkpoint of a batch follows every row that batch logs, so a run
    killed after it and resumed from it has lost no row.

    Examples:
        >>> CheckpointHook("ckpt.pt", interval=10).interval
        10
    """

    def __init__(self, path: str | pathlib.Path, interval: int = 0, config: Mapping | None = None) -> None:
        self.path = pathlib.Path(path)
        self.interval = int(interval)
        self.config = config
        self.trainer: Trainer | None = None
        self.batches = 0

    def __call__(self, batch: TensorDictBase | None = None) -> None:
        self.batches += 1
        if self.interval and self.batches % self.interval == 0:
            self.save()

    def save(self) -> None:
        save_checkpoint(self.trainer, self.path, self.config)

    def state_dict(self) -> dict[str, Any]:
        return {"batches": self.batches}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.batches = int(state_dict["batches"])

    def register(self, trainer: Trainer, name: str = "checkpoint") -> None:
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_op("shutdown", self.save)
        trainer.register_module(name, self)


class EvaluationHook:
    """Periodic evaluation: every ``interval`` batches, log ``evaluate()``'s metrics under ``eval/``.

    ``evaluate`` is any zero-argument callable returning a mapping of scalars (the evaluation
    issue plugs its rollouts in here). It runs without gradients, in evaluation mode of
    ``module`` when given, and inside :func:`torch.random.fork_rng`, so evaluating does not change
    the training curve.

    Examples:
        >>> EvaluationHook(lambda: {"success": 1.0}, interval=5).interval
        5
    """

    def __init__(self, evaluate: Callable[[], Mapping[str, float]], interval: int, module: nn.Module | None = None) -> None:
        if interval < 1:
            raise ValueError(f"interval must be >= 1, got {interval}")
        self.evaluate = evaluate
        self.interval = int(interval)
        self.module = module
        self.batches = 0

    def __call__(self, batch: TensorDictBase | None = None) -> dict[str, float] | None:
        self.batches += 1
        if self.batches % self.interval:
            return None
        was_training = self.module.training if self.module is not None else None
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            if self.module is not None:
                self.module.eval()
            try:
                metrics = self.evaluate()
            finally:
                if self.module is not None:
                    self.module.train(was_training)
        return {f"eval/{k}": float(v) for k, v in metrics.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"batches": self.batches}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.batches = int(state_dict["batches"])

    def register(self, trainer: Trainer, name: str = "evaluation") -> None:
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)


#: ``compile="auto"`` compiles the loss on a device type listed here for runs of at least this
#: many batches, the compile time then being paid back (:func:`resolve_compile`); on another
#: device type it stays eager. See docs/scaling.rst for the measurements behind the numbers.
AUTO_COMPILE_MIN_BATCHES: dict[str, int] = {}
#: The values of ``train.compile``.
COMPILE_CHOICES = ("auto", True, False)


def resolve_compile(setting: bool | str, *, num_batches: int, device: str | torch.device | None = None,
                    ddp: bool = False) -> bool:
    """Whether a training run compiles its loss: ``True`` / ``False`` as given, ``"auto"`` when
    the run is long enough on its device type to pay back the compile
    (:data:`AUTO_COMPILE_MIN_BATCHES`) and is not data-parallel.

    Examples:
        >>> resolve_compile("auto", num_batches=6000, device="cpu"), resolve_compile(True, num_batches=10)
        (False, True)
    """
    if isinstance(setting, str) and setting == "auto":
        minimum = AUTO_COMPILE_MIN_BATCHES.get(torch.device(device or "cpu").type)
        return not ddp and minimum is not None and num_batches >= minimum
    if not isinstance(setting, bool):
        raise ValueError(f"train.compile must be one of {list(COMPILE_CHOICES)}, got {setting!r}")
    if setting and ddp:
        raise ValueError("train.compile=true is not supported under data-parallel training (torchrun): "
                         "set train.compile=false or auto")
    return setting


def compile_loss(loss_module: nn.Module) -> Callable[[TensorDictBase], TensorDictBase]:
    """``torch.compile`` of ``loss_module``'s forward for training steps: fixed shapes (one graph
    per batch shape), dropout drawn by the eager random generator (inductor's
    ``fallback_random``, which is also faster on CPU than its own generator). The module itself
    stays eager: checkpoints hold its state as without compiling. Its data-dependent input
    checks do not run inside the graph; call ``loss_module.validate(batch)`` before each call
    (:class:`~torchrl_test.objectives.common.SequenceLossBase.validate`), as the trainer does."""
    return torch.compile(loss_module, dynamic=False, options={"fallback_random": True})


class _DetachedStepper(DefaultOptimizationStepper):
    """TorchRL's default step (sum of ``loss_*``, backward, clip, step), returning detached values.

    With ``compiled`` (:func:`compile_loss` of the trainer's loss), the losses come from the
    compiled forward, after the loss's eager :meth:`validate` checks of the batch."""

    def __init__(self, compiled: Callable[[TensorDictBase], TensorDictBase] | None = None) -> None:
        super().__init__()
        self.compiled = compiled

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        if self.compiled is None:
            return super().step(trainer, sub_batch).detach()
        validate = getattr(trainer.loss_module, "validate", None)
        if validate is not None:
            validate(sub_batch)
        losses_td = self.compiled(sub_batch)
        sum(item for key, item in losses_td.items() if key.startswith("loss")).backward()
        gn = self._compute_and_clip_grad_norm(trainer.optimizer, trainer.clip_grad_norm, trainer.clip_norm)
        losses_td["grad_norm"] = torch.tensor(gn)
        trainer.optimizer.step()
        trainer.optimizer.zero_grad()
        return losses_td.detach()


def make_offline_trainer(
    loss_module: nn.Module,
    buffer,
    *,
    num_batches: int,
    frames_per_batch: int | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    lr: float = 3e-4,
    weight_decay: float = 0.1,
    betas=(0.9, 0.95),
    warmup_steps: int = 100,
    min_lr_ratio: float = 0.1,
    clip_norm: float | None = 1.0,
    optim_steps_per_batch: int = 1,
    logger: Logger | None = None,
    log_interval: int = 1,
    progress_bar: bool = True,
    seed: int = 0,
    device: str | torch.device | None = None,
    checkpoint_path: str | pathlib.Path | None = None,
    checkpoint_interval: int = 0,
    config: Mapping | None = None,
    evaluate: Callable[[], Mapping[str, float]] | None = None,
    eval_interval: int = 0,
    eval_module: nn.Module | None = None,
    ddp: bool | None = None,
    compile: bool = False,
) -> Trainer:
    """A :class:`torchrl.trainers.Trainer` that trains ``loss_module`` on ``num_batches`` buffer batches.

    Each batch gets ``optim_steps_per_batch`` optimiser steps (2 for
    ``TESTLoss(mode="alternating")``: an STM then a TEPO step, as Algorithm 1). The learning rate
    follows :class:`WarmupCosine` over all optimiser steps. ``frames_per_batch`` (what the Trainer
    counts per batch, and its checkpoints record; default ``buffer.batch_size``, the steps of a
    batch) scales ``log_interval`` (in batches); the progress bar counts batches
    (:class:`BatchProgress`). Resume with :func:`load_checkpoint` before ``train()``.

    Data-parallel training (``ddp=True``, or ``None``: when a multi-rank process group is
    initialised, see :func:`~torchrl_test.trainers.distributed.init_distributed`): rank 0's
    parameters are broadcast, each rank's sampling generator and torch RNG are seeded
    ``seed + rank`` (give each rank its own shard of windows too, e.g. ``ContextWindowSampler(...,
    num_shards=world_size, shard=rank)``), gradients are averaged over the ranks before clipping
    (:class:`~torchrl_test.trainers.distributed.DataParallelStepper`), and only rank 0 logs (its
    local batch's losses), evaluates, shows progress and writes checkpoints. ``num_batches``
    counts optimiser steps; a step consumes ``world_size`` local batches.

    ``compile=True`` computes the losses with :func:`compile_loss` (the batch checked eagerly
    first); the first steps then pay the compile (:func:`resolve_compile` decides ``"auto"``). A
    compiled run gives the eager run's losses to float tolerance, not its bits.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_test.data import window_replay_buffer
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> from torchrl_test.envs.observations import PROPRIO_DIM
        >>> from torchrl_test.objectives import STMLoss
        >>> net = TensorDictModule(torch.nn.Linear(PROPRIO_DIM, 5), in_keys=[("observation", "proprio")],
        ...                        out_keys=["skill_logits"])
        >>> buffer = window_replay_buffer(synthetic_trajectories(2), context_length=4, batch_size=8)
        >>> trainer = make_offline_trainer(STMLoss(net), buffer, num_batches=3, progress_bar=False, warmup_steps=1)
        >>> trainer.train()
        >>> trainer.collector.batches_done
        3
    """
    if frames_per_batch is None:
        try:
            frames_per_batch = int(buffer.batch_size)
        except (AttributeError, TypeError) as err:
            raise ValueError("pass frames_per_batch: it cannot be read from the buffer") from err
    ctx = distributed_context()
    if ddp is None:
        ddp = ctx.enabled
    if ddp and not ctx.enabled:
        raise RuntimeError("ddp=True needs an initialised multi-rank process group (launch with torchrun)")
    if compile and ddp:
        raise ValueError("compile=True is not supported with data-parallel training")
    stepper = _DetachedStepper(compile_loss(loss_module) if compile else None)
    if ddp:
        seed = seed + ctx.rank
        broadcast_module(loss_module)
        stepper = DataParallelStepper()
        if not ctx.is_main:
            logger, progress_bar = None, False
    source = OfflineBatches(buffer, num_batches, seed=seed, device=device)
    if optimizer is None:
        optimizer = make_optimizer(loss_module, lr=lr, weight_decay=weight_decay, betas=betas)
    trainer = Trainer(
        collector=source,
        total_frames=num_batches * frames_per_batch,
        frame_skip=1,
        optim_steps_per_batch=optim_steps_per_batch,
        loss_module=loss_module,
        optimizer=optimizer,
        optimization_stepper=stepper,
        logger=logger,
        clip_grad_norm=True,
        clip_norm=clip_norm,
        progress_bar=False,  # the Trainer's own bar counts frames: BatchProgress counts batches
        seed=seed,
        log_interval=max(0, log_interval * frames_per_batch - 1),
    )
    schedule = WarmupCosine(warmup_steps, num_batches * optim_steps_per_batch, min_lr_ratio)
    LRSchedulerHook(torch.optim.lr_scheduler.LambdaLR(optimizer, schedule), interval="optim").register(trainer)
    losses = LearningRateLog(optimizer)
    trainer.register_op("post_optim_complete_log", losses)
    if progress_bar:
        BatchProgress(source, losses=losses).register(trainer)
    if evaluate is not None and eval_interval and (not ddp or ctx.is_main):  # rank 0 evaluates and logs
        EvaluationHook(evaluate, eval_interval, module=eval_module).register(trainer)
    if checkpoint_path is not None:
        CheckpointHook(checkpoint_path, checkpoint_interval, config).register(trainer)
    return trainer
