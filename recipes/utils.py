"""The reproduction pipeline shared by ``recipes/reproduce.py`` and ``recipes/demo.py``.

Stages, each skipped when its output exists (so an interrupted run resumes where it stopped):

1. ``dataset``: reuse the dataset directory or collect it (:func:`~torchrl_test.data.collect_dataset`
   resumes an interrupted collection and extends one to a larger target);
2. ``train``: every learned method x training seed -> ``checkpoints/<method>_seed<s>.pt``;
3. ``eval``: every method x furniture x seed on the fixed initial states ->
   ``eval/<method>__<furniture>__seed<s>.json``; each method of ``ensembles`` with its seeds
   deployed as one policy (their :class:`~torchrl_test.evaluation.methods.ActorEnsemble`) ->
   ``eval/<method>__<furniture>__ensemble<s1>-<s2>-....json``; the noise sweep of TEST on the
   square table -> ``eval/<method>__square_table__noise<cm>__seed<s>.json``;
4. ``report``: ``table1.md|csv``, ``table2.md|csv``, ``barplot_steps_per_skill.png`` (rebuilt from
   the evaluation files, cheap), ``tsne_skills.png`` and ``videos/`` (skipped when present),
   ``summary.json``.

Examples:
    >>> cfg = default_config(results_dir="/tmp/none")
    >>> cfg["seeds"], cfg["eval"]["episodes"]
    ([0, 1, 2], 50)
    >>> try:
    ...     write_report(cfg)
    ... except FileNotFoundError as e:
    ...     print("no results folder" in str(e))
    True
"""

from __future__ import annotations

import copy
import json
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from torchrl_test._atomic import write_json_atomically
from torchrl_test.evaluation.harness import (
    FURNITURE,
    check_furniture,
    evaluate_policy,
    initial_state_list,
)
from torchrl_test.evaluation.methods import (
    LEARNED_METHODS,
    METHODS,
    check_method,
    load_policy,
    train_method,
)
from torchrl_test.evaluation.normalization import (
    DEFAULT_IGNORE_FIELDS,
    DEFAULT_SQUASH_FIELDS,
    ignored_entries,
    squashed_entries,
)
from torchrl_test.evaluation.report import (
    barplot_steps_per_skill,
    markdown_table1,
    markdown_table2,
    plot_tsne,
    table1_rows,
    table2_rows,
    tsne_embedding,
    write_csv,
)
from torchrl_test.transforms.hole_frame import check_frame

__all__ = ["default_config", "load_evaluations", "run_pipeline", "skill_embeddings", "write_report"]

_DEFAULTS = {
    "results_dir": "results/reproduce",
    "dataset": {"path": "datasets/square_table", "num_segments": 16000, "num_episodes": None, "seed": 0,
                "num_workers": 1,
                # corrective approaches, DART recovery data, 75-degree screw turns (docs/heuristics.rst)
                "heuristic": {"approach_noise": 0.006, "approach_angle_noise": 0.052, "perturb_prob": 0.3,
                              "perturb_noise": 0.006, "perturb_angle_noise": 0.05, "perturb_label": "planned",
                              "reach_miss_prob": 0.3, "max_turn": 1.3089969},
                "task": {}},
    "methods": list(METHODS),
    "furniture": list(FURNITURE),
    "seeds": [0, 1, 2],
    "ensembles": ["test"],
    "train": {"num_batches": 6000, "batch_size": 32, "context_length": 10, "lr": 1e-3, "warmup_steps": 100,
              "target_quantile": 0.9, "beta": 0.5, "ignore": list(DEFAULT_IGNORE_FIELDS),
              "squash": dict(DEFAULT_SQUASH_FIELDS), "frame": "skill",
              "standardize_actions": True, "ema_decay": None, "history_dropout": 0.0},
    "models": {
        "test": {"embed_dim": 64, "num_layers": 2, "num_heads": 4, "min_scale": 0.1},
        "test_wo_tepo": {"embed_dim": 64, "num_layers": 2, "num_heads": 4, "min_scale": 0.1},
        "test_wo_stm": {"embed_dim": 64, "num_layers": 2, "num_heads": 4, "min_scale": 0.1},
        "lstm_gmm": {"hidden_size": 128, "num_layers": 2, "num_modes": 5, "min_scale": 0.1},
        "bc_gsa": {"num_clusters": 5, "hidden": 128},
    },
    "eval": {"episodes": 50, "state_seed": 1234, "env_seed": 0},
    "noise": {"method": "test", "levels_cm": [0.1, 0.2, 0.5, 1.0]},
    "figures": {"tsne_episodes": 4, "videos": True},
    "threads": 1,
    "progress": True,
}


def _merge(base: dict, override: Mapping) -> dict:
    for key, value in override.items():
        if isinstance(value, Mapping) and value and isinstance(base.get(key), dict):  # {} replaces
            _merge(base[key], value)
        else:
            base[key] = value
    return base


def default_config(**overrides) -> dict:
    """The reproduction's configuration, overridden (``recipes/config/reproduce.yaml`` holds the same values)."""
    return _merge(copy.deepcopy(_DEFAULTS), overrides)


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomically(path, obj, default=float)  # two runs may share a results folder


def _check(cfg: Mapping) -> None:
    for m in cfg["methods"]:
        check_method(m)
    for f in cfg["furniture"]:
        check_furniture(f)
    if "heuristic" not in cfg["methods"]:
        raise ValueError("the methods must include 'heuristic': AR is normalized by its return")
    if not cfg["seeds"]:
        raise ValueError("give at least one training seed")
    for m in cfg["ensembles"]:  # those not in methods are not run
        if check_method(m) not in LEARNED_METHODS:
            raise ValueError(f"ensembles names {m!r}: only learned methods {list(LEARNED_METHODS)} deploy as ensembles")
    ignored_entries(cfg["train"]["ignore"])
    squashed_entries(cfg["train"]["squash"])
    check_frame(cfg["train"]["frame"])


def _dataset_steps(cfg: Mapping):
    from torchrl_test.data import collect_dataset

    d = cfg["dataset"]
    path = Path(d["path"])
    kwargs = {"num_segments": d.get("num_segments")} if d.get("num_episodes") is None else {"num_episodes": d["num_episodes"]}
    (target, value), = kwargs.items()
    if (path / "manifest.json").exists():
        from torchrl_test.data.dataset import read_manifest

        # raises on another schema version; a dataset of another configuration is refused below
        manifest = read_manifest(path)
        stored = manifest["config"].get(target)
        if stored is not None and value is not None and value > stored:
            _log(f"dataset {path} holds {target}={stored}: extending its collection to {value}")
        elif manifest["status"] != "complete":
            _log(f"dataset {path} is unfinished: resuming its collection")
    else:
        _log(f"collecting the dataset into {path}")
    rb = collect_dataset(path, seed=d["seed"], num_workers=d["num_workers"], progress=cfg["progress"],
                         heuristic=dict(d.get("heuristic") or {}), task=dict(d.get("task") or {}), **kwargs)
    return rb[:]


def _dataset_schema(cfg: Mapping) -> int:
    from torchrl_test.data.dataset import read_manifest

    return int(read_manifest(cfg["dataset"]["path"])["schema_version"])


def _eval_path(root: Path, method: str, furniture: str, seed: int | tuple[int, ...], noise_cm: float = 0.0) -> Path:
    noise = f"__noise{noise_cm:g}" if noise_cm else ""
    return root / "eval" / f"{method}__{furniture}{noise}__{_policy_name(seed)}.json"


def _policy_name(seed: int | tuple[int, ...], sep: str = "") -> str:
    """``seed<s>``, or ``ensemble<s1>-<s2>-...`` for a tuple of seeds deployed as one policy."""
    return f"ensemble{sep}{'-'.join(map(str, seed))}" if isinstance(seed, tuple) else f"seed{sep}{seed}"


def _ensemble_key(method: str) -> str:
    return f"{method}_ensemble"


def _row_labels(cfg: Mapping) -> dict:
    """Table 1's row keys and labels, in order: each ensemble right after its method."""
    labels = {}
    for m, label in METHODS.items():
        labels[m] = label
        if m in cfg["ensembles"] and m in cfg["methods"] and len(cfg["seeds"]) > 1:
            labels[_ensemble_key(m)] = f"{label}, ensemble of seeds {', '.join(map(str, cfg['seeds']))}"
    return labels


def _heuristic_config(cfg: Mapping):
    """The heuristic row's config: the demonstrator's pace (``dataset.heuristic``), without its noise."""
    from torchrl_test.data.heuristics import pace_config

    return pace_config(cfg["dataset"].get("heuristic"))


def _heuristic_pace(cfg: Mapping) -> dict:
    """The pace fields of :func:`_heuristic_config`, as its evaluation files record them."""
    from torchrl_test.data.heuristics import PACE_FIELDS

    pace = _heuristic_config(cfg)
    return {k: getattr(pace, k) for k in PACE_FIELDS}


def _policy(cfg: Mapping, method: str, root: Path, seed: int | tuple[int, ...], furniture: str):
    """The policy of ``method``'s training ``seed``, or the ensemble of a tuple of seeds (the heuristic: its seed)."""
    if method == "heuristic":
        from torchrl_test.data.heuristics import HeuristicPolicy

        return HeuristicPolicy(furniture, seed=seed, config=_heuristic_config(cfg))
    if isinstance(seed, tuple):
        return load_policy([root / "checkpoints" / f"{method}_seed{s}.pt" for s in seed])
    return load_policy(root / "checkpoints" / f"{method}_seed{seed}.pt")


def _recorded_as_asked(cfg: Mapping, done: Mapping, method: str, states: list) -> bool:
    """Whether an evaluation file holds ``states`` (and, for the heuristic, today's pace)."""
    recorded = done.get("initial_states")
    same_states = (recorded == json.loads(json.dumps(states)) if recorded is not None
                   else len(done["episodes"]) == len(states))  # files of older versions: the count
    if method != "heuristic":
        return same_states
    # files of older versions ran the conservative default pace
    return same_states and done.get("heuristic_pace", _heuristic_pace({"dataset": {}})) == _heuristic_pace(cfg)


def _evaluate(cfg, root, method, furniture, seed, states, noise_cm=0.0) -> None:
    path = _eval_path(root, method, furniture, seed, noise_cm)
    if path.exists():
        if _recorded_as_asked(cfg, json.loads(path.read_text()), method, states):
            return
        _log(f"{path.name} was evaluated on other initial states or another heuristic pace: redoing it")
    start = time.perf_counter()
    # The heuristic's "seed" is its random generator's; a learned policy's is its training seed.
    env_seed = cfg["eval"]["env_seed"] + (1000 * seed if method == "heuristic" else 0)
    name = _policy_name(seed, sep=" ")
    episodes = evaluate_policy(_policy(cfg, method, root, seed, furniture), furniture, states, seed=env_seed,
                               vision_noise=noise_cm / 100.0 if noise_cm else None,
                               progress=f"{method} {furniture} {name}" + (f" noise {noise_cm}cm" if noise_cm else "")
                               if cfg["progress"] else False)
    seconds = time.perf_counter() - start
    pace = {"heuristic_pace": _heuristic_pace(cfg)} if method == "heuristic" else {}
    ensemble = {"ensemble": True, "seed": list(seed)} if isinstance(seed, tuple) else {"seed": seed}
    _write_json(path, {"method": method, "furniture": furniture, **ensemble, "noise_cm": noise_cm,
                       "seconds": seconds, "initial_states": states, **pace, "episodes": episodes})
    asr = np.mean([e["success"] for e in episodes])
    steps = np.mean([e["steps"] for e in episodes])
    _log(f"eval {method} {furniture} {name} noise {noise_cm}cm: ASR {asr:.2f} AS {steps:.1f} ({seconds:.0f} s)")


def load_evaluations(results_dir: str | Path) -> list[dict]:
    """Every evaluation file of a results folder."""
    root = Path(results_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no results folder {root}: run recipes/reproduce.py first")
    files = sorted((root / "eval").glob("*.json"))
    if not files:
        raise FileNotFoundError(f"results folder {root} holds no evaluation (eval/*.json): run recipes/reproduce.py")
    return [json.loads(f.read_text()) for f in files]


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_report(cfg: Mapping) -> dict:
    """Tables (Markdown + CSV) and the bar plot from the evaluation files of ``cfg["results_dir"]``."""
    root = Path(cfg["results_dir"])
    if not root.is_dir():
        raise FileNotFoundError(f"no results folder {root}: run recipes/reproduce.py first")
    records = load_evaluations(root)
    table1: dict = {}
    noise: dict = {}
    labels = _row_labels(cfg)
    for r in records:
        if r["method"] not in cfg["methods"] or r["furniture"] not in cfg["furniture"]:
            continue
        if r.get("ensemble"):  # only the ensemble of this configuration's seeds
            key = _ensemble_key(r["method"])
            if key in labels and not r["noise_cm"] and r["seed"] == list(cfg["seeds"]):
                table1.setdefault((key, r["furniture"]), []).extend(r["episodes"])
            continue
        if r["noise_cm"]:
            if r["method"] == cfg["noise"]["method"] and r["furniture"] == "square_table":
                noise.setdefault(float(r["noise_cm"]), []).extend(r["episodes"])
        else:
            table1.setdefault((r["method"], r["furniture"]), []).extend(r["episodes"])
    references = {}
    for f in cfg["furniture"]:
        eps = table1.get(("heuristic", f))
        if not eps:
            raise FileNotFoundError(f"{root}: no heuristic evaluation on {f!r}, which AR is normalized by")
        references[f] = float(np.mean([e["return"] for e in eps]))
    rows = table1_rows(table1, references, cfg["furniture"], labels=labels)
    (root / "table1.md").write_text(markdown_table1(rows, cfg["furniture"]))
    write_csv(rows, root / "table1.csv")
    out = {"table1": rows, "references": references}
    if "square_table" in cfg["furniture"] and (cfg["noise"]["method"], "square_table") in table1:
        noise[0.0] = table1[(cfg["noise"]["method"], "square_table")]
        if len(noise) > 1:
            rows2 = table2_rows(noise, references["square_table"])
            (root / "table2.md").write_text(markdown_table2(rows2))
            write_csv(rows2, root / "table2.csv")
            out["table2"] = rows2
    plotted = [r for r in rows if r["key"] in ("lstm_gmm", "test_wo_stm", "test_wo_tepo", "test", "heuristic")
               or r["key"] == "bc_gsa"]
    if "square_table" in cfg["furniture"]:
        barplot_steps_per_skill(plotted, root / "barplot_steps_per_skill.png", "square_table")
    return out


def skill_embeddings(policy, rollout) -> np.ndarray:
    """TEST's skill-token embeddings (``"hidden"``) along one episode ``rollout`` of any policy.

    The episode's observations, skills, actions and reward-to-go (suffix sums of its rewards) are
    laid out as ``policy``'s context windows and read by its deployed actor (standardization and
    frame as in deployment), so heuristic trajectories (which visit every skill) can be embedded
    as well as TEST's own.
    """
    from torchrl_test.trainers import ContextWindows

    if "hidden" not in policy.actor.out_keys:
        raise ValueError(f"the policy's actor writes {policy.actor.out_keys}, no 'hidden' skill-token embedding "
                         "(a TEST-family checkpoint has one)")
    steps = rollout.select("observation", "skill", "action", "timestep").clone()
    reward = rollout.get(("next", "reward")).reshape(-1, 1)
    steps.set("return_to_go", reward.flip(0).cumsum(0).flip(0))
    steps.set("episode", torch.zeros(steps.shape[0], dtype=torch.long))
    windows = ContextWindows(steps, policy.context_length, 1)[torch.arange(steps.shape[0])]
    with torch.no_grad():
        hidden = policy.actor(windows)["hidden"][:, -1]
    return hidden.numpy()


def _tsne(cfg, root: Path, states: Mapping[str, list]) -> None:
    path = root / "tsne_skills.png"
    n = int(cfg["figures"]["tsne_episodes"])
    if path.exists() or n <= 0 or "test" not in cfg["methods"]:
        return
    policy = load_policy(root / "checkpoints" / f"test_seed{cfg['seeds'][0]}.pt")
    embeddings, skills, furniture, source = [], [], [], []
    for f in cfg["furniture"]:
        for name, actor in (("heuristic", _policy(cfg, "heuristic", root, 0, f)), ("test", policy)):
            for e in evaluate_policy(actor, f, states[f][:n], seed=cfg["eval"]["env_seed"], progress=False,
                                     keep_keys=["observation", "skill", "action", "timestep", ("next", "reward")]):
                rollout = e["rollout"]
                embeddings.append(skill_embeddings(policy, rollout))
                skills.append(rollout["skill"].numpy())
                furniture += [f] * rollout.shape[0]
                source += [name] * rollout.shape[0]
    embeddings, skills = np.concatenate(embeddings), np.concatenate(skills)
    np.savez(root / "tsne_skills.npz", embeddings=embeddings, skills=skills, furniture=np.asarray(furniture),
             source=np.asarray(source))
    plot_tsne(tsne_embedding(embeddings, seed=0), skills, furniture, path, source=source)
    _log(f"wrote {path}")


def _videos(cfg, root: Path, states: Mapping[str, list]) -> None:
    if not cfg["figures"]["videos"]:
        return
    from torchrl_test.envs.rendering import record_episode
    from torchrl_test.evaluation.policy import make_eval_env

    for method in ("test", "heuristic"):
        if method not in cfg["methods"]:
            continue
        for f in cfg["furniture"]:
            target = root / "videos" / f"{method}_{f}"
            if list(target.parent.glob(target.name + ".*")):
                continue
            env = make_eval_env(f, initial_states=states[f][:1], seed=cfg["eval"]["env_seed"])
            written, _ = record_episode(env, _policy(cfg, method, root, cfg["seeds"][0], f), target.with_suffix(".mp4"))
            env.close()
            _log(f"wrote {written}")


#: What a results folder's checkpoints were trained with. Invocations sharing a folder may differ
#: in the rest (methods, seeds, ensembles, noise levels, figures; an evaluation on other initial
#: states is redone) and in the fields of _FREE.
_EXPERIMENT, _FREE = ("dataset", "train", "models"), {"dataset.path", "dataset.num_workers"}


def _flat(tree: Mapping, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _check_results_dir(cfg: Mapping, root: Path) -> None:
    """Refuse a folder whose summary records another experiment: its checkpoints would pass for this one's."""
    path = root / "summary.json"
    if not path.exists():
        return

    def experiment(config: Mapping) -> dict:
        return {k: v for k, v in _flat({k: config.get(k, {}) for k in _EXPERIMENT}).items() if k not in _FREE}

    before = experiment(json.loads(path.read_text()).get("config", {}))
    now = experiment(json.loads(json.dumps(cfg, default=float)))  # as the summary reads back
    differ = sorted(k for k in before.keys() | now.keys() if before.get(k) != now.get(k))
    if differ:
        changes = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in differ)
        raise ValueError(f"{root} holds the results of another configuration ({changes}; recorded in {path}): its "
                         "checkpoints and evaluations would be reused as this run's. Choose another results_dir, "
                         "or pass the recorded values")


def run_pipeline(cfg: Mapping) -> dict:
    """Run every stage of ``cfg`` (see :func:`default_config`), skipping finished ones; returns the report.

    A results folder holds one experiment: a configuration that differs from the one its
    ``summary.json`` records in the dataset, training or models raises ``ValueError``.
    """
    cfg = default_config(**dict(cfg))
    _check(cfg)
    torch.set_num_threads(int(cfg["threads"]))
    root = Path(cfg["results_dir"])
    _check_results_dir(cfg, root)
    root.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    commit = _git_commit()  # the code this invocation runs
    t0 = time.perf_counter()

    learned = [m for m in cfg["methods"] if m in LEARNED_METHODS]
    pending = [(m, s) for m in learned for s in cfg["seeds"] if not (root / "checkpoints" / f"{m}_seed{s}.pt").exists()]
    if pending or cfg["noise"]["method"] not in (*learned, "heuristic"):
        steps = _dataset_steps(cfg)
        timings["dataset_s"] = time.perf_counter() - t0
        t = cfg["train"]
        shared = dict(ignore=ignored_entries(t["ignore"]), squash=squashed_entries(t["squash"]),
                      frame=t["frame"], standardize_actions=bool(t["standardize_actions"]),
                      ema_decay=None if t.get("ema_decay") is None else float(t["ema_decay"]),
                      history_dropout=float(t.get("history_dropout") or 0.0),
                      dataset_schema=_dataset_schema(cfg))  # the same for every training
        for i, (m, s) in enumerate(pending):
            start = time.perf_counter()
            _log(f"train {m} seed {s} ({i + 1}/{len(pending)}, {t['num_batches']} batches)")
            train_method(m, steps, root / "checkpoints" / f"{m}_seed{s}.pt", seed=s, num_batches=t["num_batches"],
                         batch_size=t["batch_size"], context_length=t["context_length"], lr=t["lr"],
                         warmup_steps=t["warmup_steps"], model=cfg["models"].get(m, {}),
                         target_quantile=t["target_quantile"], beta=t["beta"], progress=cfg["progress"], **shared)
            _log(f"trained {m} seed {s} in {time.perf_counter() - start:.0f} s")
    timings["train_s"] = time.perf_counter() - t0 - timings.get("dataset_s", 0.0)

    t1 = time.perf_counter()
    e = cfg["eval"]
    states = {f: initial_state_list(f, e["episodes"], e["state_seed"]) for f in cfg["furniture"]}
    # the heuristic first (AR's reference), then TEST, then the others: a partial run reports early
    order = sorted(cfg["methods"], key=lambda m: (m != "heuristic", m != "test"))
    rows = _row_labels(cfg)
    for m in order:
        for f in cfg["furniture"]:
            for s in cfg["seeds"]:
                _evaluate(cfg, root, m, f, s, states[f])
            if _ensemble_key(m) in rows:
                _evaluate(cfg, root, m, f, tuple(cfg["seeds"]), states[f])
    nm = cfg["noise"]["method"]
    if "square_table" in cfg["furniture"] and nm in cfg["methods"]:
        for level in cfg["noise"]["levels_cm"]:
            for s in cfg["seeds"]:
                _evaluate(cfg, root, nm, "square_table", s, states["square_table"], noise_cm=float(level))
    timings["eval_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    report = write_report(cfg)
    _tsne(cfg, root, states)
    _videos(cfg, root, states)
    timings["figures_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    summary_path = root / "summary.json"
    previous = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    # invocations that share a folder may run different methods: each run records its own
    runs = previous.get("runs", []) + [{"commit": commit, "methods": list(cfg["methods"]), "timings": timings,
                                        "date": time.strftime("%Y-%m-%d %H:%M:%S")}]
    _write_json(summary_path, {"config": cfg, "runs": runs, "references": report["references"]})
    print((root / "table1.md").read_text())
    if (root / "table2.md").exists():
        print((root / "table2.md").read_text())
    _log(f"done in {timings['total_s']:.0f} s; results in {root}")
    return report
