"""The solvers of every vehicle of a scenario compiled before the vehicles start (``--compile``).

Where it sits: the vehicle fork server (``fleet/run/forkserver.py --precompile``, the launcher's
``PRECOMPILE``) calls :func:`precompile` with the run's resolved scenario before the world starts, so
that N vehicles do not race to compile and a cold cache cannot trip the world's start timeout. It
builds the vehicles' chains (``vehicle/core.py``), whose solvers land in the compiled-solver cache
(``vehicle/solvers/cache.py``).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path

from fleet.bus.session import read_scenario_arg
from vehicle.core import VehicleCore
from vehicle.solvers import cache as solver_cache


def precompile(scenario_path: str, jobs: int | None = None) -> int:
    """Build every vehicle's solvers of a scenario once, so that the cache holds them before the
    vehicles start: ``jobs`` (default ``os.cpu_count()``) forked workers each construct the
    :class:`~vehicle.core.VehicleCore` of a share of the vehicles and exit; what they compile stays in
    the cache, nothing else of theirs is kept. A stamp keyed by the resolved scenario file (with the
    CasADi version, compiler and flags) lists the libraries it needed: when they are all still there
    and intact, nothing is built (a warm cache costs no second construction of every vehicle).
    Returns the number of workers that failed (a vehicle that cannot be built says so itself when
    it starts). Nothing to do when compilation is off."""
    root = solver_cache.cache_dir()
    if root is None:
        return 0
    stamp = root / f"scenario-{solver_cache.key_of(Path(scenario_path).read_text(encoding='utf-8'))}.json"
    with contextlib.suppress(OSError, ValueError):
        libs = json.loads(stamp.read_text())
        if libs and all(solver_cache.valid(root / name) for name in libs):
            return 0
    sc = read_scenario_arg(scenario_path)
    ids = list(sc.vehicle_ids)
    n = max(1, min(jobs or os.cpu_count() or 1, len(ids)))
    lists = [root / f".used-{os.getpid()}-{w}" for w in range(n)]
    pids = []
    for w in range(n):
        pid = os.fork()
        if pid == 0:  # a worker: build, keep nothing, never return
            code = 0
            try:
                os.dup2(2, 1)  # the fork server's stdout is its protocol: nothing of a worker's goes there
                solver_cache.forget_used()
                for vid in ids[w::n]:
                    VehicleCore(sc, vid)
                lists[w].write_text(json.dumps(solver_cache.libraries_used()))
                code = 2 if solver_cache.warned() else 0  # a warning: no stamp (the next run tries again)
            except BaseException:  # the vehicle reports it when it starts
                code = 1
            finally:
                with contextlib.suppress(Exception):
                    sys.stderr.flush()
                os._exit(code)
        pids.append(pid)
    failed = sum(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) != 0 for pid in pids)
    with contextlib.suppress(OSError, ValueError):
        used = sorted({name for p in lists for name in json.loads(p.read_text())})
        if not failed and used:
            tmp = stamp.with_name(f".{stamp.name}.{os.getpid()}")
            tmp.write_text(json.dumps(used) + "\n")
            os.replace(tmp, stamp)
    for p in lists:
        with contextlib.suppress(OSError):
            p.unlink()
    return failed
