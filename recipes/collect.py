"""Collect heuristic demonstrations: ``python -m recipes.collect [hydra overrides]``.

Runs the heuristic skill policies in the furniture cell, writes every step into the dataset's
TensorDictReplayBuffer over LazyMemmapStorage, and prints the dataset's summary. The dataset is
the ``dataset`` config (``recipes/config/dataset/square_table.yaml``: the one the reproduction and
``recipes.train`` read); the collection's own settings are ``recipes/config/collect.yaml``.
Rerunning after an interrupt resumes the collection. ``furniture_module=my_pieces`` imports a
module first, so a piece it registers can be collected by name (``dataset.furniture=my_leg``);
``dataset=family`` collects over a generated family of development pieces
(``recipes/config/dataset/family.yaml``).
"""

from __future__ import annotations

import time

import hydra
from omegaconf import DictConfig, OmegaConf

from recipes.utils import dataset_pieces, load_furniture_modules, log
from torchrl_test.data import collect_dataset
from torchrl_test.data.dataset import read_manifest
from torchrl_test.data.summary import format_summary, summarize


def collect(cfg: DictConfig):
    """Collect the dataset described by ``cfg``; returns its replay buffer.

    ``backend=ray`` collects on TorchRL's RayCollector: a local Ray cluster started for the run,
    or the one at ``ray.address`` (see docs/scaling.rst).
    """
    load_furniture_modules(cfg)
    ray_init = OmegaConf.select(cfg, "ray.init", default=None)
    d = cfg.dataset
    start = time.perf_counter()
    rb = collect_dataset(
        d.path,
        furniture=dataset_pieces(OmegaConf.to_container(d)),
        episodes_per_piece=int(d.get("episodes_per_piece") or 1),
        num_segments=d.num_segments,
        num_episodes=d.num_episodes,
        seed=d.seed,
        num_workers=cfg.num_workers,
        heuristic=OmegaConf.to_container(d.heuristic),
        max_steps=d.max_steps,
        vision_noise=d.vision_noise,
        task=OmegaConf.to_container(d.task),
        flush_every=cfg.flush_every,
        overwrite=cfg.overwrite,
        progress=cfg.progress,
        backend=OmegaConf.select(cfg, "backend", default="local"),
        ray_address=OmegaConf.select(cfg, "ray.address", default=None),
        ray_init=None if ray_init is None else OmegaConf.to_container(ray_init),
    )
    if cfg.summary:
        print(format_summary(summarize(d.path, verify=False)))
    counts = read_manifest(d.path)["counts"]
    log(f"dataset {d.path}: {counts['episodes']} episodes, {counts['segments']} segments, {counts['steps']} steps "
        f"(this run: {time.perf_counter() - start:.0f} s)")
    return rb


@hydra.main(config_path="config", config_name="collect", version_base=None)
def main(cfg: DictConfig) -> None:
    collect(cfg)


if __name__ == "__main__":
    main()
