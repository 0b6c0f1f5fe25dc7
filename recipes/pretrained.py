"""Ship a reproduction's policy with the package: ``python -m recipes.pretrained [overrides]``.

Copies ``${results_dir}/checkpoints/${method}_seed${seed}.pt`` to
``torchrl_test/methods/pretrained/${name}.pt`` and writes its manifest beside it
(``${name}.json``: method, seed, the dataset's manifest checksum, counts and collection config,
the training record, the reproduction's evaluation of that seed when its files are there, the
code version and the SHA-256 of the checkpoint), which ``load_policy("pretrained:${name}")``
checks before it reads the file. Configuration: ``recipes/config/pretrained.yaml``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

from recipes.utils import (
    as_dict,
    checkpoint_path,
    eval_path,
    git_commit,
    load_furniture_modules,
    log,
)
from torchrl_test import __version__
from torchrl_test._atomic import write_atomically, write_json_atomically
from torchrl_test.data.dataset import read_manifest
from torchrl_test.evaluation import TABLE_FURNITURE
from torchrl_test.methods import read_checkpoint
from torchrl_test.methods.pretrained import PRETRAINED_DIR, file_sha256


def evaluation_record(root: Path, method: str, seed: int) -> dict:
    """Per furniture of the reproduction (its summary's ``furniture``; without a summary, the
    tables' :data:`~torchrl_test.evaluation.TABLE_FURNITURE`), its evaluation of this seed
    (episodes, state seed, ASR, AS), where it exists."""
    summary = root / "summary.json"
    config = json.loads(summary.read_text())["config"] if summary.exists() else {}
    state_seed = config["eval"]["state_seed"] if config else None
    out = {}
    for furniture in config.get("furniture", TABLE_FURNITURE):
        path = eval_path(root, method, furniture, seed)
        if path.exists():
            r = json.loads(path.read_text())
            eps = r["episodes"]
            out[furniture] = {"episodes": len(eps), "state_seed": state_seed,
                              "ASR": float(np.mean([e["success"] for e in eps])),
                              "AS": float(np.mean([e["steps"] for e in eps]))}
    return out


def publish(cfg: Mapping, directory: Path = PRETRAINED_DIR) -> Path:
    """Write the shipped policy ``cfg["name"]`` into ``directory``; returns its manifest's path.
    Every input is checked before anything is written."""
    load_furniture_modules(cfg)
    name, root = str(cfg["name"]), Path(cfg["results_dir"])
    if not name or not name.replace("_", "").isalnum():
        raise ValueError(f"name must be letters, digits and underscores, got {name!r}")
    source = checkpoint_path(root, cfg["method"], int(cfg["seed"]))
    ckpt = read_checkpoint(source)  # the format, version and method are checked
    if ckpt["method"] != cfg["method"] or ckpt["seed"] != int(cfg["seed"]):
        raise ValueError(f"{source} holds {ckpt['method']} seed {ckpt['seed']}, not {cfg['method']} seed {cfg['seed']}")
    size = source.stat().st_size
    megabytes = size / 2**20
    if megabytes > float(cfg["max_megabytes"]):
        raise ValueError(f"{source} is {megabytes:.1f} MB, over max_megabytes={cfg['max_megabytes']}")
    dataset = read_manifest(cfg["dataset"]["path"])
    if dataset["schema_version"] != ckpt["dataset_schema"]:
        raise ValueError(f"dataset.path={cfg['dataset']['path']} is of schema {dataset['schema_version']}, the "
                         f"checkpoint was trained on schema {ckpt['dataset_schema']}: name the dataset it was trained on")
    target = directory / f"{name}.pt"
    digest = file_sha256(source)
    if target.exists() and file_sha256(target) != digest and not cfg["overwrite"]:
        raise FileExistsError(f"{target} ships other weights: pass overwrite=true to replace them")
    manifest = {
        "name": name, "file": target.name, "sha256": digest, "bytes": size,
        "method": ckpt["method"], "seed": ckpt["seed"], "context_length": ckpt["context_length"],
        "target_return": ckpt["target_return"], "train": ckpt["train"],
        "dataset": {"schema_version": dataset["schema_version"], "sha256": dataset["checksums"]["sha256"],
                    "furniture": dataset["furniture"], "counts": {k: dataset["counts"][k] for k in
                                                                  ("episodes", "steps", "segments", "success_rate")},
                    "config": dataset["config"], "versions": dataset.get("versions", {})},
        "evaluation": evaluation_record(root, cfg["method"], int(cfg["seed"])),
        "code": {"torchrl_test": __version__, "commit": git_commit()},
        "command": f"python -m recipes.reproduce && python -m recipes.pretrained name={name} method={cfg['method']} "
                   f"seed={cfg['seed']}",
    }
    directory.mkdir(parents=True, exist_ok=True)
    write_atomically(target, lambda tmp: shutil.copyfile(source, tmp))
    path = directory / f"{name}.json"
    write_json_atomically(path, manifest)
    log(f"shipped {source} as pretrained:{name} ({megabytes:.1f} MB, sha256 {digest[:12]}) -> {target}")
    return path


@hydra.main(config_path="config", config_name="pretrained", version_base=None)
def main(cfg: DictConfig) -> None:
    publish(as_dict(cfg))


if __name__ == "__main__":
    main()
