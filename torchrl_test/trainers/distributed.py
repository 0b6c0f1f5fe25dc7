"""Data-parallel training under ``torchrun``: process group, gradient averaging, rank roles.

``torchrun --nproc_per_node=N -m recipes.train ...`` starts ``N`` processes that each call
:func:`init_distributed` (``gloo`` on CPU, ``NCCL`` on GPU, from torchrun's ``RANK`` /
``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` environment). Each rank samples its own shard of
context windows (:class:`~torchrl_test.data.ContextWindowSampler` ``num_shards``/``shard``, its
own generator seeded ``seed + rank``), computes the loss on its local batch, and
:class:`DataParallelStepper` averages the gradients over the ranks before clipping and the
optimiser step, so every rank applies the same update as one process on the combined batch.
Rank 0 alone writes logs and checkpoints; a checkpoint holds every rank's sampler and RNG state
(see :func:`~torchrl_test.trainers.save_checkpoint`), so a DDP run resumes exactly.

Why not wrap the loss in :class:`torch.nn.parallel.DistributedDataParallel`: TorchRL losses hold
their networks functionally (``TensorDictParams`` swapped into the module for each call) and the
TEPO ensemble calls its heads through ``vmap``, so DDP's per-parameter autograd hooks fire more
than once per backward ("marked ready twice"); the alternating STM/TEPO mode changes which
parameters get gradients from step to step, which rules out ``static_graph=True``. Averaging the
gradients after ``backward()`` (one flat all-reduce, DDP's own arithmetic: a sum over ranks
divided by the world size, after broadcasting rank 0's initial parameters) does the same with
no constraint on the loss. The cost is that communication does not overlap the backward pass.

Examples:
    >>> ctx = init_distributed()  # a plain process: world of one, nothing initialised
    >>> ctx.rank, ctx.world_size, ctx.is_main, ctx.enabled
    (0, 1, True, False)
"""

from __future__ import annotations

import dataclasses
import datetime
import os
from collections.abc import Iterable

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn
from torchrl.trainers import DefaultOptimizationStepper

__all__ = [
    "DistributedContext",
    "DataParallelStepper",
    "average_gradients",
    "broadcast_module",
    "distributed_context",
    "init_distributed",
]


@dataclasses.dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a data-parallel job.

    Attributes:
        rank: global rank (0 in a plain process).
        world_size: number of processes (1 in a plain process).
        local_rank: rank on this node (selects the GPU).
        backend: ``"gloo"``, ``"nccl"`` or ``None`` (no process group).

    Examples:
        >>> DistributedContext(rank=1, world_size=2, local_rank=1, backend="gloo").is_main
        False
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        """True when gradients must be averaged (a process group of more than one rank)."""
        return self.backend is not None and self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes logs and checkpoints."""
        return self.rank == 0

    def device(self, device: str | torch.device) -> torch.device:
        """``device`` for this rank: ``cuda`` becomes ``cuda:<local_rank>`` in a multi-rank job.

        Examples:
            >>> DistributedContext(rank=3, world_size=4, local_rank=1).device("cuda")
            device(type='cuda', index=1)
        """
        device = torch.device(device)
        if device.type == "cuda" and device.index is None and self.world_size > 1:
            return torch.device("cuda", self.local_rank)
        return device


def distributed_context() -> DistributedContext:
    """The context of the initialised default process group, or a world of one.

    Examples:
        >>> distributed_context().world_size
        1
    """
    if not (dist.is_available() and dist.is_initialized()):
        return DistributedContext()
    return DistributedContext(
        rank=dist.get_rank(),
        world_size=dist.get_world_size(),
        local_rank=int(os.environ.get("LOCAL_RANK", 0)),
        backend=str(dist.get_backend()),
    )


def init_distributed(backend: str = "auto", *, device: str | torch.device | None = None,
                     timeout_s: float = 1800.0) -> DistributedContext:
    """Join the process group described by torchrun's environment, if any.

    Without ``WORLD_SIZE`` (or with ``WORLD_SIZE=1``) nothing is initialised and the context is a
    world of one, so the same script runs with ``python`` and with ``torchrun``. ``backend="auto"``
    picks ``"nccl"`` when ``device`` is (or, for ``None``/``"auto"``, would be) a CUDA device, else
    ``"gloo"``. On CUDA the process's current device is set to ``cuda:<LOCAL_RANK>``. An already
    initialised group is reused.

    Raises:
        ValueError: an unknown backend, or ``"nccl"`` without CUDA.

    Examples:
        >>> init_distributed("gloo").world_size  # not launched by torchrun
        1
    """
    if backend not in ("auto", "gloo", "nccl"):
        raise ValueError(f"distributed backend must be auto, gloo or nccl, got {backend!r}")
    if dist.is_available() and dist.is_initialized():
        return distributed_context()
    world_size = int(os.environ.get("WORLD_SIZE", 1))
    if world_size <= 1:
        return DistributedContext()
    for var in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
        if var not in os.environ:
            raise RuntimeError(f"WORLD_SIZE={world_size} but {var} is not set: launch with torchrun")
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    wants_cuda = torch.cuda.is_available() if device in (None, "auto") else torch.device(device).type == "cuda"
    if backend == "auto":
        backend = "nccl" if wants_cuda else "gloo"
    if backend == "nccl":
        if not torch.cuda.is_available():
            raise ValueError("the nccl backend needs CUDA; use gloo on CPU")
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s))
    return distributed_context()


def broadcast_module(module: nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every rank (as DDP does at construction).

    A no-op without an initialised multi-rank process group.

    Examples:
        >>> broadcast_module(nn.Linear(2, 2))  # world of one: nothing to do
    """
    if not distributed_context().enabled:
        return
    with torch.no_grad():
        for tensor in [*module.parameters(), *module.buffers()]:
            dist.broadcast(tensor.data, src)


def average_gradients(params: Iterable[torch.Tensor]) -> None:
    """Replace every gradient by its mean over the ranks, in two collective calls.

    A parameter without a gradient on every rank keeps ``grad=None`` (the optimiser skips it, as
    in one process); one with a gradient on some ranks only counts zeros for the others. A no-op
    without an initialised multi-rank process group.

    Examples:
        >>> p = nn.Parameter(torch.ones(2)); p.grad = torch.full((2,), 3.0)
        >>> average_gradients([p]); p.grad.tolist()  # world of one: unchanged
        [3.0, 3.0]
    """
    ctx = distributed_context()
    if not ctx.enabled:
        return
    params = [p for p in params if p.requires_grad]
    if not params:
        return
    device = params[0].device
    has_grad = torch.tensor([p.grad is not None for p in params], dtype=torch.int32, device=device)
    dist.all_reduce(has_grad, op=dist.ReduceOp.MAX)
    active = [p for p, flag in zip(params, has_grad.tolist(), strict=True) if flag]
    if not active:
        return
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in active])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= ctx.world_size
    offset = 0
    for p in active:
        n = p.numel()
        grad = flat[offset:offset + n].view_as(p)
        if p.grad is None:
            p.grad = grad.clone()
        else:
            p.grad.copy_(grad)
        offset += n


class DataParallelStepper(DefaultOptimizationStepper):
    """Optimisation step of :class:`torchrl.trainers.Trainer` with gradients averaged over ranks.

    TorchRL's default step (sum of the ``loss_*`` entries, backward, gradient clipping, optimiser
    step) with :func:`average_gradients` between the backward pass and the clipping, so the
    clipped norm and the update are those of the combined batch. Returns detached losses. In a
    world of one it is the default step.

    Examples:
        >>> from torchrl.trainers import OptimizationStepper
        >>> isinstance(DataParallelStepper(), OptimizationStepper)
        True
    """

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        losses_td = trainer.compute_loss(sub_batch)
        if trainer.optimizer is None:
            raise RuntimeError("DataParallelStepper requires the Trainer's optimizer")
        if self.loss_components is None:
            keys = [k for k in losses_td.keys() if k.startswith("loss")]
        else:
            keys = [k for k in losses_td.keys() if k in self.loss_components]
        sum(losses_td[k] for k in keys).backward()
        average_gradients([p for group in trainer.optimizer.param_groups for p in group["params"]])
        gn = self._compute_and_clip_grad_norm(trainer.optimizer, trainer.clip_grad_norm, trainer.clip_norm)
        losses_td["grad_norm"] = torch.tensor(gn)
        trainer.optimizer.step()
        trainer.optimizer.zero_grad()
        return losses_td.detach()
