"""Export the offline dataset: ``python -m recipes.export format=minari|lerobot out=DIR [overrides]``.

Writes the dataset of the ``dataset`` config (``dataset.path``) as a Minari dataset
(:func:`~torchrl_test.data.interchange.export_minari`) or in LeRobot's v3.0 layout
(:func:`~torchrl_test.data.interchange.export_lerobot`) into ``out``; the settings are
``recipes/config/export.yaml``. Every field is checked before anything is written, and a bad one
is named in the error.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from recipes.utils import load_furniture_modules
from torchrl_test.data import DatasetError, read_manifest
from torchrl_test.data.interchange import (
    MINARI_FORMATS,
    check_dataset_id,
    export_lerobot,
    export_minari,
)

FORMATS = ("minari", "lerobot")
#: The file that marks a directory as a previous export of each format.
MARKERS = {"minari": "data/metadata.json", "lerobot": "meta/info.json"}


def check(cfg: Mapping) -> None:
    """Refuse a bad configuration, naming the field, before anything is written."""
    load_furniture_modules(cfg)
    fmt = cfg.get("format")
    if fmt not in FORMATS:
        raise ValueError(f"format={fmt!r}: choose one of {list(FORMATS)}, e.g. format=minari")
    source = Path(str(cfg["dataset"]["path"]))
    if not source.exists():
        raise FileNotFoundError(f"dataset.path={source}: no dataset there (collect it with python -m recipes.collect)")
    try:
        manifest = read_manifest(source)
    except DatasetError as e:
        raise ValueError(f"dataset.path={source}: {e}") from None
    if manifest["status"] != "complete":
        raise ValueError(f"dataset.path={source}: the collection is unfinished; finish it with python -m recipes.collect")
    if not cfg.get("out"):
        raise ValueError("out is missing: name the exported dataset's directory, e.g. out=exports/square_table-v0")
    out = Path(str(cfg["out"]))
    if out.resolve() == source.resolve() or source.resolve() in out.resolve().parents:
        raise ValueError(f"out={out} lies in dataset.path={source}: write the export elsewhere")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not (out / MARKERS[fmt]).exists():
            raise FileExistsError(f"out={out} exists and is not a {fmt} export: choose an empty or new directory")
        if not cfg.get("overwrite"):
            raise FileExistsError(f"out={out} already holds a {fmt} export: pass overwrite=true to replace it")
    if fmt == "minari":
        m = cfg["minari"]
        if m["data_format"] not in MINARI_FORMATS:
            raise ValueError(f"minari.data_format={m['data_format']!r}: choose one of {list(MINARI_FORMATS)}")
        dataset_id = m["dataset_id"] or out.name
        try:
            check_dataset_id(dataset_id)
        except DatasetError:
            field = "minari.dataset_id" if m["dataset_id"] else "out (its name is the default minari.dataset_id)"
            raise ValueError(f"{field}: {dataset_id!r} is not a Minari dataset id '<name>-v<version>', "
                             "e.g. out=exports/square_table-v0") from None
    else:
        fps = cfg["lerobot"]["fps"]
        if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
            raise ValueError(f"lerobot.fps={fps!r}: must be a positive integer")


def export(cfg: Mapping):
    """Check ``cfg`` and write the export; returns the ``MinariDataset`` or the LeRobot directory."""
    cfg = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    check(cfg)
    source, out, overwrite = cfg["dataset"]["path"], cfg["out"], bool(cfg["overwrite"])
    if cfg["format"] == "minari":
        m = cfg["minari"]
        result = export_minari(source, out, dataset_id=m["dataset_id"], data_format=m["data_format"],
                               overwrite=overwrite)
        print(f"wrote the Minari dataset {result.id} ({result.total_episodes} episodes, {result.total_steps} steps) "
              f"to {out}")
    else:
        result = export_lerobot(source, out, fps=cfg["lerobot"]["fps"], robot_type=cfg["lerobot"]["robot_type"],
                                overwrite=overwrite)
        print(f"wrote the LeRobot v3.0 dataset to {result}")
    return result


@hydra.main(config_path="config", config_name="export", version_base=None)
def main(cfg: DictConfig) -> None:
    export(cfg)


if __name__ == "__main__":
    main()
