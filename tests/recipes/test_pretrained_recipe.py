"""recipes.pretrained: a reproduction's checkpoint shipped as ``pretrained:<name>``."""

import json

import pytest

from recipes.pretrained import publish
from recipes.utils import checkpoint_path, load_config
from torchrl_test.data import collect_dataset, load_dataset
from torchrl_test.methods import load_policy, train_method
from torchrl_test.methods.pretrained import file_sha256, resolve_checkpoint


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    """A results folder with a tiny TEST checkpoint (seed 0) and the real dataset it was trained on."""
    root = tmp_path_factory.mktemp("pretrained")
    data = root / "data"
    collect_dataset(data, furniture="square_table", num_episodes=1, seed=0, progress=False)
    config = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2}, "optim": {"warmup_steps": 1},
              "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}}}
    results = root / "results"
    train_method("test", load_dataset(data)[:], checkpoint_path(results, "test", 0), config, seed=0, dataset_schema=9)
    return results, data


def config(results, data, *overrides):
    return load_config("pretrained", [f"results_dir={results}", f"dataset.path={data}", *overrides])


def test_publish_writes_a_checkpoint_that_load_policy_reads(reproduction, tmp_path):
    results, data = reproduction
    manifest_path = publish(config(results, data, "name=tiny"), directory=tmp_path)
    manifest = json.loads(manifest_path.read_text())
    assert manifest_path == tmp_path / "tiny.json" and manifest["file"] == "tiny.pt"
    assert manifest["sha256"] == file_sha256(checkpoint_path(results, "test", 0)) == file_sha256(tmp_path / "tiny.pt")
    dataset = json.loads((data / "manifest.json").read_text())
    assert manifest["dataset"]["sha256"] == dataset["checksums"]["sha256"]
    assert manifest["dataset"]["counts"]["episodes"] == 1 and manifest["train"]["num_batches"] == 2
    assert manifest["evaluation"] == {}  # the folder holds no evaluation of this seed
    path = resolve_checkpoint("pretrained:tiny", directory=tmp_path)
    assert load_policy(path).target_return.shape == (5,)
    publish(config(results, data, "name=tiny"), directory=tmp_path)  # the same bytes again: fine


@pytest.mark.parametrize("override, error, match", [
    ("seed=1", FileNotFoundError, "test_seed1.pt"),
    ("method=lstm_gmm", FileNotFoundError, "lstm_gmm_seed0.pt"),
    ("max_megabytes=0.01", ValueError, "over max_megabytes=0.01"),
    ("name=../x", ValueError, "name must be letters, digits and underscores"),
    ("dataset.path=/nonexistent/data", FileNotFoundError, "/nonexistent/data"),
])
def test_bad_input_is_refused_before_any_write(reproduction, tmp_path, override, error, match):
    results, data = reproduction
    with pytest.raises(error, match=match):
        publish(config(results, data, override), directory=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_other_weights_under_a_shipped_name_need_overwrite(reproduction, tmp_path):
    results, data = reproduction
    (tmp_path / "tiny.pt").write_bytes(b"other weights")
    with pytest.raises(FileExistsError, match="overwrite=true"):
        publish(config(results, data, "name=tiny"), directory=tmp_path)
    assert (tmp_path / "tiny.pt").read_bytes() == b"other weights" and not (tmp_path / "tiny.json").exists()
    publish(config(results, data, "name=tiny", "overwrite=true"), directory=tmp_path)
    assert file_sha256(tmp_path / "tiny.pt") == file_sha256(checkpoint_path(results, "test", 0))
