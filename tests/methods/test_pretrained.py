"""The policy shipped with the package: its manifest, its integrity check and what it assembles."""

import shutil

import numpy as np
import pytest

from torchrl_test.evaluation import evaluate_policy, initial_state_list
from torchrl_test.methods import load_policy, pretrained_manifest, pretrained_names, read_checkpoint
from torchrl_test.methods.pretrained import PRETRAINED_DIR, file_sha256, resolve_checkpoint
from torchrl_test.modules import HierarchicalPolicy


def test_the_shipped_policy_matches_its_manifest():
    assert pretrained_names() == ["test"]
    manifest = pretrained_manifest("test")
    path = resolve_checkpoint("pretrained:test")
    assert path == PRETRAINED_DIR / "test.pt" and file_sha256(path) == manifest["sha256"]
    assert path.stat().st_size == manifest["bytes"] < 10 * 2**20  # small enough for the wheel
    ckpt = read_checkpoint("pretrained:test")
    assert (ckpt["method"], ckpt["seed"]) == (manifest["method"], manifest["seed"]) == ("test", 0)
    assert ckpt["dataset_schema"] == manifest["dataset"]["schema_version"]
    assert ckpt["target_return"] == manifest["target_return"]
    assert len(manifest["dataset"]["sha256"]) == 64 and manifest["dataset"]["counts"]["episodes"] > 2000
    assert "recipes.pretrained" in manifest["command"]
    assert isinstance(load_policy("pretrained:test"), HierarchicalPolicy)


def test_a_changed_or_unknown_pretrained_policy_is_refused(tmp_path):
    shutil.copy(PRETRAINED_DIR / "test.json", tmp_path / "test.json")
    data = bytearray((PRETRAINED_DIR / "test.pt").read_bytes())
    data[-100] ^= 0xFF
    (tmp_path / "test.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"test\.pt has SHA-256 .* the file was changed"):
        resolve_checkpoint("pretrained:test", directory=tmp_path)
    with pytest.raises(KeyError, match=r"no pretrained policy 'tset'; shipped: \['test'\]"):
        load_policy("pretrained:tset")
    (tmp_path / "test.pt").unlink()  # a manifest without its checkpoint is not a shipped policy
    assert pretrained_names(tmp_path) == []


@pytest.mark.parametrize("furniture", ["square_table", "stool"])
def test_the_shipped_policy_assembles_faster_than_the_nominal_demonstrator(furniture):
    # 5 seeded states (state seed 7, not the reported 1234); at its nominal pace the demonstrator
    # needs 151 (square table) and 158 (stool) steps per episode (median, docs/heuristics.rst)
    eps = evaluate_policy(load_policy("pretrained:test"), furniture, initial_state_list(furniture, 5, 7), seed=0,
                          progress=False)
    assembled = [e for e in eps if e["success"]]
    assert len(assembled) >= 4
    assert np.median([e["steps"] for e in assembled]) < 100


