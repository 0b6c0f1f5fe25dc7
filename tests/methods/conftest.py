"""Synthetic dataset steps and tiny training configurations for the methods' tests (no simulator)."""

import pytest

from torchrl_test.data.synthetic import synthetic_trajectories

#: Each learned method's network at its smallest (``models.<method>`` of a training config).
TINY_MODELS = {
    "test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
    "test_wo_tepo": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
    "test_wo_stm": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
    "lstm_gmm": {"hidden_size": 16},
    "bc_gsa": {"hidden": 16},
}


@pytest.fixture(scope="session")
def steps():
    """Flat ``[N]`` synthetic steps of six episodes in the dataset's schema; tests must not modify them."""
    return synthetic_trajectories(6, seed=0)


@pytest.fixture
def tiny_config():
    """``tiny_config(num_batches=1, context_length=5, batch_size=4, **sections)``: a training
    configuration (the sections of ``recipes/config/training.yaml``) of tiny networks; a section
    given replaces its default here."""

    def make(num_batches: int = 1, context_length: int = 5, batch_size: int = 4, **sections) -> dict:
        config = {"data": {"context_length": context_length, "batch_size": batch_size},
                  "train": {"num_batches": num_batches}, "optim": {"warmup_steps": 1},
                  "models": {m: dict(kw) for m, kw in TINY_MODELS.items()}}
        config.update(sections)
        return config

    return make
