"""Fixtures of the evaluation tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from rdn_kornia.evaluation.datasets import write_builtin_benchmark

from .layouts import BUILTIN_OPTIONS


@pytest.fixture(scope="session")
def builtin_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_builtin_benchmark(tmp_path_factory.mktemp("builtin") / "bench", seed=0, **BUILTIN_OPTIONS)
