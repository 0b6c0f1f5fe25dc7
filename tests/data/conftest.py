"""A small real dataset (two seeded square-table episodes), collected once per test session."""

import shutil

import pytest

from torchrl_test.data import collect_dataset

SMALL = dict(furniture="square_table", num_episodes=2, seed=0, progress=False)


@pytest.fixture(scope="session")
def small_config():
    """Collection arguments of the reference dataset."""
    return dict(SMALL)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """Path of the session's reference dataset; tests must not modify it (use ``dataset_copy``)."""
    path = tmp_path_factory.mktemp("data") / "small"
    collect_dataset(path, **SMALL)
    return path


@pytest.fixture
def dataset_copy(small_dataset, tmp_path):
    """A private copy of the reference dataset that a test may damage."""
    path = tmp_path / "copy"
    shutil.copytree(small_dataset, path)
    return path
