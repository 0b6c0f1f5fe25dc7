"""Train TEST offline: ``python -m recipes.train_test [hydra overrides]``.

Reads a dataset (or builds synthetic trajectories), samples it as context windows (optionally
hindsight-relabeled: ``data.relabel=future data.traj_key=segment``), builds the
TEST model and its loss, and trains them on :class:`torchrl.trainers.Trainer`. Configuration:
``recipes/config/train_test.yaml``; ``resume=true`` continues from the checkpoint.

Data-parallel: ``torchrun --nproc_per_node=N -m recipes.train_test ...`` (gloo on CPU, NCCL on
GPU; ``data.batch_size`` is per rank): each rank samples its own shard of windows, gradients are
averaged over the ranks, rank 0 writes the logs and the checkpoint (see docs/scaling.rst).
"""

from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_test.data import ContextWindowSampler, load_dataset
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import TESTModel, resolve_device
from torchrl_test.objectives import TESTLoss
from torchrl_test.trainers import load_checkpoint, make_logger, make_offline_trainer
from torchrl_test.trainers.distributed import DistributedContext, init_distributed
from torchrl_test.transforms import HindsightRelabel


def load_windows(cfg: DictConfig, ctx: DistributedContext | None = None) -> TensorDictReplayBuffer:
    """The dataset as a buffer of [batch_size, context_length] windows: the one place it is read.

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
    steps_per_batch = cfg.data.batch_size * window
    if cfg.dataset != "synthetic":
        buffer = load_dataset(cfg.dataset, batch_size=steps_per_batch, sampler=sampler)
    else:
        steps = synthetic_trajectories(cfg.synthetic.num_episodes, seed=cfg.seed)
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(steps.shape[0]), sampler=sampler,
                                        batch_size=steps_per_batch)
        buffer.extend(steps)
    if relabel is not None:
        buffer.append_transform(HindsightRelabel(relabel, cfg.data.relabel_ratio, seed=cfg.seed + ctx.rank,
                                                 relabeled_key="relabeled"))
    return buffer


def train(cfg: DictConfig):
    # A world of one without torchrun.
    ctx = init_distributed(OmegaConf.select(cfg, "distributed.backend", default="auto"), device=cfg.device)
    device = ctx.device(resolve_device(cfg.device))
    windows = load_windows(cfg, ctx)

    m = cfg.model
    model = TESTModel.from_example(
        windows[:2],  # two flat steps: the feature sizes
        modalities=list(m.modalities),
        embed_dim=m.embed_dim,
        num_layers=m.num_layers,
        num_heads=m.num_heads,
        dropout=m.dropout,
        context_length=cfg.data.context_length,
        max_timestep=m.max_timestep,
        rtg_scale=m.rtg_scale,
        modality_dropout=m.modality_dropout,
        drop_modalities=list(m.drop_modalities),
        ensemble_size=m.ensemble_size,
        covariance=m.covariance,
        seed=cfg.seed,
        device=device,
    )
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
    config = OmegaConf.to_container(OmegaConf.masked_copy(cfg, ["dataset", "data", "model", "loss", "optim"]))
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
        evaluate=None,  # the evaluation issue provides the rollout metrics
        eval_interval=cfg.eval_interval,
        ddp=ctx.enabled,
    )
    if cfg.resume:
        load_checkpoint(trainer, cfg.checkpoint.path, config)

    trainer.train()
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
