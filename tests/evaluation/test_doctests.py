from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["metrics", "methods", "plots", "command"]  # the modules with examples


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name: str) -> None:
    module = importlib.import_module(f"rdn_kornia.evaluation.{name}")
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
