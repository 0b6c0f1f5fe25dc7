"""The ``make_*`` factories and helpers the recipes share (TorchRL's sota-implementations style).

Configurations are the Hydra configs of ``recipes/config/`` (:func:`load_config` composes one
outside a ``@hydra.main``, as the tests and the demo do); ``training.yaml`` holds the training
sections every learned method reads (:func:`training_sections`), ``dataset/*.yaml`` the dataset.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDictBase

from torchrl_test._atomic import write_json_atomically
from torchrl_test.data import collect_dataset, load_dataset, read_manifest
from torchrl_test.data.heuristics import HeuristicConfig, HeuristicPolicy
from torchrl_test.data.samplers import every_window
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs.family import DEVELOPMENT_SEEDS, FurnitureRanges, furniture_family
from torchrl_test.envs.rendering import record_episode
from torchrl_test.evaluation import (
    RAW_OBSERVATION_KEY,
    evaluate_policy,
    import_furniture_modules,
    make_eval_env,
    return_steps_correlation,
)
from torchrl_test.evaluation.figures import TSNE_FILES, barplot_skill_steps, tsne_figures
from torchrl_test.evaluation.report import (
    markdown_sweep,
    markdown_table1,
    markdown_table2,
    plot_return_vs_steps,
    plot_sweep,
    sweep_rows,
    table1_rows,
    table2_rows,
    write_csv,
)
from torchrl_test.methods import CONFIG_SECTIONS, METHODS, get_method, load_policy
from torchrl_test.modules import TESTModel
from torchrl_test.transforms import suffix_sum

CONFIG_DIR = Path(__file__).resolve().parent / "config"

__all__ = ["CONFIG_DIR", "as_dict", "dataset_pieces", "furniture_ranges", "check_max_steps", "check_results_dir", "checkpoint_path", "collection_sessions", "ensemble_key",
           "eval_path", "evaluate_one", "git_commit", "load_config", "load_evaluations", "load_furniture_modules", "log",
           "make_dataset", "make_heuristic", "make_policy", "markdown_stages",
           "heuristic_config", "policy_name", "row_labels", "skill_embeddings", "stage", "sweep_targets", "target_kwargs",
           "training_sections", "tsne_figure", "videos",
           "write_json", "write_report"]


def load_config(name: str, overrides: Sequence[str] = ()) -> dict:
    """The config ``recipes/config/<name>.yaml`` composed with Hydra ``overrides``, as a plain dict."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(name, overrides=list(overrides))
    return as_dict(cfg)


def as_dict(cfg) -> dict:
    """A Hydra config as a plain, resolved dict (without its ``hydra`` section)."""
    config = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    config.pop("hydra", None)
    return config


def load_furniture_modules(cfg: Mapping) -> list:
    """Import the config's ``furniture_module`` (a module name, a list of them, or null) before any
    furniture name is read, so the pieces those modules register can be named
    (``python -m recipes.evaluate furniture_module=my_pieces furniture=[my_leg]``); a module that
    cannot be imported is an error naming ``furniture_module`` and the module."""
    modules = cfg.get("furniture_module") if isinstance(cfg, Mapping) else None
    if modules is not None and not isinstance(modules, str):
        modules = list(OmegaConf.to_container(modules) if OmegaConf.is_config(modules) else modules)
    return import_furniture_modules(modules, field="furniture_module")


def check_max_steps(value, field: str = "max_steps") -> int | None:
    """``value`` if it is null (the env's own episode cap) or an integer >= 1, else a ``ValueError`` naming ``field``."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{field} must be null (the env's own episode cap) or an integer >= 1, got {value!r}")
    return value


def training_sections(cfg: Mapping) -> dict:
    """The sections of ``cfg`` that :func:`~torchrl_test.methods.train_method` reads."""
    return {name: cfg[name] for name in CONFIG_SECTIONS if name in cfg}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


@contextlib.contextmanager
def stage(stages: list | None, name: str):
    """Time the block as the stage ``name`` of a run.

    Yields the stage's record ``{"stage": name, "seconds": ..., "reused": False}``, which joins
    ``stages`` (None: nothing is recorded) with the block's wall time when the block ends without
    an error. A block that finds its output on disk and does no work sets ``record["reused"] =
    True``; a block may add entries of its own (the dataset's ``collection_s``).
    """
    record = {"stage": name, "seconds": 0.0, "reused": False}
    start = time.perf_counter()
    yield record
    record["seconds"] = round(time.perf_counter() - start, 3)
    if stages is not None:
        stages.append(record)


def markdown_stages(stages: Sequence[Mapping], total_s: float) -> str:
    """A run's ``stages`` (:func:`stage`'s records) as a Markdown table, and the run's total wall time."""
    lines = ["| Stage | Wall time (s) | Reused |", "|---|---|---|"]
    for s in stages:
        reused = "yes" if s["reused"] else "no"
        if s.get("collection_s") is not None:
            reused += f" (its collection: {s['collection_s']:.0f} s)"
        lines.append(f"| {s['stage']} | {s['seconds']:.1f} | {reused} |")
    done = sum(1 for s in stages if s["reused"])
    return "\n".join(lines) + f"\n\nTotal: {total_s:.0f} s ({len(stages)} stages, {done} reused from disk).\n"


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomically(path, obj, default=float)  # two runs may share a results folder


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def dataset_pieces(dataset: Mapping):
    """The piece a ``dataset/*.yaml`` config collects (its ``furniture``), or the list of its
    generated family's pieces (``family: {first_seed, pieces}`` over ``ranges``, development
    seeds only)."""
    family = dataset.get("family")
    if not family:
        return dataset.get("furniture") or "square_table"
    first, count = int(family["first_seed"]), int(family["pieces"])
    if count < 1:
        raise ValueError(f"dataset.family.pieces must be >= 1, got {count}")
    if first not in DEVELOPMENT_SEEDS or first + count - 1 not in DEVELOPMENT_SEEDS:
        raise ValueError(f"dataset.family seeds {first}-{first + count - 1} leave the development range "
                         f"{DEVELOPMENT_SEEDS.start}-{DEVELOPMENT_SEEDS.stop - 1}: the report pieces never go into data")
    return furniture_family(range(first, first + count), furniture_ranges(dataset.get("ranges")))


def furniture_ranges(overrides) -> FurnitureRanges:
    """:class:`~torchrl_test.envs.family.FurnitureRanges` with a config's ``ranges`` overrides
    (lists, as Hydra hands them over, become the ranges' tuples)."""
    return FurnitureRanges(**{k: tuple(v) if isinstance(v, list) else v for k, v in dict(overrides or {}).items()})


def make_dataset(dataset: Mapping, *, num_workers: int = 1, progress: bool = True,
                 collect: bool = True) -> tuple[TensorDictBase, int | None]:
    """The flat ``[N]`` steps of the dataset ``dataset`` (a ``dataset/*.yaml`` config) in memory
    and its schema version (None: synthetic trajectories).

    With ``collect``, a missing or unfinished dataset is collected or resumed, and one asked for
    a larger target is extended; without, the finished dataset at ``dataset.path`` is read as it
    is (whatever its size), and a missing or unfinished one is an error that says how to collect it.
    """
    if dataset.get("synthetic"):
        return synthetic_trajectories(int(dataset["num_episodes"]), seed=int(dataset["seed"])), None
    path = Path(dataset["path"])
    if not collect:
        if not (path / "manifest.json").exists():
            raise FileNotFoundError(f"no dataset at {path}: collect it with `python -m recipes.collect "
                                    f"dataset.path={path}` (or pass dataset.path= of an existing one)")
        manifest = read_manifest(path)  # raises on another schema version
        if manifest["status"] != "complete":
            raise ValueError(f"the dataset at {path} is unfinished: finish it with `python -m recipes.collect "
                             f"dataset.path={path}` (it resumes)")
        return load_dataset(path)[:], int(manifest["schema_version"])
    target = {"num_segments": dataset.get("num_segments")} if dataset.get("num_episodes") is None else {
        "num_episodes": dataset["num_episodes"]}
    (name, value), = target.items()
    if (path / "manifest.json").exists():
        manifest = read_manifest(path)  # raises on another schema version
        stored = manifest["config"].get(name)
        if stored is not None and value is not None and value > stored:
            log(f"dataset {path} holds {name}={stored}: extending its collection to {value}")
        elif manifest["status"] != "complete":
            log(f"dataset {path} is unfinished: resuming its collection")
    else:
        log(f"collecting the dataset into {path}")
    rb = collect_dataset(path, furniture=dataset_pieces(dataset), seed=int(dataset["seed"]),
                         episodes_per_piece=int(dataset.get("episodes_per_piece") or 1),
                         num_workers=num_workers, progress=progress, heuristic=dict(dataset.get("heuristic") or {}),
                         task=dict(dataset.get("task") or {}), max_steps=dataset.get("max_steps"),
                         vision_noise=dataset.get("vision_noise"), **target)
    return rb[:], int(read_manifest(path)["schema_version"])


def collection_sessions(dataset: Mapping) -> tuple[int, float | None]:
    """How many collection sessions the manifest of the dataset ``dataset`` (a ``dataset/*.yaml``
    config) records, and their seconds in all (the collection's wall time); ``(0, None)`` for
    synthetic trajectories or a dataset not collected yet."""
    path = None if dataset.get("synthetic") else Path(dataset["path"]) / "manifest.json"
    if path is None or not path.exists():
        return 0, None
    sessions = json.loads(path.read_text()).get("sessions", [])
    return len(sessions), round(sum(float(s["seconds"]) for s in sessions), 3)


def _collector_config(dataset: Mapping) -> HeuristicConfig:
    """The :class:`HeuristicConfig` that :func:`make_dataset` collects ``dataset`` with."""
    return HeuristicConfig(**dict(dataset.get("heuristic") or {}))


def make_heuristic(dataset: Mapping, furniture: str, seed: int = 0, **kwargs) -> HeuristicPolicy:
    """The heuristic row's policy: the demonstrator that collects ``dataset``, with all its randomness."""
    return HeuristicPolicy(furniture, seed=seed, config=_collector_config(dataset), **kwargs)


def heuristic_config(dataset: Mapping) -> dict:
    """The config of :func:`make_heuristic`'s demonstrator, as its evaluation files record it."""
    return asdict(_collector_config(dataset))


def policy_name(seed: int | tuple[int, ...], sep: str = "") -> str:
    """``seed<s>``, or ``ensemble<s1>-<s2>-...`` for a tuple of seeds deployed as one policy."""
    return f"ensemble{sep}{'-'.join(map(str, seed))}" if isinstance(seed, tuple) else f"seed{sep}{seed}"


def checkpoint_path(root: Path, method: str, seed: int, kind: str = "policy") -> Path:
    """A learned method's policy checkpoint (``kind="policy"``) or trainer checkpoint (``"trainer"``)."""
    return root / "checkpoints" / (f"{method}_seed{seed}.pt" if kind == "policy" else f"{method}_seed{seed}.trainer.pt")


def eval_path(root: Path, method: str, furniture: str, seed: int | tuple[int, ...], noise_cm: float = 0.0,
              target: str | None = None) -> Path:
    noise = f"__noise{noise_cm:g}" if noise_cm else ""
    tag = f"__{target}" if target else ""
    return root / "eval" / f"{method}__{furniture}{noise}{tag}__{policy_name(seed)}.json"


def sweep_targets(cfg: Mapping) -> list[str]:
    """The return-to-go sweep's targets, as its evaluation files name them: ``q<quantile>`` for
    ``R_0`` at each quantile of the segment returns (Table 1's ``policy.target_quantile`` first
    among them), then ``held`` (the return input held at Table 1's ``R_0``) if asked."""
    sweep = cfg["return_sweep"]
    quantiles = sorted({float(q) for q in sweep["quantiles"]} | {float(cfg["policy"]["target_quantile"])})
    return [f"q{q:g}" for q in quantiles] + (["held"] if sweep["held"] else [])


def target_kwargs(target: str | None) -> dict:
    """:func:`~torchrl_test.methods.load_policy`'s arguments for a sweep target of :func:`sweep_targets`."""
    if target is None:
        return {}
    if target == "held":
        return {"hold_return": True}
    if target.startswith("q"):
        return {"target_quantile": float(target[1:])}
    raise ValueError(f"unknown return-to-go target {target!r}: q<quantile> or held")


def make_policy(cfg: Mapping, root: Path, method: str, seed: int | tuple[int, ...], furniture: str,
                target: str | None = None, **kwargs):
    """The policy of ``method``'s training ``seed`` (a tuple of seeds: their ensemble; the
    heuristic: the demonstrator seeded ``seed``), at the return-to-go ``target`` of the sweep
    (:func:`sweep_targets`; None: the checkpoint's)."""
    kwargs = {**target_kwargs(target), **kwargs}
    if not get_method(method).learned:
        return make_heuristic(cfg["dataset"], furniture, seed=seed)
    seeds = seed if isinstance(seed, tuple) else (seed,)
    paths = [checkpoint_path(root, method, s) for s in seeds]
    return load_policy(paths if isinstance(seed, tuple) else paths[0], **kwargs)


#: The sections of a results folder's summary that define its experiment (besides ``dataset``).
_EXPERIMENT = ("dataset", *CONFIG_SECTIONS)
#: Fields that leave the experiment as it is (``train.compile``: how the loss runs, the same loss to
#: float tolerance; each checkpoint records whether it was compiled).
_FREE = {"dataset.path", "train.compile"}


def _flat(tree: Mapping, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def check_results_dir(cfg: Mapping, root: Path) -> None:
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


def skill_embeddings(policy, rollout: TensorDictBase, token: str = "observation") -> np.ndarray:
    """A TEST-family policy's per-step encoder embeddings ``[T, D]`` at ``token`` along one episode ``rollout``.

    ``token`` is one of :meth:`~torchrl_test.modules.TESTModel.embeddings`'s: ``"observation"``
    (the step's last observation token: it does not read the current step's skill label) or
    ``"skill"`` (the skill token the STM and TEPO heads read, ``"hidden"``: it reads the label).
    Of an ensemble policy, the first member's.

    The episode (of any policy: the heuristic's, rolled out in the cell's own observations, or
    the policy's own, whose rollout holds them under
    :data:`~torchrl_test.evaluation.RAW_OBSERVATION_KEY`) is laid out as the policy's context
    windows, one ending at every step, with the reward-to-go of its rewards, read through the
    policy's transforms and the encoder of its actor's :class:`~torchrl_test.modules.TESTModel`.
    """
    if "hidden" not in policy.actor.out_keys:
        raise ValueError(f"the policy's actor writes {policy.actor.out_keys}, no 'hidden' skill-token embedding "
                         "(a TEST-family checkpoint has one)")
    observations = RAW_OBSERVATION_KEY if RAW_OBSERVATION_KEY in rollout.keys() else "observation"
    steps = rollout.select(observations, "skill", "action", "timestep").clone()
    if observations != "observation":  # the policy's own episode: its actions are the transformed ones
        steps.rename_key_(observations, "observation")
        steps.set("action", _executed_actions(policy, rollout))
    steps.set("return_to_go", suffix_sum(rollout.get(("next", "reward")).reshape(1, -1, 1)).reshape(-1, 1))
    steps.set("episode", torch.zeros(steps.shape[0], dtype=torch.long))
    windows = every_window(steps, policy.context_length)
    windows = policy.env_transform(windows) if policy.env_transform is not None else windows
    model = next(m for m in policy.actor.modules() if isinstance(m, TESTModel))
    with torch.no_grad():
        hidden = model.embeddings(windows, token=token)[:, -1]
    return hidden.numpy()


def _executed_actions(policy, rollout: TensorDictBase) -> torch.Tensor:
    """The cell's actions of a rollout in a policy's transformed env (its inverse transforms applied)."""
    td = rollout.select("action", *[k for k in ("frame_rotation",) if k in rollout.keys()])
    return policy.env_transform.inv(td).get("action")  # a Compose inverts in reverse order


def evaluate_one(cfg: Mapping, root: Path, method: str, furniture: str, seed: int | tuple[int, ...], states: list,
                 noise_cm: float = 0.0, target: str | None = None, stages: list | None = None) -> None:
    """Evaluate ``method``'s ``seed`` (or ensemble) on ``furniture``'s ``states`` (at the
    return-to-go ``target`` of the sweep) into its file, unless the file holds these states (and,
    for the heuristic, this config) already; timed as the :func:`stage` ``eval <label>`` of ``stages``."""
    path = eval_path(root, method, furniture, seed, noise_cm, target)
    learned = get_method(method).learned
    max_steps = cfg["eval"].get("max_steps")
    name = policy_name(seed, sep=" ")
    label = f"{method} {furniture} {name}" + (f" noise {noise_cm}cm" if noise_cm else "") + (f" {target}" if target else "")
    asked = {"initial_states": json.loads(json.dumps(states))}
    if max_steps is not None:  # null: the env's own cap, as files without the entry were evaluated
        asked["max_steps"] = int(max_steps)
    if not learned:
        asked["heuristic_config"] = json.loads(json.dumps(heuristic_config(cfg["dataset"]), default=float))
    with stage(stages, f"eval {label}") as record:
        if path.exists():
            done = json.loads(path.read_text())
            if all(done.get(k) == v for k, v in asked.items()):
                record["reused"] = True
                return
            log(f"{path.name} was evaluated on other initial states or another heuristic config: redoing it")
        start = time.perf_counter()
        # The heuristic's "seed" is its random generator's; a learned policy's is its training seed.
        env_seed = cfg["eval"]["env_seed"] + (0 if learned else 1000 * seed)
        episodes = evaluate_policy(make_policy(cfg, root, method, seed, furniture, target), furniture, states,
                                   seed=env_seed, vision_noise=noise_cm / 100.0 if noise_cm else None,
                                   max_steps=max_steps, progress=label if cfg["progress"] else False)
        seconds = time.perf_counter() - start
        ensemble = {"ensemble": True, "seed": list(seed)} if isinstance(seed, tuple) else {"seed": seed}
        write_json(path, {"method": method, "furniture": furniture, **ensemble, "noise_cm": noise_cm, "target": target,
                          "seconds": seconds, **asked, "episodes": episodes})
    asr = np.mean([e["success"] for e in episodes])
    steps = np.mean([e["steps"] for e in episodes])
    log(f"eval {label}: ASR {asr:.2f} AS {steps:.1f} ({seconds:.0f} s)")


def ensemble_key(method: str) -> str:
    return f"{method}_ensemble"


def row_labels(cfg: Mapping) -> dict:
    """Table 1's row keys and labels, in order: each ensemble right after its method."""
    labels = {}
    for name, spec in METHODS.items():
        labels[name] = spec.label
        if name in cfg["ensembles"] and name in cfg["methods"] and len(cfg["seeds"]) > 1:
            labels[ensemble_key(name)] = f"{spec.label}, ensemble of seeds {', '.join(map(str, cfg['seeds']))}"
    return labels


def load_evaluations(root: Path) -> list[dict]:
    """Every evaluation file of a results folder."""
    files = sorted((root / "eval").glob("*.json")) if root.is_dir() else []
    if not files:
        raise FileNotFoundError(f"results folder {root} holds no evaluation (eval/*.json): run python -m recipes.reproduce")
    return [json.loads(f.read_text()) for f in files]


def write_report(cfg: Mapping, root: Path) -> dict:
    """Table 1 and Table 2 (Markdown + CSV), the per-skill bar plot and the return/steps
    correlation (``correlation.md``, ``return_vs_steps.png``) from the evaluation files of ``root``."""
    table1: dict = {}  # (row key, furniture) -> {seed: episodes}; an ensemble's seed is the tuple of its seeds
    noise: dict = {}  # furniture -> noise level -> {seed: episodes}
    labels = row_labels(cfg)
    sweep, returns, targets = cfg["noise"], cfg["return_sweep"], sweep_targets(cfg)
    swept: dict = {}  # sweep target -> {seed: episodes}
    for r in load_evaluations(root):
        if r["method"] not in cfg["methods"] or r["furniture"] not in cfg["furniture"]:
            continue
        seed = tuple(r["seed"]) if isinstance(r["seed"], list) else r["seed"]
        if r.get("target"):  # the return-to-go sweep
            if r["method"] == returns["method"] and r["furniture"] == returns["furniture"] and r["target"] in targets:
                swept.setdefault(r["target"], {}).setdefault(seed, []).extend(r["episodes"])
        elif r.get("ensemble"):  # only the ensemble of this configuration's seeds
            key = ensemble_key(r["method"])
            if key in labels and not r["noise_cm"] and r["seed"] == list(cfg["seeds"]):
                table1.setdefault((key, r["furniture"]), {}).setdefault(seed, []).extend(r["episodes"])
        elif r["noise_cm"]:
            if r["method"] == sweep["method"] and r["furniture"] in sweep["furniture"]:
                levels = noise.setdefault(r["furniture"], {})
                levels.setdefault(float(r["noise_cm"]), {}).setdefault(seed, []).extend(r["episodes"])
        else:
            table1.setdefault((r["method"], r["furniture"]), {}).setdefault(seed, []).extend(r["episodes"])
    references = {}
    for f in cfg["furniture"]:
        eps = [e for g in table1.get(("heuristic", f), {}).values() for e in g]
        if not eps:
            raise FileNotFoundError(f"{root}: no heuristic evaluation on {f!r}, which AR is normalized by")
        references[f] = float(np.mean([e["return"] for e in eps]))
    rows = table1_rows(table1, references, cfg["furniture"], labels=labels)
    (root / "table1.md").write_text(markdown_table1(rows, cfg["furniture"]))
    write_csv(rows, root / "table1.csv")
    out = {"table1": rows, "references": references}
    rows2 = []
    for f in sweep["furniture"]:  # the config's order
        if f in noise and (sweep["method"], f) in table1:
            rows2 += table2_rows({**noise[f], 0.0: table1[(sweep["method"], f)]}, references[f], furniture=f)
    if rows2:
        (root / "table2.md").write_text(markdown_table2(rows2))
        write_csv(rows2, root / "table2.csv")
        out["table2"] = rows2
    key = (returns["method"], returns["furniture"])
    if swept and key in table1:
        swept[f"q{float(cfg['policy']['target_quantile']):g}"] = table1[key]  # Table 1's row
        ordered = {t: swept[t] for t in targets if t in swept}
        rows3 = sweep_rows(ordered, references[returns["furniture"]])
        (root / "return_sweep.md").write_text(markdown_sweep(rows3))
        write_csv(rows3, root / "return_sweep.csv")
        plot_sweep(rows3, root / "return_sweep.png")
        out["return_sweep"] = rows3
    compared = {k: v for k, v in table1.items() if k[0] in ("test", "heuristic")}
    if compared:
        barplot_skill_steps({k: [e for eps in v.values() for e in eps] for k, v in compared.items()},
                            root / "barplot_skill_steps.png", cfg["furniture"])
    by_furniture = {f: [e for (_, g), seeds in table1.items() if g == f for eps in seeds.values() for e in eps]
                    for f in cfg["furniture"]}
    out["correlation"] = return_steps_correlation(by_furniture)
    lines = ["| Episodes of | Pearson r (return, steps) | Episodes |", "|---|---|---|"]
    for group, c in out["correlation"].items():
        r = f"{c['r']:.3f}" if np.isfinite(c["r"]) else "n/a (constant or < 2 episodes)"
        lines.append(f"| {group.replace('_', ' ')} | {r} | {c['episodes']} |")
    (root / "correlation.md").write_text("All Table 1 rows' episodes; steps as AS counts them (failures at the cap)."
                                         "\n\n" + "\n".join(lines) + "\n")
    plot_return_vs_steps(table1, root / "return_vs_steps.png", labels=labels)
    return out


def tsne_figure(cfg: Mapping, root: Path, states: Mapping[str, list], method: str = "test",
                stages: list | None = None) -> None:
    """The t-SNE figures of ``method``'s encoder along its own and the heuristic's episodes.

    ``tsne_observation.png`` (the main figure) embeds each step's last observation token, which
    does not read the current step's skill label; ``tsne_skill_token.png`` the skill token, which
    reads it (:func:`~torchrl_test.evaluation.figures.tsne_figures`). The embeddings go to
    ``tsne_embeddings.npz``. Timed as the :func:`stage` ``t-SNE figures`` of ``stages``.
    """
    paths = [root / name for name in TSNE_FILES.values()]
    n = int(cfg["figures"]["tsne_episodes"])
    if n <= 0 or method not in cfg["methods"]:
        return
    with stage(stages, "t-SNE figures") as record:
        if all(p.exists() for p in paths):
            record["reused"] = True
            return
        _tsne(cfg, root, states, method, n)


def _tsne(cfg: Mapping, root: Path, states: Mapping[str, list], method: str, n: int) -> None:
    policy = make_policy(cfg, root, method, cfg["seeds"][0], cfg["furniture"][0])
    embeddings, skills, furniture, source = {token: [] for token in TSNE_FILES}, [], [], []
    for f in cfg["furniture"]:
        for name, actor in (("heuristic", make_heuristic(cfg["dataset"], f)), (method, policy)):
            keep = [RAW_OBSERVATION_KEY if name == method else "observation", "skill", "action", "timestep",
                    ("next", "reward"), *(["frame_rotation"] if name == method else [])]
            for e in evaluate_policy(actor, f, states[f][:n], seed=cfg["eval"]["env_seed"], progress=False,
                                     keep_keys=keep):
                rollout = e["rollout"]
                for token, values in embeddings.items():
                    values.append(skill_embeddings(policy, rollout, token=token))
                skills.append(rollout["skill"].numpy())
                furniture += [f] * rollout.shape[0]
                source += [name] * rollout.shape[0]
    embeddings = {token: np.concatenate(values) for token, values in embeddings.items()}
    skills = np.concatenate(skills)
    np.savez(root / "tsne_embeddings.npz", **{f"{token}_token": values for token, values in embeddings.items()},
             skills=skills, furniture=np.asarray(furniture), source=np.asarray(source))
    for path in tsne_figures(embeddings, skills, furniture, root, source=source, seed=0).values():
        log(f"wrote {path}")


def videos(cfg: Mapping, root: Path, states: Mapping[str, list], methods: Sequence[str] = ("test", "heuristic"),
           stages: list | None = None) -> None:
    """One episode video of each of ``methods`` on each furniture (kept when present), each timed
    as the :func:`stage` ``video <method> <furniture>`` of ``stages``."""
    if not cfg["figures"]["videos"]:
        return
    for method in methods:
        if method not in cfg["methods"]:
            continue
        for f in cfg["furniture"]:
            target = root / "videos" / f"{method}_{f}"
            with stage(stages, f"video {method} {f}") as record:
                if list(target.parent.glob(target.name + ".*")):
                    record["reused"] = True
                    continue
                policy = make_policy(cfg, root, method, cfg["seeds"][0], f)
                env = make_eval_env(f, transform=getattr(policy, "env_transform", None), initial_states=states[f][:1],
                                    seed=cfg["eval"]["env_seed"])
                written, _ = record_episode(env, policy, target.with_suffix(".mp4"))
                env.close()
            log(f"wrote {written}")
