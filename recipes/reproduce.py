"""Reproduce the paper's tables and figures in simulation: ``python -m recipes.reproduce [overrides]``.

Reuses (or collects) the dataset, trains every method for every seed, evaluates them on the square
table and the stool (TEST's seeds also deployed as one ensemble), runs TEST's vision-noise sweep,
and writes Table 1 / Table 2 (Markdown + CSV), the t-SNE of TEST's skill embeddings, the
steps-per-skill bar plot and a few videos into ``results_dir``. Resumable: each stage is skipped
when its output exists. Configuration: ``recipes/config/reproduce.yaml``; the stages:
:mod:`torchrl_test.evaluation.pipeline`.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_test.evaluation.pipeline import default_config, run_pipeline, write_report


@hydra.main(config_path="config", config_name="reproduce", version_base=None)
def main(cfg: DictConfig) -> None:
    config = OmegaConf.to_container(cfg, resolve=True)
    config.pop("hydra", None)
    report_only = config.pop("report_only", False)
    if report_only:
        write_report(default_config(**config))
        print(open(f"{config['results_dir']}/table1.md").read())
        return
    run_pipeline(config)


if __name__ == "__main__":
    main()
