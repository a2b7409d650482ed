"""Session-wide test setup: one compiled-solver cache (vehicle/solver_cache.py) for the whole pytest
session, so that each distinct problem is compiled once per test run however many fleets and
processes solve it (every fleet run's processes inherit ``CPF_SOLVER_CACHE``). A value already set
(a persistent directory, or ``off``) is kept."""

from __future__ import annotations

import os
import shutil
import tempfile

_MADE: list[str] = []


def pytest_configure(config) -> None:
    if "CPF_SOLVER_CACHE" not in os.environ:
        path = tempfile.mkdtemp(prefix="cpf-solver-cache-")
        _MADE.append(path)
        os.environ["CPF_SOLVER_CACHE"] = path


def pytest_unconfigure(config) -> None:
    for path in _MADE:
        shutil.rmtree(path, ignore_errors=True)
