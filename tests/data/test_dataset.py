"""The dataset on disk: schema, manifest, loading, and every bad input named by file or key."""

import json
import os

import pytest
import torch

from torchrl_test.data import (
    ContextWindowSampler,
    DatasetError,
    collect_dataset,
    dataset_checksum,
    load_dataset,
    read_manifest,
)
from torchrl_test.data.dataset import REQUIRED_KEYS, SCHEMA_VERSION
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.skills import SKILL_NAMES


def _key(name):
    return tuple(name.split("."))


def test_schema_matches_the_synthetic_schema(small_dataset):
    td = load_dataset(small_dataset)[:]
    synthetic = synthetic_trajectories(1, seed=0)
    for key, value in synthetic.items(include_nested=True, leaves_only=True):
        assert key in td.keys(True, True), key
        assert td[key].dtype == value.dtype, key
        assert td[key].shape[1:] == value.shape[1:], key
    assert td["furniture"].dtype == torch.int64 and td["furniture"].shape == td["episode"].shape
    assert td["next", "observation", "tactile"].shape[1:] == (2, 4, 9, 7)
    assert td["action"].abs().max() <= 1.0
    manifest = read_manifest(small_dataset)
    assert manifest["schema_version"] == SCHEMA_VERSION
    assert set(REQUIRED_KEYS) <= set(manifest["schema"])
    for name, info in manifest["schema"].items():
        assert list(td[_key(name)].shape[1:]) == info["shape"], name
        assert str(td[_key(name)].dtype) == "torch." + info["dtype"], name


def test_manifest_counts_checksums_and_versions(small_dataset):
    manifest = read_manifest(small_dataset)
    td = load_dataset(small_dataset)[:]
    counts = manifest["counts"]
    assert counts["episodes"] == 2 == len(td["episode"].unique())
    assert counts["steps"] == td.shape[0] == manifest["storage"]["rows"]
    assert counts["segments"] == len(td["segment"].unique())
    assert sum(counts["segments_per_skill"].values()) == counts["segments"]
    assert sum(counts["steps_per_skill"].values()) == counts["steps"]
    for z, name in enumerate(SKILL_NAMES):
        assert counts["steps_per_skill"][name] == int((td["skill"] == z).sum())
    assert manifest["config"]["seed"] == 0 and manifest["furniture"] == "square_table"
    assert {"torch", "torchrl", "tensordict", "mujoco", "torchrl_test"} <= set(manifest["versions"])
    total, per_key = dataset_checksum(td)
    assert manifest["checksums"] == {"sha256": total, "keys": per_key}
    sizes = sum(os.path.getsize(small_dataset / f["file"]) for f in manifest["storage"]["files"].values())
    assert sizes == manifest["storage"]["bytes"]


def test_load_dataset_is_a_sampling_ready_replay_buffer(small_dataset):
    rb = load_dataset(small_dataset, furniture="square_table", batch_size=8)
    assert rb.sample().batch_size == (8,)
    windows = load_dataset(small_dataset, batch_size=3 * 5, sampler=ContextWindowSampler(window=5))
    batch = windows.sample()
    assert batch.batch_size == (3, 5)
    seg = batch["segment"]
    assert bool(((seg == seg[:, -1:]) | ~batch["mask"]).all())


def test_loading_writes_nothing(small_dataset):
    # Several processes load one dataset at once (the reproduction's parallel halves): a reader
    # must not write, or two of them race on the same file.
    load_dataset(small_dataset)
    before = {p: p.stat().st_mtime_ns for p in small_dataset.rglob("*") if p.is_file()}
    load_dataset(small_dataset, batch_size=4)
    after = {p: p.stat().st_mtime_ns for p in small_dataset.rglob("*") if p.is_file()}
    assert after == before


def test_missing_and_non_dataset_directories(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_dataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="no manifest.json"):
        load_dataset(tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="is a file"):
        load_dataset(tmp_path / "file")


def _edit_manifest(path, **changes):
    manifest = json.loads((path / "manifest.json").read_text())
    manifest.update(changes)
    (path / "manifest.json").write_text(json.dumps(manifest))
    return manifest


def test_corrupt_manifest_is_named(dataset_copy):
    (dataset_copy / "manifest.json").write_text('{"format": "torchrl_test.offline_dataset", ')
    with pytest.raises(DatasetError, match=r"corrupt manifest .*manifest\.json"):
        load_dataset(dataset_copy)


def test_manifest_without_a_field_is_named(dataset_copy):
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    del manifest["counts"]
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="missing field 'counts'"):
        load_dataset(dataset_copy)


def test_older_schema_version_is_refused(dataset_copy):
    _edit_manifest(dataset_copy, schema_version=SCHEMA_VERSION - 1)
    with pytest.raises(DatasetError, match=f"schema version {SCHEMA_VERSION - 1}"):
        load_dataset(dataset_copy)


def test_schema_without_a_required_key_is_named(dataset_copy):
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    del manifest["schema"]["next_skill"]
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="no key 'next_skill'"):
        load_dataset(dataset_copy)


def test_furniture_mismatch(small_dataset):
    with pytest.raises(DatasetError, match="holds 'square_table', not the requested 'stool'"):
        load_dataset(small_dataset, furniture="stool")


def test_truncated_memmap_file_is_named(dataset_copy):
    file = dataset_copy / "data" / "observation" / "tactile.memmap"
    size = file.stat().st_size
    os.truncate(file, size // 2)
    with pytest.raises(DatasetError, match=r"observation/tactile\.memmap of key 'observation.tactile' is truncated"):
        load_dataset(dataset_copy)


def test_missing_memmap_file_is_named(dataset_copy):
    (dataset_copy / "data" / "next" / "reward.memmap").unlink()
    with pytest.raises(DatasetError, match=r"reward\.memmap of key 'next.reward' is missing"):
        load_dataset(dataset_copy)


def test_changed_bytes_fail_the_checksum(dataset_copy):
    file = dataset_copy / "data" / "action.memmap"
    raw = bytearray(file.read_bytes())
    raw[5] ^= 0xFF
    file.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="checksum of key 'action'"):
        load_dataset(dataset_copy)
    assert len(load_dataset(dataset_copy, verify=False)) > 0


def test_unfinished_collection_is_not_loaded(dataset_copy):
    _edit_manifest(dataset_copy, status="collecting")
    with pytest.raises(DatasetError, match="unfinished"):
        load_dataset(dataset_copy)


def test_an_existing_dataset_is_never_overwritten_unless_asked(dataset_copy, small_config):
    SMALL = small_config
    before = read_manifest(dataset_copy)
    mtime = (dataset_copy / "manifest.json").stat().st_mtime_ns
    rb = collect_dataset(dataset_copy, **SMALL)  # same configuration: reopened, untouched
    assert len(rb) == before["counts"]["steps"]
    assert (dataset_copy / "manifest.json").stat().st_mtime_ns == mtime
    with pytest.raises(FileExistsError, match=r"another configuration \(differs in \['seed'\]\)"):
        collect_dataset(dataset_copy, **{**SMALL, "seed": 1})
    with pytest.raises(FileExistsError, match="furniture"):
        collect_dataset(dataset_copy, **{**SMALL, "furniture": "stool"})
    assert read_manifest(dataset_copy)["checksums"] == before["checksums"]
    collect_dataset(dataset_copy, **{**SMALL, "seed": 1, "num_episodes": 1}, overwrite=True)
    after = read_manifest(dataset_copy)
    assert after["config"]["seed"] == 1 and after["counts"]["episodes"] == 1


def test_a_dataset_is_extended_only_from_intact_rows_and_never_cut(dataset_copy, small_config):
    before = read_manifest(dataset_copy)
    with pytest.raises(FileExistsError, match=r"differs in \['num_episodes'\] \(a dataset is extended to a larger "
                                              r"target, never cut\)"):
        collect_dataset(dataset_copy, **{**small_config, "num_episodes": 1})
    file = dataset_copy / "data" / "action.memmap"
    raw = bytearray(file.read_bytes())
    raw[5] ^= 0xFF
    file.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="checksum of key 'action'"):
        collect_dataset(dataset_copy, **{**small_config, "num_episodes": 3})
    assert read_manifest(dataset_copy) == before  # still the complete dataset it was


def test_a_dataset_written_before_an_option_existed_is_reopened(dataset_copy, small_config):
    # A manifest without a later-added heuristic field (at its behaviour-preserving default)
    # still identifies the same collection; the same field at another value does not.
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    del manifest["config"]["heuristic"]["approach_noise"]
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    assert len(collect_dataset(dataset_copy, **small_config)) == manifest["counts"]["steps"]
    with pytest.raises(FileExistsError, match=r"differs in \['heuristic'\]"):
        collect_dataset(dataset_copy, **small_config, heuristic={"approach_noise": 0.01})


def test_a_foreign_directory_is_never_written(tmp_path, small_config):
    SMALL = small_config
    (tmp_path / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="without manifest.json"):
            collect_dataset(tmp_path, **SMALL, overwrite=overwrite)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_a_dataset_of_another_simulator_release(dataset_copy, small_config):
    # mujoco 4.0.1 and 4.1.0 give other episodes for the same seed: a complete dataset is reused
    # with a warning; an unfinished one is not resumed into a mix of the two, and nothing is lost.
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    manifest["versions"]["mujoco"] = "0.0.1"
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.warns(UserWarning, match=r"collected under mujoco 0\.0\.1.*collecting it again here would give other"):
        assert len(collect_dataset(dataset_copy, **small_config)) == manifest["counts"]["steps"]
    with pytest.raises(DatasetError, match=r"ran under mujoco 0\.0\.1"):  # nor extended
        collect_dataset(dataset_copy, **{**small_config, "num_episodes": 3})
    assert read_manifest(dataset_copy) == manifest
    _edit_manifest(dataset_copy, status="collecting")
    before = sorted(p.name for p in dataset_copy.rglob("*"))
    with pytest.raises(DatasetError, match=r"ran under mujoco 0\.0\.1, dm-control .*this run has mujoco "):
        collect_dataset(dataset_copy, **small_config)
    assert sorted(p.name for p in dataset_copy.rglob("*")) == before


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names each fsynced descriptor through /proc")
def test_rows_reach_the_disk_before_the_manifest_that_declares_them(tmp_path, monkeypatch):
    """Between two renames of manifest.json, every file and directory of the storage the new
    manifest names is fsynced: a crash never leaves a manifest declaring rows that are not on disk."""
    from pathlib import Path

    from torchrl_test.data import DatasetWriter

    path = (tmp_path / "ds").resolve()
    fsync, replace = os.fsync, os.replace
    synced, commits = set(), []

    def recording_fsync(fd):
        synced.add(Path(os.readlink(f"/proc/self/fd/{fd}")))
        return fsync(fd)

    def recording_replace(src, dst, *args, **kwargs):
        replace(src, dst, *args, **kwargs)
        if Path(dst).resolve() == path / "manifest.json":
            storage = json.loads(Path(dst).read_text())["storage"]
            root = path / storage["dir"]
            on_disk = {root, *root.rglob("*")} if root.exists() else set()
            commits.append((storage["dir"], storage["rows"], {p.relative_to(path) for p in on_disk - synced}))
            synced.clear()

    td = synthetic_trajectories(2, seed=0)
    td["furniture"] = td["episode"] * 0
    monkeypatch.setattr(os, "fsync", recording_fsync)
    monkeypatch.setattr(os, "replace", recording_replace)
    writer = DatasetWriter(path, furniture="square_table", config={"num_episodes": 1}, capacity=200)
    writer.append(td[td["episode"] == 0])
    writer.finalize(verify=False)
    writer = DatasetWriter(path, furniture="square_table", config={"num_episodes": 2}, capacity=200)  # extended
    writer.append(td[td["episode"] == 1])
    writer.finalize(verify=False)
    monkeypatch.undo()
    # start, append, finalize; the extension's copy of the rows, append, finalize
    first, both = int((td["episode"] == 0).sum()), td.shape[0]
    assert [(d, rows) for d, rows, _ in commits] == [
        ("collecting", 0), ("collecting", first), ("data", first), ("collecting", first), ("collecting", both),
        ("data", both)]
    assert all(not unsynced for _, _, unsynced in commits), [(d, sorted(map(str, u))) for d, _, u in commits]
    assert len(load_dataset(path)) == both
