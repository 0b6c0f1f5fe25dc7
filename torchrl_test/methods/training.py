"""The one training path of every learned method: :func:`train_method`.

The dataset's steps go into a :class:`~torchrl.data.TensorDictReplayBuffer` sampled as
``[B, H]`` context windows by :class:`~torchrl_test.data.ContextWindowSampler` (windows stay
within an episode, left-padded, the padding masked), each sample passing through the method's
transforms (optionally :class:`~torchrl_test.transforms.HindsightRelabel`, then
:func:`~torchrl_test.methods.data_transform`); the network and its loss train on TorchRL's
:class:`~torchrl.trainers.Trainer` (:func:`~torchrl_test.trainers.make_offline_trainer`), and
the run ends with a policy checkpoint for :func:`~torchrl_test.methods.load_policy`. The
single-method recipe (``recipes/train.py``) and the reproduction (``recipes/reproduce.py``)
both call it with the sections of ``recipes/config/training.yaml``.

Examples:
    >>> import tempfile
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> config = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2},
    ...           "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2}}}
    >>> path = train_method("test", synthetic_trajectories(4, seed=0), tempfile.mkdtemp() + "/test.pt", config)
    >>> path.name
    'test.pt'
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer, TensorDictReplayBuffer
from torchrl.record.loggers import Logger

from torchrl_test.data.samplers import window_replay_buffer
from torchrl_test.methods.checkpoint import make_policy, write_policy_checkpoint
from torchrl_test.methods.preprocessing import check_preprocess, data_transform
from torchrl_test.methods.registry import MethodSpec, get_method
from torchrl_test.modules import HierarchicalPolicy
from torchrl_test.trainers import load_checkpoint, make_offline_trainer, truncate_logs
from torchrl_test.trainers.distributed import DistributedContext
from torchrl_test.transforms import HindsightRelabel

__all__ = ["CONFIG_SECTIONS", "check_config", "target_return_of", "train_method", "window_buffer"]

#: The sections of a training configuration and their defaults where one is optional.
CONFIG_SECTIONS = {
    "data": {"context_length": 10, "batch_size": 32, "relabel": None, "relabel_ratio": 0.8},
    "preprocess": {},
    "loss": {},
    "optim": {},
    "train": {"num_batches": 1000},
    "policy": {"target_quantile": 0.9},
    "models": {},
}
_OPTIM_FIELDS = ("lr", "weight_decay", "betas", "warmup_steps", "min_lr_ratio", "clip_norm")


def target_return_of(steps: TensorDictBase, quantile: float = 0.9) -> float:
    """The ``quantile`` of the dataset's episode returns (reward-to-go at each episode's first step)."""
    first = steps.get("timestep").reshape(-1) == 0
    returns = steps.get("return_to_go").reshape(-1)[first]
    if returns.numel() == 0:
        raise ValueError("the steps hold no episode start (timestep 0)")
    return float(torch.quantile(returns.float(), quantile))


def check_config(config: Mapping) -> dict:
    """The sections of the training configuration ``config`` with their defaults
    (:data:`CONFIG_SECTIONS`); a ``KeyError`` or ``ValueError`` naming the field of a bad one,
    before any data is read or any network built (a reproduction checks it before collecting)."""
    cfg = _sections(config)
    check_preprocess(cfg["preprocess"])
    return cfg


def _sections(config: Mapping) -> dict:
    unknown = set(config) - set(CONFIG_SECTIONS)
    if unknown:
        raise KeyError(f"unknown training config sections {sorted(unknown)}; known: {list(CONFIG_SECTIONS)}")
    out = {}
    for name, defaults in CONFIG_SECTIONS.items():
        section = dict(config.get(name) or {})
        out[name] = {**defaults, **section}
    unknown = set(out["optim"]) - set(_OPTIM_FIELDS)
    if unknown:
        raise KeyError(f"unknown optim fields {sorted(unknown)}; known: {list(_OPTIM_FIELDS)}")
    for field in ("context_length", "batch_size"):
        value = out["data"][field]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"data.{field} must be a positive integer, got {value!r}")
    num_batches = out["train"]["num_batches"]
    if isinstance(num_batches, bool) or not isinstance(num_batches, int) or num_batches < 1:
        raise ValueError(f"train.num_batches must be a positive integer, got {num_batches!r}")
    return out


def window_buffer(steps: TensorDictBase, transform, data: Mapping, *, seed: int = 0,
                  ctx: DistributedContext | None = None) -> TensorDictReplayBuffer:
    """``steps`` as a replay buffer of ``[data.batch_size, data.context_length]`` windows within
    episodes, each sample passing through ``transform`` (after hindsight relabeling with
    ``data.relabel``: one relabeled goal per skill segment). Under data-parallel training each
    rank samples the window ends of its own shard."""
    ctx = ctx or DistributedContext()
    buffer = window_replay_buffer(steps, int(data["context_length"]), int(data["batch_size"]),
                                  num_shards=ctx.world_size, shard=ctx.rank)
    if data.get("relabel") is not None:
        buffer.append_transform(HindsightRelabel(data["relabel"], data["relabel_ratio"], seed=seed + ctx.rank,
                                                 relabeled_key="relabeled"))
    buffer.append_transform(transform)
    return buffer


def train_method(method: str | MethodSpec, steps: TensorDictBase | ReplayBuffer, path: str | Path,
                 config: Mapping, *, seed: int = 0, dataset_schema: int | None = None, progress: bool = False,
                 logger: Logger | None = None, log_interval: int = 10, checkpoint_path: str | Path | None = None,
                 checkpoint_interval: int = 0, resume: bool = False,
                 evaluate: Callable[[HierarchicalPolicy], Callable[[], dict]] | None = None,
                 eval_interval: int = 0, device: str | torch.device | None = None,
                 ctx: DistributedContext | None = None) -> Path:
    """Train ``method`` on the dataset ``steps`` (flat ``[N]`` steps, or a replay buffer read
    whole) and write its policy checkpoint to ``path``.

    ``config`` holds the sections of :data:`CONFIG_SECTIONS` (``recipes/config/training.yaml``):
    ``data`` (``context_length``, ``batch_size``, ``relabel``, ``relabel_ratio``), ``preprocess``
    (:func:`~torchrl_test.methods.data_transform`), ``loss`` (the loss's keyword arguments, e.g.
    ``beta``), ``optim`` (``lr``, ``weight_decay``, ``betas``, ``warmup_steps``, ``min_lr_ratio``,
    ``clip_norm``), ``train.num_batches``, ``policy.target_quantile`` (``R_0``: this quantile of
    the dataset's episode returns) and ``models.<method>`` (the network's keyword arguments).
    Same ``seed``, same batches and weights.

    ``checkpoint_path`` (with ``checkpoint_interval`` batches, 0: only at the end) saves the
    trainer's state; ``resume`` continues from it (a configuration that differs is refused), first
    dropping the rows a CSV ``logger`` holds past the checkpoint's step (one row per step).
    ``evaluate(policy)``, given the policy a checkpoint of the model being trained would deploy
    (over a CPU copy of the network, refreshed before each evaluation), returns the zero-argument
    evaluation logged every ``eval_interval`` batches (e.g.
    :func:`~torchrl_test.evaluation.rollout_evaluator`). ``ctx``: the data-parallel context (rank 0 writes the checkpoint).
    Returns ``path``.
    """
    spec = get_method(method)
    if not spec.learned:
        raise ValueError(f"method {spec.name!r} is not trained")
    cfg = check_config(config)
    ctx = ctx or DistributedContext()
    if isinstance(steps, ReplayBuffer):
        steps = steps[:]
    if steps.batch_dims != 1:
        raise ValueError(f"train_method needs flat [N] steps, got batch size {tuple(steps.batch_size)}")
    data, preprocess = cfg["data"], cfg["preprocess"]
    transform, record = data_transform(spec, steps, preprocess)
    build = {**cfg["models"].get(spec.name, {}),
             "modalities": spec.modalities(preprocess.get("modalities", ("proprio", "vision", "tactile")))}
    context_length = int(data["context_length"])
    example = transform(steps[:2].clone())
    torch.manual_seed(seed)
    net, actor, loss = spec.build(example, build, context_length, seed, cfg["loss"])
    if spec.fit is not None:
        spec.fit(net, transform(steps.clone(False)), seed)
    if device is not None:
        loss = loss.to(device)
    buffer = window_buffer(steps, transform, data, seed=seed, ctx=ctx)
    evaluation = None
    if evaluate is not None and eval_interval:
        evaluation = _evaluation(spec, net, example, build, record, context_length, seed,
                                 target_return_of(steps, cfg["policy"]["target_quantile"]), evaluate)
    resumable = {k: cfg[k] for k in ("data", "preprocess", "loss", "optim")} | {"model": build, "method": spec.name}
    optim = {k: (tuple(v) if k == "betas" else v) for k, v in cfg["optim"].items()}
    trainer = make_offline_trainer(
        loss, buffer, num_batches=cfg["train"]["num_batches"], frames_per_batch=int(data["batch_size"]) * context_length,
        optim_steps_per_batch=2 if getattr(loss, "mode", "joint") == "alternating" else 1, logger=logger,
        log_interval=log_interval if logger is not None else max(1, cfg["train"]["num_batches"]),
        progress_bar=progress, seed=seed, device=device, checkpoint_path=checkpoint_path,
        checkpoint_interval=checkpoint_interval, config=resumable, evaluate=evaluation, eval_interval=eval_interval,
        eval_module=net, ddp=ctx.enabled, **optim)
    if resume:
        load_checkpoint(trainer, checkpoint_path, resumable)
        if ctx.is_main:  # rows a killed run logged past the checkpoint: logged again below
            truncate_logs(logger, trainer.collected_frames)
    start = time.perf_counter()
    trainer.train()
    seconds = time.perf_counter() - start
    net.eval()
    with torch.no_grad():
        probe = buffer.sample().to(next(net.parameters()).device)
        final = {k: float(v) for k, v in loss(probe).items() if v.numel() == 1}
    if not ctx.is_main:
        return Path(path)
    train = {"num_batches": int(cfg["train"]["num_batches"]), "batch_size": int(data["batch_size"]),
             "relabel": data["relabel"], "seconds": seconds, "world_size": ctx.world_size, "final": final}
    return write_policy_checkpoint(path, spec.name, net.to("cpu"), example, preprocessing=record, build=build,
                                   context_length=context_length, seed=seed,
                                   target_return=target_return_of(steps, cfg["policy"]["target_quantile"]),
                                   train=train, dataset_schema=dataset_schema)


def _evaluation(spec, net, example, build, record, context_length, seed, target_return, evaluate):
    """The evaluation ``evaluate`` makes of the policy over a CPU twin of ``net``, refreshed at each call."""
    twin, actor, _ = spec.build(example, build, context_length, seed, {})
    policy = make_policy(spec.name, actor, record, context_length=context_length, target_return=target_return,
                         modalities=build["modalities"])
    run = evaluate(policy)

    def refreshed() -> dict:
        twin.load_state_dict({k: v.detach().cpu() for k, v in net.state_dict().items()})
        twin.eval()
        return run()

    return refreshed
