"""Train TEST offline: ``python -m recipes.train_test [hydra overrides]``.

Reads a dataset (or builds synthetic trajectories), preprocesses its steps as the reproduction's
methods do (each skill's frame, squashed and standardized observations, standardized actions:
:func:`torchrl_test.evaluation.methods.preprocess_steps`), samples them as context windows
(optionally hindsight-relabeled: ``data.relabel=future data.traj_key=segment``), builds the TEST
model and its loss, and trains them on :class:`torchrl.trainers.Trainer`. The run ends with a
policy checkpoint (``policy.path``) that :func:`torchrl_test.evaluation.load_policy` deploys.
Configuration: ``recipes/config/train_test.yaml``; ``resume=true`` continues from the trainer's
checkpoint (``checkpoint.path``).

Data-parallel: ``torchrun --nproc_per_node=N -m recipes.train_test ...`` (gloo on CPU, NCCL on
GPU; ``data.batch_size`` is per rank): each rank samples its own shard of windows, gradients are
averaged over the ranks, rank 0 writes the logs and the checkpoints (see docs/scaling.rst).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_test.data import ContextWindowSampler, load_dataset
from torchrl_test.data.dataset import read_manifest
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.evaluation import rollout_evaluator
from torchrl_test.evaluation.methods import (
    deployed_policy,
    policy_kwargs_of,
    preprocess_steps,
    target_return_of,
    write_policy_checkpoint,
)
from torchrl_test.evaluation.normalization import ignored_entries, squashed_entries
from torchrl_test.modules import TESTModel, resolve_device
from torchrl_test.objectives import TESTLoss
from torchrl_test.trainers import load_checkpoint, make_logger, make_offline_trainer
from torchrl_test.trainers.distributed import DistributedContext, init_distributed
from torchrl_test.transforms import HindsightRelabel


def load_steps(cfg: DictConfig) -> tuple[TensorDictBase, int | None]:
    """The flat ``[N]`` training steps, read into memory, and the dataset's schema version (None: synthetic)."""
    if cfg.dataset == "synthetic":
        return synthetic_trajectories(cfg.synthetic.num_episodes, seed=cfg.seed), None
    return load_dataset(cfg.dataset)[:], int(read_manifest(cfg.dataset)["schema_version"])


def window_buffer(cfg: DictConfig, steps: TensorDictBase, ctx: DistributedContext | None = None) -> TensorDictReplayBuffer:
    """``steps`` as a buffer of [batch_size, context_length] windows.

    Under data-parallel training each rank samples the window ends of its own shard. With
    ``data.relabel`` set, every sampled window passes through :class:`HindsightRelabel`.
    """
    ctx = ctx or DistributedContext()
    relabel = OmegaConf.select(cfg, "data.relabel", default=None)
    if relabel is not None and cfg.data.traj_key != "segment":
        raise ValueError(f"data.relabel={relabel!r} draws one goal per skill segment: it needs data.traj_key=segment, "
                         f"got data.traj_key={cfg.data.traj_key!r}")
    window = cfg.data.context_length
    sampler = ContextWindowSampler(window=window, traj_key=cfg.data.traj_key, num_shards=ctx.world_size, shard=ctx.rank)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(steps.shape[0]), sampler=sampler,
                                    batch_size=cfg.data.batch_size * window)
    buffer.extend(steps)
    if relabel is not None:
        buffer.append_transform(HindsightRelabel(relabel, cfg.data.relabel_ratio, seed=cfg.seed + ctx.rank,
                                                 relabeled_key="relabeled"))
    return buffer


def rollout_metrics(cfg: DictConfig, model: TESTModel, steps: TensorDictBase, preprocessing: dict,
                    build: dict) -> Callable[[], dict] | None:
    """The evaluation of ``model`` while it trains (``eval.interval`` > 0): the policy a checkpoint
    of it would deploy, rolled out in the cell from ``eval.episodes`` fixed initial states. The cell
    steps on the CPU: a model trained elsewhere is copied into a CPU twin at each evaluation."""
    if not cfg.eval.interval:
        return None
    on_cpu = next(model.parameters()).device.type == "cpu"
    twin = model if on_cpu else TESTModel.from_example(steps[:2], context_length=cfg.data.context_length, seed=cfg.seed,
                                                       device="cpu", **build).eval()
    policy = deployed_policy(twin.make_actor(cfg.model.distribution), preprocessing,
                             context_length=cfg.data.context_length,
                             target_return=target_return_of(steps, cfg.policy.target_quantile),
                             modalities=build["modalities"], **policy_kwargs_of("test"))
    evaluate = rollout_evaluator(policy, cfg.eval.furniture, num_episodes=cfg.eval.episodes)
    if on_cpu:
        return evaluate

    def evaluate_a_cpu_copy() -> dict:
        twin.load_state_dict(model.state_dict())
        return evaluate()

    return evaluate_a_cpu_copy


def train(cfg: DictConfig):
    # A world of one without torchrun.
    ctx = init_distributed(OmegaConf.select(cfg, "distributed.backend", default="auto"), device=cfg.device)
    device = ctx.device(resolve_device(cfg.device))
    raw, schema = load_steps(cfg)
    m, p = cfg.model, cfg.preprocess
    steps, preprocessing = preprocess_steps(
        "test", raw, list(m.modalities),
        frame=p.frame,
        squash=squashed_entries(OmegaConf.to_container(p.squash)),
        ignore=ignored_entries(list(p.ignore)),
        standardize_actions=p.standardize_actions,
    )
    windows = window_buffer(cfg, steps, ctx)

    # Every argument the network is built with: the policy checkpoint rebuilds it from these.
    build = dict(
        modalities=list(m.modalities),
        embed_dim=m.embed_dim,
        num_layers=m.num_layers,
        num_heads=m.num_heads,
        dropout=m.dropout,
        max_timestep=m.max_timestep,
        rtg_scale=m.rtg_scale,
        modality_dropout=m.modality_dropout,
        drop_modalities=list(m.drop_modalities),
        ensemble_size=m.ensemble_size,
        covariance=m.covariance,
        min_scale=m.min_scale,
        skill_heads=m.skill_heads,
    )
    model = TESTModel.from_example(steps[:2], context_length=cfg.data.context_length, seed=cfg.seed, device=device,
                                   **build)
    if cfg.train.compile:
        model.encoder.backbone.compile()

    target_entropy = cfg.loss.target_entropy
    loss = TESTLoss(
        model.make_actor(m.distribution, ensemble=True),
        mode=cfg.loss.mode,
        stm_coef=cfg.loss.stm_coef,
        label_smoothing=cfg.loss.label_smoothing,
        lambda_init=cfg.loss.lambda_init,
        learn_lambda=cfg.loss.learn_lambda,
        target_entropy=target_entropy if target_entropy == "auto" else float(target_entropy),
        beta=cfg.loss.beta,
        functional=cfg.loss.functional,
    ).to(device)

    # What a checkpoint must agree with to be resumed (not the run length or the logging).
    config = OmegaConf.to_container(OmegaConf.masked_copy(cfg, ["dataset", "data", "preprocess", "model", "loss", "optim"]))
    trainer = make_offline_trainer(
        loss,
        windows,
        num_batches=cfg.train.num_batches,
        frames_per_batch=cfg.data.batch_size * cfg.data.context_length,
        lr=cfg.optim.lr,
        weight_decay=cfg.optim.weight_decay,
        betas=tuple(cfg.optim.betas),
        warmup_steps=cfg.optim.warmup_steps,
        min_lr_ratio=cfg.optim.min_lr_ratio,
        clip_norm=cfg.optim.clip_norm,
        optim_steps_per_batch=2 if cfg.loss.mode == "alternating" else 1,
        logger=make_logger(cfg.logger.backend if ctx.is_main else "none", cfg.logger.log_dir, cfg.logger.exp_name),
        log_interval=cfg.logger.log_interval,
        progress_bar=cfg.train.progress_bar,
        seed=cfg.seed,
        device=device,
        checkpoint_path=cfg.checkpoint.path,
        checkpoint_interval=cfg.checkpoint.interval,
        config=config,
        evaluate=rollout_metrics(cfg, model, steps, preprocessing, build) if ctx.is_main else None,
        eval_interval=cfg.eval.interval,
        eval_module=model,
        ddp=ctx.enabled,
    )
    if cfg.resume:
        load_checkpoint(trainer, cfg.checkpoint.path, config)

    start = time.perf_counter()
    trainer.train()
    if ctx.is_main:
        train_info = {"num_batches": int(cfg.train.num_batches), "batch_size": int(cfg.data.batch_size),
                      "beta": float(cfg.loss.beta), "seconds": time.perf_counter() - start,
                      "world_size": ctx.world_size, "trainer_checkpoint": str(cfg.checkpoint.path)}
        write_policy_checkpoint(cfg.policy.path, "test", model, steps, preprocessing=preprocessing,
                                build={**build, "distribution": m.distribution}, context_length=cfg.data.context_length,
                                seed=cfg.seed, target_quantile=cfg.policy.target_quantile, train=train_info,
                                dataset_schema=schema)
    return trainer


@hydra.main(config_path="config", config_name="train_test", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        train(cfg)
    finally:
        if torch.distributed.is_initialized():  # under torchrun
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
