"""Evaluate policy checkpoints against the heuristic: ``python -m recipes.evaluate policies=[...]``.

Every checkpoint (a :func:`torchrl_test.methods.load_policy` file: the ``policy.pt`` that
``recipes/train.py`` ends with, or a reproduction's ``checkpoints/*.pt``) and the heuristic
meet the same fixed, seeded initial states on each furniture. The table, in Table 1's layout (AR,
ASR, AS with 95% confidence intervals; AR normalized by the heuristic's mean return on the same
states), is printed and written to ``out_dir`` as ``table.md`` and ``table.csv``; every episode's
metrics go to ``out_dir/eval/``. An entry that is itself a list of checkpoints (the seeds of one
method: ``'policies=[[a.pt,b.pt,c.pt]]'``) is evaluated as one policy over their
:class:`~torchrl_test.modules.ActorEnsemble`. Rerunning skips each evaluation already written for the same
checkpoint file, states, seed, noise and step cap. ``furniture`` names any registered piece
(``furniture_module=my_pieces`` imports a module that registers yours first); each episode runs
up to ``max_steps`` steps (null: the env's own cap, which follows the piece). Configuration:
``recipes/config/evaluate.yaml``.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from recipes.utils import (
    check_max_steps,
    heuristic_config,
    load_furniture_modules,
    log,
    make_heuristic,
)
from torchrl_test._atomic import write_json_atomically
from torchrl_test.evaluation import (
    check_furniture,
    evaluate_policy,
    initial_state_list,
    make_eval_env,
)
from torchrl_test.evaluation.report import markdown_table1, table1_rows, write_csv
from torchrl_test.methods import METHODS, load_policy, read_checkpoint


def _sha256(paths: list[Path]) -> str:
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _label(paths: list[Path]) -> str:
    method = METHODS[read_checkpoint(paths[0])["method"]].label
    if len(paths) == 1:
        return f"{method} ({paths[0]})"
    return f"{method}, ensemble of {len(paths)} ({', '.join(map(str, paths))})"


def evaluate(cfg: DictConfig) -> list[dict]:
    """Evaluate ``cfg.policies`` and the heuristic on ``cfg.furniture``; returns the table's rows."""
    torch.set_num_threads(int(cfg.threads))
    load_furniture_modules(cfg)
    furniture = [check_furniture(f) for f in cfg.furniture]
    max_steps = check_max_steps(OmegaConf.select(cfg, "max_steps", default=None))
    entries = [[Path(p)] if isinstance(p, str) else [Path(q) for q in p] for p in cfg.policies]
    if not entries:
        raise ValueError("policies is empty: name at least one policy checkpoint, e.g. policies=[outputs/train/policy.pt]")
    if not all(entries):
        raise ValueError(f"policies holds an empty ensemble: {OmegaConf.to_container(cfg.policies)}")
    # row key -> its checkpoints
    sources = {f"{i:02d}_{e[0].stem}" + (f"_x{len(e)}" if len(e) > 1 else ""): e for i, e in enumerate(entries)}
    labels = {key: _label(paths) for key, paths in sources.items()}
    labels["heuristic"] = METHODS["heuristic"].label
    dataset = OmegaConf.to_container(cfg.dataset)
    noise_cm = float(cfg.vision_noise_cm)
    root = Path(cfg.out_dir)
    (root / "eval").mkdir(parents=True, exist_ok=True)
    # Every checkpoint is read, and its observation layout checked against the cell's, before any episode.
    env = make_eval_env(furniture[0], seed=cfg.env_seed)
    learned = {key: load_policy(paths, env=env) for key, paths in sources.items()}
    env.close()
    source = {key: _sha256(paths) for key, paths in sources.items()}
    source["heuristic"] = heuristic_config(dataset)
    episodes = {}
    for f in furniture:
        states = initial_state_list(f, cfg.episodes, cfg.state_seed)
        for key, policy in {**learned, "heuristic": make_heuristic(dataset, f)}.items():
            file = root / "eval" / f"{key}__{f}.json"
            asked = {"initial_states": states, "env_seed": int(cfg.env_seed), "vision_noise_cm": noise_cm,
                     "source": source[key]}
            if max_steps is not None:  # null: the env's own cap, as files without the entry were evaluated
                asked["max_steps"] = max_steps
            asked = json.loads(json.dumps(asked))  # as a file holds it
            recorded = json.loads(file.read_text()) if file.exists() else {}
            if {k: v for k, v in recorded.items() if k in asked} == asked:
                episodes[(key, f)] = recorded["episodes"]
                continue
            start = time.perf_counter()
            episodes[(key, f)] = evaluate_policy(policy, f, states, seed=cfg.env_seed,
                                                 vision_noise=noise_cm / 100.0 if noise_cm else None,
                                                 max_steps=max_steps, progress=f"{labels[key]} {f}" if cfg.progress else False)
            eps = episodes[(key, f)]
            log(f"{labels[key]} on the {f.replace('_', ' ')}: {sum(e['success'] for e in eps):.0f} of {len(eps)} "
                f"assembled, AS {np.mean([e['steps'] for e in eps]):.1f}, in {time.perf_counter() - start:.0f} s")
            write_json_atomically(file, {**asked, "label": labels[key], "furniture": f, "episodes": episodes[(key, f)]},
                                  default=float)
    references = {f: float(np.mean([e["return"] for e in episodes[("heuristic", f)]])) for f in furniture}
    rows = table1_rows(episodes, references, furniture, labels=labels)
    table = markdown_table1(rows, furniture)
    (root / "table.md").write_text(table)
    write_csv(rows, root / "table.csv")
    print(table)
    return rows


@hydra.main(config_path="config", config_name="evaluate", version_base=None)
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
