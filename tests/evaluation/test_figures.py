"""The figures of what TEST learned and does: token embeddings, steps per skill, t-SNE files, touch per episode."""

import numpy as np
import pytest
import torch

from torchrl_test.data import every_window
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.evaluation.figures import (
    TSNE_FILES,
    barplot_skill_steps,
    plot_tactile_episode,
    skill_steps,
    tsne_figures,
)
from torchrl_test.modules import TESTModel
from torchrl_test.skills import NUM_SKILLS, SKILL_NAMES

H = 6
SMALL = dict(embed_dim=16, num_layers=2, num_heads=2, dropout=0.0, context_length=H, seed=0, ensemble_size=2)


@pytest.fixture(scope="module")
def windows():
    return every_window(synthetic_trajectories(2, seed=0), H)[torch.tensor([0, 3, 10, 20])]


@pytest.fixture(scope="module")
def model(windows):
    return TESTModel.from_example(windows, **SMALL).eval()


def _relabel_last_step(windows):
    """The windows with the skill label of their last step changed (to another valid skill)."""
    other = windows.clone()
    other["skill"][:, -1] = (other["skill"][:, -1] + 1) % NUM_SKILLS
    return other


@torch.no_grad()
def test_observation_token_does_not_read_the_current_skill_label(model, windows):
    other = _relabel_last_step(windows)
    base = model.embeddings(windows, token="observation")
    assert base.shape == (4, H, 16)
    torch.testing.assert_close(model.embeddings(other, token="observation")[:, -1], base[:, -1], rtol=0, atol=0)
    # the skill token reads it, and the earlier steps' labels reach the observation token
    assert not torch.allclose(model.embeddings(other, token="skill")[:, -1],
                              model.embeddings(windows, token="skill")[:, -1])
    earlier = windows.clone()
    earlier["skill"][:, -2] = (earlier["skill"][:, -2] + 1) % NUM_SKILLS
    assert not torch.allclose(model.embeddings(earlier, token="observation")[:, -1], base[:, -1])


@torch.no_grad()
def test_skill_token_embedding_is_what_the_heads_read(model, windows):
    hidden = model(windows.copy())["hidden"]
    torch.testing.assert_close(model.embeddings(windows, token="skill"), hidden)
    assert "hidden" not in windows.keys()  # the input is left as it is
    assert not torch.allclose(model.embeddings(windows), hidden)  # the default is the observation token
    with pytest.raises(ValueError, match="unknown token"):
        model.embeddings(windows, token="goal")


@torch.no_grad()
def test_observation_token_is_the_last_modality_token(windows):
    model = TESTModel.from_example(windows, modalities=["proprio", "vision"], **SMALL).eval()
    assert model.encoder.token_position("observation") == model.encoder.token_names.index("vision")
    torch.testing.assert_close(model.embeddings(windows), model.embeddings(windows, token="vision"))
    other = windows.clone()
    other["observation", "vision"][:, -1] += 1.0
    assert not torch.allclose(model.embeddings(other)[:, -1], model.embeddings(windows)[:, -1])


def _episode(**steps):
    return {"success": 1.0, "steps": float(sum(steps.values())), **{f"steps_{k}": float(v) for k, v in steps.items()}}


def test_barplot_skill_steps_writes_a_png_per_skill_and_method(tmp_path):
    episodes = {
        ("test", "square_table"): [_episode(pick=14, reach=13, insert=5, screw=14, adjust=10),
                                   _episode(pick=16, reach=12, insert=4, screw=13, adjust=11)],
        ("heuristic", "square_table"): [_episode(pick=15, reach=11, insert=4, screw=10, adjust=10)] * 3,
        ("test", "stool"): [_episode(pick=12, reach=10)],
        ("bc_gsa", "stool"): [_episode(pick=44)],  # not asked for: left out
    }
    stats = skill_steps(episodes, "test", "square_table")
    assert list(stats) == list(SKILL_NAMES)
    assert stats["pick"][0] == 15.0 and stats["pick"][1] > 0
    assert skill_steps(episodes, "heuristic", "square_table")["reach"] == (11.0, 0.0)
    assert skill_steps(episodes, "test", "stool")["insert"] == (0.0, 0.0)  # no entry: no step in that skill
    path = barplot_skill_steps(episodes, tmp_path / "figs" / "bars.png", ("square_table", "stool"))
    assert path == tmp_path / "figs" / "bars.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no episodes"):
        barplot_skill_steps(episodes, tmp_path / "none.png", ("square_table",), methods=("lstm_gmm",))


def test_tsne_figures_write_the_label_free_and_the_skill_token_figures(tmp_path):
    rng = np.random.default_rng(0)
    n = 20
    embeddings = {"observation": rng.normal(size=(n, 8)), "skill": rng.normal(size=(n, 8))}
    source = ["heuristic", "test"] * (n // 2)
    furniture = ["square_table"] * (n // 2) + ["stool"] * (n // 2)
    paths = tsne_figures(embeddings, np.arange(n) % NUM_SKILLS, furniture, tmp_path, source=source)
    assert {p.name for p in paths.values()} == {"tsne_observation.png", "tsne_skill_token.png"}
    assert paths["observation"].name == TSNE_FILES["observation"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths.values())
    with pytest.raises(ValueError, match="no t-SNE figure"):
        tsne_figures({"action": embeddings["skill"]}, np.zeros(n), furniture, tmp_path)


def test_plot_tactile_episode_draws_an_episode_and_refuses_other_shapes(tmp_path):
    rng = np.random.default_rng(0)
    tactile = np.abs(rng.normal(size=(12, 2, 4, 9, 7)))
    skills = np.repeat(np.arange(4), 3)
    path = plot_tactile_episode(tactile, skills, tmp_path / "touch.png", pad_force=np.ones((12, 2)), title="t")
    assert path.stat().st_size > 10_000
    with pytest.raises(ValueError, match=r"tactile must be \[T, 2, 4, rows, cols\].*\(12, 4, 9, 7\)"):
        plot_tactile_episode(tactile[:, 0], skills, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="skills has 11 steps, tactile 12"):
        plot_tactile_episode(tactile, skills[:-1], tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()
