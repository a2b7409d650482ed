"""Session-wide test setup: the compiled-solver cache (vehicle/solvers/cache.py).

Compiling is off unless ``CPF_SOLVER_CACHE`` names a cache, and every fleet run's processes inherit
it; the session sets it ``off`` unless the caller set it, so that a user's own setting of ``on``
does not turn the suite into one gcc build per distinct problem (measured: tests/test_fleet.py 100 s
uncompiled, 209 s with one fresh cache for the session; docs/benchmarks.md).
tests/test_solver_cache.py compares compiled and uncompiled numbers and gives the compiled code its
own cache; ``CPF_SOLVER_CACHE=DIR pytest`` runs the whole suite compiled, one cache for the session.

Also the session's one local batch (``sweep_1b``), which tests/test_experiments.py and
tests/test_cluster.py both look at instead of each running the same sweep (docs/decisions.md,
"Test-suite cost")."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from procs import SWEEP_1B, fleet_cmd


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


@pytest.fixture(scope="session")
def sweep_1b(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """``fleet sweep 1b --duration 3 --grid channel.extra_delay_s=0,1 --jobs 2`` (real fleets, run
    once for the session): the batch folder and the finished command. Tests that change a batch
    work on a copy of the folder."""
    out = tmp_path_factory.mktemp("sweep-1b") / "sweep"
    res = subprocess.run(fleet_cmd(*SWEEP_1B, "--jobs", "2", "--out", str(out)), capture_output=True, text=True,
                         timeout=240)
    assert res.returncode == 0, res.stdout + res.stderr
    return out, res
