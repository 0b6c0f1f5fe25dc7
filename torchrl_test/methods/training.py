"""The one training path of every learned method: :func:`train_method`.

The dataset's steps go into a :class:`~torchrl.data.TensorDictReplayBuffer` sampled as
``[B, H]`` context windows by :class:`~torchrl_test.data.ContextWindowSampler` (windows stay
within an episode, left-padded, the padding masked), each sample passing through the method's
transform (:func:`~torchrl_test.methods.data_transform`); with ``data.relabel`` the dataset is
first joined by ``data.relabel_copies`` hindsight-relabeled copies of every segment (Algorithm 1's
``D ∪ {tau'}``, :meth:`~torchrl_test.transforms.HindsightRelabel.augment`: a goal the segment
achieved, the rewards recomputed, the reward-to-go summed to the segment's end); the network and its loss train on TorchRL's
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

import math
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
from torchrl_test.skills import NUM_SKILLS
from torchrl_test.trainers import load_checkpoint, make_offline_trainer, truncate_logs
from torchrl_test.trainers.distributed import DistributedContext
from torchrl_test.trainers.offline import COMPILE_CHOICES, resolve_compile
from torchrl_test.transforms import STRATEGIES, HindsightRelabel

__all__ = ["CONFIG_SECTIONS", "RETURN_QUANTILES", "check_config", "return_quantiles", "rtg_scale_of",
           "segment_returns", "target_return_of", "top_segments", "train_method", "window_buffer"]

#: The sections of a training configuration and their defaults where one is optional.
CONFIG_SECTIONS = {
    "data": {"context_length": 10, "batch_size": 32, "relabel": None, "relabel_copies": 1},
    "preprocess": {},
    "loss": {},
    "optim": {},
    "train": {"num_batches": 1000},
    "policy": {"target_quantile": 0.9},
    "models": {},
}
_OPTIM_FIELDS = ("lr", "weight_decay", "betas", "warmup_steps", "min_lr_ratio", "clip_norm")


#: The quantiles of the segment returns a policy checkpoint records (``R_0`` of each, per skill).
RETURN_QUANTILES = (0.5, 0.9, 0.99, 1.0)
#: The entry marking the steps a method with :attr:`~torchrl_test.methods.MethodSpec.top_segments` learns to predict.
TARGET_KEY = "target"


def _segment_starts(steps: TensorDictBase) -> torch.Tensor:
    """Which of the flat steps (``[N]`` booleans) start a segment."""
    segment = steps.get("segment").reshape(-1)
    first = torch.ones_like(segment, dtype=torch.bool)
    first[1:] = segment[1:] != segment[:-1]
    return first


def segment_returns(steps: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """``(returns, skills)`` of the dataset's segments: the reward-to-go at each segment's first
    step (the segment's return) and the segment's skill."""
    first = _segment_starts(steps)
    if not first.any():
        raise ValueError("the steps hold no segment")
    return steps.get("return_to_go").reshape(-1)[first].float(), steps.get("skill").reshape(-1)[first].long()


def target_return_of(steps: TensorDictBase, quantile: float = 0.9) -> list[float]:
    """``R_0`` of each skill: the ``quantile`` of the returns of the dataset's segments of that
    skill (of all segments for a skill the data never shows)."""
    if not 0.0 <= float(quantile) <= 1.0:
        raise ValueError(f"policy.target_quantile must lie in [0, 1], got {quantile!r}")
    returns, skills = segment_returns(steps)
    overall = float(torch.quantile(returns, float(quantile)))
    return [float(torch.quantile(returns[skills == z], float(quantile))) if (skills == z).any() else overall
            for z in range(NUM_SKILLS)]


def return_quantiles(steps: TensorDictBase, levels=RETURN_QUANTILES) -> dict[str, list[float]]:
    """``{str(q): R_0 of each skill}`` for every quantile ``q`` of ``levels`` (:func:`target_return_of`)."""
    return {str(float(q)): target_return_of(steps, q) for q in levels}


def rtg_scale_of(steps: TensorDictBase) -> float:
    """The reward-to-go's multiplier before the network's tokenizer: one over its standard
    deviation across the dataset's steps (returns of every scale enter the network at unit size)."""
    std = float(steps.get("return_to_go").float().std())
    return 1.0 / max(std, 1e-3)


def top_segments(steps: TensorDictBase, share: float) -> torch.Tensor:
    """Which steps (``[N]`` booleans) belong to the ``share`` of each skill's segments with the
    highest returns (at least one segment of each skill the data shows)."""
    if not 0.0 < float(share) <= 1.0:
        raise ValueError(f"top_segments: share must lie in (0, 1], got {share!r}")
    returns, skills = segment_returns(steps)
    keep = torch.zeros_like(returns, dtype=torch.bool)
    for z in skills.unique():
        mine = (skills == z).nonzero().squeeze(-1)
        k = max(1, math.ceil(float(share) * mine.numel()))
        keep[mine[returns[mine].topk(k).indices]] = True
    return keep[_segment_starts(steps).long().cumsum(0) - 1]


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
    relabel = out["data"]["relabel"]
    if relabel is not None and relabel not in STRATEGIES:
        raise ValueError(f"data.relabel must be null or one of {list(STRATEGIES)}, got {relabel!r}")
    quantile = out["policy"]["target_quantile"]
    if isinstance(quantile, bool) or not isinstance(quantile, (int, float)) or not 0.0 <= quantile <= 1.0:
        raise ValueError(f"policy.target_quantile must be a number in [0, 1], got {quantile!r}")
    for field in ("context_length", "batch_size", "relabel_copies"):
        value = out["data"][field]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"data.{field} must be a positive integer, got {value!r}")
    num_batches = out["train"]["num_batches"]
    if isinstance(num_batches, bool) or not isinstance(num_batches, int) or num_batches < 1:
        raise ValueError(f"train.num_batches must be a positive integer, got {num_batches!r}")
    compile_setting = out["train"].get("compile", "auto")
    if not (isinstance(compile_setting, bool) or compile_setting == "auto"):
        raise ValueError(f"train.compile must be one of {list(COMPILE_CHOICES)}, got {compile_setting!r}")
    return out


def window_buffer(steps: TensorDictBase, transform, data: Mapping, *, seed: int = 0, relabel: bool = True,
                  target_key=None, ctx: DistributedContext | None = None) -> TensorDictReplayBuffer:
    """``steps`` as a replay buffer of ``[data.batch_size, data.context_length]`` windows within
    episodes, each sample passing through ``transform``. With ``relabel`` and ``data.relabel`` (a
    goal strategy of :data:`~torchrl_test.transforms.STRATEGIES`) the buffer holds the steps and
    ``data.relabel_copies`` hindsight-relabeled copies of them (drawn from ``seed``; an entry
    ``"relabeled"`` tells them apart). With ``target_key`` only the steps where that entry is True
    end a window. Under data-parallel training each rank samples the window ends of its own shard."""
    ctx = ctx or DistributedContext()
    if relabel and data.get("relabel") is not None:
        steps = HindsightRelabel(data["relabel"], mode="augment", num_copies=int(data.get("relabel_copies", 1)),
                                 seed=seed, relabeled_key="relabeled").augment(steps)
    buffer = window_replay_buffer(steps, int(data["context_length"]), int(data["batch_size"]),
                                  num_shards=ctx.world_size, shard=ctx.rank, target_key=target_key)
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
    ``clip_norm``), ``train.num_batches``, ``train.compile`` (``auto``, the default, ``true`` or ``false``: the
    losses computed by ``torch.compile``, see
    :func:`~torchrl_test.trainers.offline.resolve_compile`; a compiled run's weights equal an
    eager run's to float tolerance, not bit for bit), ``policy.target_quantile`` (``R_0``: this quantile of
    the dataset's episode returns) and ``models.<method>`` (the network's keyword arguments).
    Same ``seed``, same batches and weights, and the same bytes in ``path``.

    ``checkpoint_path`` (with ``checkpoint_interval`` batches, 0: only at the end) saves the
    trainer's state; ``resume`` continues from it (a configuration that differs is refused), first
    discarding what ``logger`` holds past the checkpoint's step
    (:func:`~torchrl_test.trainers.truncate_logs`: CSV rows removed, TensorBoard events purged,
    W&B left as it is), so the logs hold one value per step.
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
    quantile = cfg["policy"]["target_quantile"]
    if spec.return_conditioned:
        target_return, quantiles = target_return_of(steps, quantile), return_quantiles(steps)
    else:
        target_return, quantiles = [0.0] * NUM_SKILLS, {}
    build = {**cfg["models"].get(spec.name, {}),
             "modalities": spec.modalities(preprocess.get("modalities", ("proprio", "vision", "tactile")))}
    if spec.return_conditioned and "rtg_scale" not in build:
        build["rtg_scale"] = rtg_scale_of(steps)
    target_key = None
    if spec.top_segments is not None:  # window ends (the targets) in the top segments, their context anywhere
        target_key = TARGET_KEY
        steps = steps.copy().set(target_key, top_segments(steps, spec.top_segments))
    if not spec.return_conditioned:
        steps = steps.copy().set("return_to_go", torch.zeros_like(steps.get("return_to_go")))
    transform, record = data_transform(spec, steps, preprocess)
    context_length = int(data["context_length"])
    example = transform(steps[:2].clone())
    torch.manual_seed(seed)
    net, actor, loss = spec.build(example, build, context_length, seed, cfg["loss"])
    if spec.fit is not None:
        spec.fit(net, transform(steps.clone(False)), seed)
    if device is not None:
        loss = loss.to(device)
    buffer = window_buffer(steps, transform, data, seed=seed, relabel=spec.relabel, target_key=target_key, ctx=ctx)
    evaluation = None
    if evaluate is not None and eval_interval:
        evaluation = _evaluation(spec, net, example, build, record, context_length, seed, target_return, evaluate)
    resumable = {k: cfg[k] for k in ("data", "preprocess", "loss", "optim")} | {"model": build, "method": spec.name}
    optim = {k: (tuple(v) if k == "betas" else v) for k, v in cfg["optim"].items()}
    compiled = resolve_compile(cfg["train"].get("compile", "auto"), num_batches=cfg["train"]["num_batches"],
                               device=next(loss.parameters()).device, ddp=ctx.enabled)
    trainer = make_offline_trainer(
        loss, buffer, num_batches=cfg["train"]["num_batches"], frames_per_batch=int(data["batch_size"]) * context_length,
        optim_steps_per_batch=2 if getattr(loss, "mode", "joint") == "alternating" else 1, logger=logger,
        log_interval=log_interval if logger is not None else max(1, cfg["train"]["num_batches"]),
        progress_bar=progress, seed=seed, device=device, checkpoint_path=checkpoint_path,
        checkpoint_interval=checkpoint_interval, config=resumable, evaluate=evaluation, eval_interval=eval_interval,
        eval_module=net, ddp=ctx.enabled, compile=compiled, **optim)
    if resume:
        load_checkpoint(trainer, checkpoint_path, resumable)
        if ctx.is_main:  # rows a killed run logged past the checkpoint: logged again below
            truncate_logs(logger, trainer.collected_frames)
    trainer.train()
    net.eval()
    with torch.no_grad():
        probe = buffer.sample().to(next(net.parameters()).device)
        final = {k: float(v) for k, v in loss(probe).items() if v.numel() == 1}
    if not ctx.is_main:
        return Path(path)
    train = {"num_batches": int(cfg["train"]["num_batches"]), "batch_size": int(data["batch_size"]),
             "relabel": data["relabel"] if spec.relabel else None, "target_quantile": float(quantile),
             "world_size": ctx.world_size, "final": final}
    if compiled:  # an eager run's record (and bytes) stay as they were
        train["compiled"] = True
    return write_policy_checkpoint(path, spec.name, net.to("cpu"), example, preprocessing=record, build=build,
                                   context_length=context_length, seed=seed,
                                   target_return=target_return, return_quantiles=quantiles,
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
