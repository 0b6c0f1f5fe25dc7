"""recipes/zero_shot.py: a policy and the demonstrators on generated pieces, per piece and in
summary, resumed from its files."""

import json
import pathlib

import pytest
from hydra import compose, initialize_config_dir

import recipes.zero_shot as zero_shot_recipe
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs.family import sample_furniture
from torchrl_test.envs.task import step_cap
from torchrl_test.methods import train_method

CONFIG_DIR = str(pathlib.Path(__file__).resolve().parents[2] / "recipes" / "config")
TRAINING = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2},
            "models": {"test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2}}}


def config(tmp_path, *overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("zero_shot", overrides=[f"out_dir={tmp_path / 'zs'}", "pieces=2", "episodes=1",
                                               "progress=false", *overrides])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    return train_method("test", synthetic_trajectories(4, seed=0), path, TRAINING)


def test_pieces_and_summary_are_written_and_reused(checkpoint, tmp_path, monkeypatch):
    # The learned row is an untrained policy that runs each piece to its cap: cheap enough with
    # a cap cut to 20 steps (the recipe passes step_cap(piece) to every evaluation).
    monkeypatch.setattr(zero_shot_recipe, "step_cap", lambda spec: 20)
    summary = zero_shot_recipe.zero_shot(config(tmp_path, f"policy={checkpoint}", "label=tiny",
                                                "first_seed=10003"))
    out = tmp_path / "zs"
    assert set(summary) == {"policy", "collector", "scripted"}
    for row in summary.values():
        assert row["pieces"] == 2 and row["episodes"] == 2 and 0.0 <= row["ASR_pieces"][0] <= 1.0
    assert summary["collector"]["AR_pieces"][0] == pytest.approx(1.0)  # the reference is itself
    pieces = (out / "pieces.md").read_text()
    assert "family_10003" in pieces and "family_10004" in pieces and "tiny assembled" in pieces
    assert "| tiny |" in (out / "summary.md").read_text() and (out / "zero_shot.png").stat().st_size > 0
    recorded = json.loads((out / "eval" / "scripted__family_10003.json").read_text())
    assert recorded["piece"]["thread_pitch"] == pytest.approx(sample_furniture(10003).thread_pitch)
    assert recorded["source"]["config"]["pace_range"] == [1.0, 1.0]
    assert json.loads((out / "summary.json").read_text())["first_seed"] == 10003

    def no_rollouts(*args, **kwargs):
        raise AssertionError("an evaluation already written ran again")

    monkeypatch.setattr(zero_shot_recipe, "evaluate_policy", no_rollouts)
    again = zero_shot_recipe.zero_shot(config(tmp_path, f"policy={checkpoint}", "label=tiny", "first_seed=10003"))
    assert json.dumps(again) == json.dumps(summary)
    with pytest.raises(AssertionError, match="ran again"):  # other states: other episodes
        zero_shot_recipe.zero_shot(config(tmp_path, f"policy={checkpoint}", "first_seed=10003", "state_seed=1"))


def test_the_demonstrators_alone_and_the_cap_of_each_piece(tmp_path, monkeypatch):
    caps = []
    real = zero_shot_recipe.evaluate_policy

    def spy(policy, furniture, states, **kwargs):
        caps.append((furniture, kwargs["max_steps"]))
        return real(policy, furniture, states, **{**kwargs, "max_steps": 15})

    monkeypatch.setattr(zero_shot_recipe, "evaluate_policy", spy)
    zero_shot_recipe.zero_shot(config(tmp_path, "policy=null", "first_seed=0", "pieces=1", "~demonstrators.collector"))
    assert caps == [("family_0", step_cap(sample_furniture(0)))]


@pytest.mark.parametrize("overrides, match", [
    (("pieces=0",), "pieces"),
    (("policy=null", "~demonstrators"), "nothing to evaluate"),
    (("policy=missing.pt",), "missing.pt"),
    (("+ranges.round_leg_prob=2.0",), "round_leg_prob"),
])
def test_bad_settings_are_refused_before_any_episode(tmp_path, monkeypatch, overrides, match):
    monkeypatch.setattr(zero_shot_recipe, "evaluate_policy", lambda *a, **k: pytest.fail("an episode ran"))
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        zero_shot_recipe.zero_shot(config(tmp_path, *overrides))
    assert not (tmp_path / "zs" / "summary.json").exists()
