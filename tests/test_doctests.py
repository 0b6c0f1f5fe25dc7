"""Run every docstring example of the package as a test (one test per module)."""

import doctest
import importlib
import pathlib
import pkgutil

import pytest

import torchrl_test

PACKAGE_DIR = pathlib.Path(torchrl_test.__file__).resolve().parent


def _modules():
    yield torchrl_test.__name__
    for info in pkgutil.walk_packages(torchrl_test.__path__, prefix="torchrl_test."):
        yield info.name


def _source_modules():
    """Every module of the package by its file: ``torchrl_test/a/b.py`` -> ``torchrl_test.a.b``."""
    for path in PACKAGE_DIR.rglob("*.py"):
        parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
        yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_every_module_of_the_package_is_doctested():
    # A module the walk misses (a folder without __init__.py) would have its examples skipped.
    modules = set(_modules())
    assert modules == set(_source_modules())
    assert {"torchrl_test.methods", "torchrl_test.methods.checkpoint", "torchrl_test.methods.training",
            "torchrl_test.envs.observations", "torchrl_test.transforms.normalization"} <= modules


@pytest.mark.parametrize("module_name", sorted(_modules()))
def test_docstring_examples(module_name):
    module = importlib.import_module(module_name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in finder.find(module, module_name):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} docstring example(s) failed in {module_name}"


DOCS_DIR = PACKAGE_DIR.parent / "docs"


@pytest.mark.parametrize("page", sorted(p.name for p in DOCS_DIR.glob("*.rst") if ">>> " in p.read_text()))
def test_docs_page_examples(page):
    # The pages' examples are the package's documented usage: they run as written.
    result = doctest.testfile(str(DOCS_DIR / page), module_relative=False,
                              optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0, f"{result.failed} example(s) failed in docs/{page}"
