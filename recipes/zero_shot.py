"""Zero-shot over a generated furniture family: ``python -m recipes.zero_shot``.

A policy (default: the shipped TEST, trained on the square table only) and the demonstrators meet
the same seeded initial states on each of ``pieces`` generated pieces (seeds from ``first_seed``:
the report range by default, :data:`~torchrl_test.envs.family.REPORT_SEEDS`). Each piece runs to
its own step cap (:func:`~torchrl_test.envs.task.step_cap`). Written to ``out_dir``: the
per-piece table (``pieces.md``, ``pieces.csv``), the summary with intervals over pieces and over
episodes (``summary.md``, ``summary.json``), the per-piece success plot (``zero_shot.png``) and
every episode's metrics (``eval/<row>__<piece>.json``, reused by a rerun with the same source and
states). Configuration: ``recipes/config/zero_shot.yaml``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from recipes.utils import furniture_ranges, log
from torchrl_test._atomic import write_json_atomically
from torchrl_test.data.heuristics import HeuristicConfig, HeuristicPolicy
from torchrl_test.envs.family import furniture_family, register_family
from torchrl_test.envs.task import step_cap
from torchrl_test.evaluation import evaluate_policy, initial_state_list, make_eval_env
from torchrl_test.evaluation.family import (
    describe_piece,
    family_summary,
    markdown_family_summary,
    markdown_pieces,
    piece_rows,
    plot_family,
    write_piece_csv,
)
from torchrl_test.methods import load_policy


def _policy_source(policy) -> list[str]:
    paths = [policy] if isinstance(policy, str) else list(policy)
    if not paths or not all(isinstance(p, str) and p for p in paths):
        raise ValueError(f"policy must be a load_policy source or a non-empty list of them, got {policy!r}")
    return paths


def _digest(paths: list[str]) -> str:
    digest = hashlib.sha256()
    for p in paths:
        digest.update(p.encode() if p.startswith("pretrained:") else Path(p).read_bytes())
    return digest.hexdigest()


def zero_shot(cfg: DictConfig) -> dict:
    """Evaluate ``cfg.policy`` and ``cfg.demonstrators`` on the family; returns the summary."""
    torch.set_num_threads(int(cfg.threads))
    if int(cfg.pieces) < 1 or int(cfg.episodes) < 1:
        raise ValueError(f"pieces and episodes must be >= 1, got pieces={cfg.pieces}, episodes={cfg.episodes}")
    ranges = furniture_ranges(OmegaConf.to_container(cfg.ranges))
    family = furniture_family(range(int(cfg.first_seed), int(cfg.first_seed) + int(cfg.pieces)), ranges)
    names = register_family(family)
    dataset = OmegaConf.to_container(cfg.dataset)
    rows_source = {}
    demonstrators = OmegaConf.to_container(cfg.demonstrators) if cfg.get("demonstrators") else {}
    for name, overrides in demonstrators.items():
        config = asdict(HeuristicConfig(**{**(dataset.get("heuristic") or {}), **(overrides or {})}))
        rows_source[name] = {"kind": "heuristic", "config": config}
    if cfg.policy is not None:
        paths = _policy_source(OmegaConf.to_container(cfg.policy) if not isinstance(cfg.policy, str) else cfg.policy)
        env = make_eval_env(names[0])
        learned = load_policy(paths if len(paths) > 1 else paths[0], env=env)  # read and checked before any episode
        env.close()
        rows_source["policy"] = {"kind": "policy", "paths": paths, "sha256": _digest(paths)}
    if not rows_source:
        raise ValueError("nothing to evaluate: policy is null and demonstrators is empty")
    labels = {name: f"demonstrator ({name})" for name in demonstrators} | {"policy": str(cfg.label)}
    root = Path(cfg.out_dir)
    (root / "eval").mkdir(parents=True, exist_ok=True)
    episodes = {}
    start_all = time.perf_counter()
    for spec in family:
        states = initial_state_list(spec.name, int(cfg.episodes), int(cfg.state_seed))
        for row, source in rows_source.items():
            file = root / "eval" / f"{row}__{spec.name}.json"
            asked = json.loads(json.dumps({"initial_states": states, "env_seed": int(cfg.env_seed), "source": source,
                                           "piece": asdict(spec)}))
            recorded = json.loads(file.read_text()) if file.exists() else {}
            if {k: v for k, v in recorded.items() if k in asked} == asked:
                episodes[(row, spec.name)] = recorded["episodes"]
                continue
            if source["kind"] == "heuristic":
                policy = HeuristicPolicy(spec, seed=0, config=HeuristicConfig(**source["config"]))
            else:
                policy = learned
            start = time.perf_counter()
            eps = evaluate_policy(policy, spec.name, states, seed=int(cfg.env_seed), max_steps=step_cap(spec),
                                  progress=f"{labels[row]} {spec.name}" if cfg.progress else False)
            episodes[(row, spec.name)] = eps
            log(f"{labels[row]} on {spec.name}: {sum(e['success'] for e in eps):.0f} of {len(eps)} assembled, "
                f"AS {np.mean([e['steps'] for e in eps]):.1f}, in {time.perf_counter() - start:.0f} s")
            write_json_atomically(file, {**asked, "label": labels[row], "episodes": eps}, default=float)
    order = [r for r in ("policy", *demonstrators) if r in rows_source]
    reference = "collector" if "collector" in rows_source else None
    pieces = {spec.name: describe_piece(spec) for spec in family}
    rows = piece_rows(episodes, pieces, order, reference=reference)
    summary = family_summary(episodes, names, order, reference=reference)
    (root / "pieces.md").write_text(markdown_pieces(rows, order, labels))
    write_piece_csv(rows, root / "pieces.csv")
    (root / "summary.md").write_text(markdown_family_summary(summary, labels))
    write_json_atomically(root / "summary.json", {"labels": labels, "first_seed": int(cfg.first_seed),
                                                  "pieces": int(cfg.pieces), "episodes": int(cfg.episodes),
                                                  "ranges": asdict(ranges), "summary": summary,
                                                  "wall_time_s": time.perf_counter() - start_all}, default=float)
    plot_family(rows, order, root / "zero_shot.png", labels,
                title=f"{len(family)} generated pieces (seeds {cfg.first_seed}-{int(cfg.first_seed) + len(family) - 1})")
    print(markdown_family_summary(summary, labels))
    log(f"zero-shot over {len(family)} pieces x {cfg.episodes} episodes done in "
        f"{time.perf_counter() - start_all:.0f} s (rows already written are reused); tables in {root}")
    return summary


@hydra.main(config_path="config", config_name="zero_shot", version_base=None)
def main(cfg: DictConfig) -> None:
    zero_shot(cfg)


if __name__ == "__main__":
    main()
