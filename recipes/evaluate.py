"""Evaluate policy checkpoints against the heuristic: ``python -m recipes.evaluate policies=[...]``.

Every checkpoint (a :func:`torchrl_test.evaluation.load_policy` file: the ``policy.pt`` that
``recipes/train_test.py`` ends with, or a reproduction's ``checkpoints/*.pt``) and the heuristic
meet the same fixed, seeded initial states on each furniture. The table, in Table 1's layout (AR,
ASR, AS with 95% confidence intervals; AR normalized by the heuristic's mean return on the same
states), is printed and written to ``out_dir`` as ``table.md`` and ``table.csv``; every episode's
metrics go to ``out_dir/eval/``. Rerunning skips each evaluation already written for the same
checkpoint file, states, seed and noise. Configuration: ``recipes/config/evaluate.yaml``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from torchrl_test._atomic import write_json_atomically
from torchrl_test.data.heuristics import HeuristicPolicy, pace_config
from torchrl_test.evaluation import (
    METHODS,
    check_furniture,
    evaluate_policy,
    initial_state_list,
    load_policy,
    make_eval_env,
    read_checkpoint,
)
from torchrl_test.evaluation.report import markdown_table1, table1_rows, write_csv


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def evaluate(cfg: DictConfig) -> list[dict]:
    """Evaluate ``cfg.policies`` and the heuristic on ``cfg.furniture``; returns the table's rows."""
    furniture = [check_furniture(f) for f in cfg.furniture]
    paths = [Path(p) for p in cfg.policies]
    if not paths:
        raise ValueError("policies is empty: name at least one policy checkpoint, e.g. policies=[outputs/train_test/policy.pt]")
    sources = {f"{i:02d}_{path.stem}": path for i, path in enumerate(paths)}  # row key -> checkpoint
    labels = {key: f"{METHODS[read_checkpoint(path)['method']]} ({path})" for key, path in sources.items()}
    labels["heuristic"] = METHODS["heuristic"]  # every checkpoint was read before any episode runs
    heuristic = pace_config(OmegaConf.to_container(cfg.heuristic))
    noise_cm = float(cfg.vision_noise_cm)
    root = Path(cfg.out_dir)
    (root / "eval").mkdir(parents=True, exist_ok=True)
    episodes = {}
    for f in furniture:
        states = initial_state_list(f, cfg.episodes, cfg.state_seed)
        env = make_eval_env(f, seed=cfg.env_seed)  # checks each checkpoint's observation layout against the cell's
        policies = {key: load_policy(path, env=env) for key, path in sources.items()}
        env.close()
        policies["heuristic"] = HeuristicPolicy(f, seed=0, config=heuristic)
        for key, policy in policies.items():
            file = root / "eval" / f"{key}__{f}.json"
            asked = {"initial_states": states, "env_seed": int(cfg.env_seed), "vision_noise_cm": noise_cm,
                     "source": _sha256(sources[key]) if key != "heuristic" else dataclasses.asdict(heuristic)}
            asked = json.loads(json.dumps(asked))  # as a file holds it
            if file.exists() and {k: v for k, v in json.loads(file.read_text()).items() if k in asked} == asked:
                episodes[(key, f)] = json.loads(file.read_text())["episodes"]
                continue
            episodes[(key, f)] = evaluate_policy(policy, f, states, seed=cfg.env_seed,
                                                 vision_noise=noise_cm / 100.0 if noise_cm else None,
                                                 progress=f"{labels[key]} {f}" if cfg.progress else False)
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
