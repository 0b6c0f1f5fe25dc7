"""Reproduce the paper's tables and figures in simulation: ``python -m recipes.reproduce [overrides]``.

Reuses (or collects) the dataset, trains every learned method for every seed
(:func:`torchrl_test.methods.train_method`), evaluates every method on the square table and the
stool on the same fixed initial states (TEST's seeds also deployed as one ensemble), runs TEST's
vision-noise sweep and its return-to-go sweep (``R_0`` at several quantiles of the segment
returns, and the return input held), and writes Table 1 / Table 2 / the sweep (Markdown + CSV),
the per-skill bar plot of TEST and the demonstrator, the return/steps correlation, the t-SNE of
TEST's encoder and a few videos into ``results_dir``. Every stage is skipped
when its output exists, so an interrupted run resumes; each stage's wall time (and whether it was
reused from disk) goes to the run's record in ``summary.json`` (``runs[*].stages``) and to
``stages.md``. Configuration:
``recipes/config/reproduce.yaml`` (with ``training.yaml`` and ``dataset/square_table.yaml``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from recipes.utils import (
    as_dict,
    check_max_steps,
    check_results_dir,
    checkpoint_path,
    collection_sessions,
    ensemble_key,
    evaluate_one,
    git_commit,
    load_furniture_modules,
    log,
    make_dataset,
    markdown_stages,
    row_labels,
    stage,
    sweep_targets,
    training_sections,
    tsne_figure,
    videos,
    write_json,
    write_report,
)
from torchrl_test.evaluation import check_furniture, initial_state_list
from torchrl_test.methods import RETURN_QUANTILES, check_config, get_method, train_method


def check(cfg: Mapping) -> None:
    """Refuse a configuration that cannot make the tables, before any work (``furniture_module``
    is imported first, so the pieces it registers can be named)."""
    load_furniture_modules(cfg)
    specs = [get_method(m) for m in cfg["methods"]]
    check_config(training_sections(cfg))  # before the dataset is collected and the first method trained
    for f in cfg["furniture"]:
        check_furniture(f)
    if not cfg["dataset"].get("synthetic") and cfg["dataset"].get("furniture") is not None:
        check_furniture(cfg["dataset"]["furniture"])
    check_max_steps(cfg["eval"].get("max_steps"), "eval.max_steps")
    if not any(not s.learned for s in specs):
        raise ValueError("the methods must include 'heuristic': AR is normalized by its return")
    if not cfg["seeds"]:
        raise ValueError("give at least one training seed")
    for m in cfg["ensembles"]:  # those not in methods are not run
        if not get_method(m).learned:
            raise ValueError(f"ensembles names {m!r}: only learned methods deploy as ensembles")
    noise = cfg["noise"]
    if not isinstance(noise["furniture"], list):
        raise ValueError(f"noise.furniture must be a list of furniture names, got {noise['furniture']!r}")
    for f in noise["furniture"] if noise["levels_cm"] else []:
        if f not in cfg["furniture"]:
            raise ValueError(f"noise.furniture {f!r} is not among furniture {cfg['furniture']}")
    returns = cfg["return_sweep"]
    if returns["furniture"] not in cfg["furniture"]:
        raise ValueError(f"return_sweep.furniture {returns['furniture']!r} is not among furniture {cfg['furniture']}")
    if not get_method(returns["method"]).return_conditioned:
        raise ValueError(f"return_sweep.method {returns['method']!r} does not read the reward-to-go")
    for q in returns["quantiles"]:
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not 0.0 <= q <= 1.0:
            raise ValueError(f"return_sweep.quantiles must be numbers in [0, 1], got {q!r}")
        if float(q) not in RETURN_QUANTILES:
            raise ValueError(f"return_sweep.quantiles: {q} is not among the quantiles a checkpoint records "
                             f"{list(RETURN_QUANTILES)}")


def train_all(cfg: Mapping, root: Path, stages: list | None = None) -> None:
    """Train every learned method x seed whose policy checkpoint is missing (resuming a stopped one),
    TEST first. The dataset (collected, or reused from disk) and each training are timed as stages
    of ``stages`` (:func:`~recipes.utils.stage`; a checkpoint already there is a reused one)."""
    learned = sorted((m for m in cfg["methods"] if get_method(m).learned), key=lambda m: m != "test")
    if not learned:
        return
    pending = [(m, s) for m in learned for s in cfg["seeds"] if not checkpoint_path(root, m, s).exists()]
    with stage(stages, "dataset") as record:
        before, _ = collection_sessions(cfg["dataset"])
        if pending:
            steps, schema = make_dataset(cfg["dataset"], num_workers=cfg["num_workers"], progress=cfg["progress"])
        after, record["collection_s"] = collection_sessions(cfg["dataset"])
        # reused: not read at all, or read without a collection session of this run
        record["reused"] = not pending or (after == before and not cfg["dataset"].get("synthetic"))
    for m in learned:
        for s in cfg["seeds"]:
            with stage(stages, f"train {m} seed {s}") as record:
                if (m, s) not in pending:
                    record["reused"] = True
                    continue
                trainer_state = checkpoint_path(root, m, s, kind="trainer")
                log(f"train {m} seed {s} ({pending.index((m, s)) + 1}/{len(pending)}, "
                    f"{cfg['train']['num_batches']} batches)")
                train_method(m, steps, checkpoint_path(root, m, s), training_sections(cfg), seed=s,
                             dataset_schema=schema, progress=cfg["progress"], checkpoint_path=trainer_state,
                             checkpoint_interval=cfg["checkpoint_interval"], resume=trainer_state.exists())
                trainer_state.unlink(missing_ok=True)
            log(f"trained {m} seed {s} in {record['seconds']:.0f} s")


def evaluate_all(cfg: Mapping, root: Path, states: Mapping[str, list], stages: list | None = None) -> None:
    """Every method x furniture x seed (and ensemble), then the noise and return-to-go sweeps; the
    heuristic first (AR's reference); each evaluation is timed as a stage of ``stages``."""
    order = sorted(cfg["methods"], key=lambda m: (get_method(m).learned, m != "test"))
    rows = row_labels(cfg)
    for m in order:
        for f in cfg["furniture"]:
            for s in cfg["seeds"]:
                evaluate_one(cfg, root, m, f, s, states[f], stages=stages)
            if ensemble_key(m) in rows:
                evaluate_one(cfg, root, m, f, tuple(cfg["seeds"]), states[f], stages=stages)
    sweep = cfg["noise"]
    if sweep["method"] in cfg["methods"]:
        for f in sweep["furniture"]:
            for level in sweep["levels_cm"]:
                for s in cfg["seeds"]:
                    evaluate_one(cfg, root, sweep["method"], f, s, states[f], noise_cm=float(level),
                                 stages=stages)
    returns, table1_target = cfg["return_sweep"], f"q{float(cfg['policy']['target_quantile']):g}"
    if returns["method"] in cfg["methods"]:
        for target in sweep_targets(cfg):
            if target != table1_target:  # Table 1's row is the sweep's own
                for s in cfg["seeds"]:
                    evaluate_one(cfg, root, returns["method"], returns["furniture"], s, states[returns["furniture"]],
                                 target=target, stages=stages)


def run(cfg: Mapping) -> dict:
    """Every stage of the reproduction ``cfg``, skipping finished ones; returns the report."""
    check(cfg)
    torch.set_num_threads(int(cfg["threads"]))
    root = Path(cfg["results_dir"])
    check_results_dir(cfg, root)
    root.mkdir(parents=True, exist_ok=True)
    timings, stages, t0 = {}, [], time.perf_counter()
    train_all(cfg, root, stages)
    timings["train_s"] = time.perf_counter() - t0
    e = cfg["eval"]
    states = {f: initial_state_list(f, e["episodes"], e["state_seed"]) for f in cfg["furniture"]}
    evaluate_all(cfg, root, states, stages)
    timings["eval_s"] = time.perf_counter() - t0 - timings["train_s"]
    with stage(stages, "report"):
        report = write_report(cfg, root)
    tsne_figure(cfg, root, states, stages=stages)
    videos(cfg, root, states, stages=stages)
    timings["total_s"] = time.perf_counter() - t0
    summary_path = root / "summary.json"
    previous = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    # invocations that share a folder may run different methods: each run records its own
    runs = previous.get("runs", []) + [{"commit": git_commit(), "methods": list(cfg["methods"]), "timings": timings,
                                        "stages": stages, "date": time.strftime("%Y-%m-%d %H:%M:%S")}]
    write_json(summary_path, {"config": cfg, "runs": runs, "references": report["references"]})
    (root / "stages.md").write_text(markdown_stages(stages, timings["total_s"]))
    for name in ("table1.md", "table2.md", "return_sweep.md", "correlation.md"):
        if (root / name).exists():
            print((root / name).read_text())
    reused = sum(1 for s in stages if s["reused"])
    log(f"done in {timings['total_s']:.0f} s ({len(stages)} stages, {reused} reused: {root / 'stages.md'}); "
        f"results in {root}")
    return report


@hydra.main(config_path="config", config_name="reproduce", version_base=None)
def main(cfg: DictConfig) -> None:
    config = as_dict(cfg)
    if config.pop("report_only"):
        check(config)
        write_report(config, Path(config["results_dir"]))
        print((Path(config["results_dir"]) / "table1.md").read_text())
        return
    run(config)


if __name__ == "__main__":
    main()
