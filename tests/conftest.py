"""Session-wide test setup: the compiled-solver cache (vehicle/solver_cache.py).

Every fleet run's processes inherit ``CPF_SOLVER_CACHE``. Unset, it is set to ``off`` for the
session: a fresh cache compiles each distinct problem once (gcc, seconds of CPU each), and the
default suite's short runs never win that back (measured: tests/test_fleet.py 100 s uncompiled,
209 s with one fresh cache for the session; docs/benchmarks.md), while the numbers are the same
either way (tests/test_solver_cache.py compares them, and gives the compiled code its own cache).
``CPF_SOLVER_CACHE=DIR pytest`` runs the whole suite compiled, one cache for the session, e.g. a
directory that CI keeps between runs."""

from __future__ import annotations

import os

import pytest


def pytest_configure(config) -> None:
    os.environ.setdefault("CPF_SOLVER_CACHE", "off")


@pytest.fixture(scope="session")
def solver_cache_dir(tmp_path_factory) -> str:
    """The session's compiled-solver cache: CPF_SOLVER_CACHE when the session was started with a
    directory, else one temporary directory shared by the tests that compile."""
    val = os.environ["CPF_SOLVER_CACHE"]
    if val.strip().lower() not in {"off", "0", "false", "no", "none"}:
        return val
    return str(tmp_path_factory.mktemp("solver-cache"))
