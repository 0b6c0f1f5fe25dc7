"""Run every docstring example of the package as a test (one test per module)."""

import doctest
import importlib
import pkgutil

import pytest

import torchrl_test


def _modules():
    yield torchrl_test.__name__
    for info in pkgutil.walk_packages(torchrl_test.__path__, prefix="torchrl_test."):
        yield info.name


@pytest.mark.parametrize("module_name", sorted(_modules()))
def test_docstring_examples(module_name):
    module = importlib.import_module(module_name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in finder.find(module, module_name):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} docstring example(s) failed in {module_name}"
