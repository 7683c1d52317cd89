"""The ``>>>`` examples in the library's docstrings run and print what they say."""
import doctest
import importlib
import pkgutil

import pytest

import torchrl_maad

MODULES = sorted(
    m.name for m in pkgutil.walk_packages(torchrl_maad.__path__, prefix="torchrl_maad.") if m.name != "torchrl_maad.demo"
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} docstring example(s) failed in {name}"
