"""The solvers of every vehicle of a scenario compiled before the vehicles start (``--no-compile``: none).

Where it sits: ``fleet run`` runs ``python -m vehicle.precompile SCENARIO_FILE`` (:func:`main`) with the resolved
scenario before it launches the fleet, so that a first run says what it compiles, with progress and how
long, on the user's terminal (a warm cache: a stamp read, nothing imported beyond this module); the
vehicle fork server (``fleet/run/forkserver.py --precompile``, the launcher's ``PRECOMPILE``) calls
:func:`precompile` with the run's scenario file before the world starts, so that N vehicles do not race to
compile and a cold cache cannot trip the world's start timeout (after ``fleet run`` it finds everything
built). Both build the vehicles' chains (``vehicle/core.py``), whose solvers land in the compiled-solver
cache (``vehicle/solvers/cache.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vehicle.solvers import cache as solver_cache


@dataclass(frozen=True)
class Precompiled:
    """What :func:`build` did: the libraries it compiled (file name, seconds of code generation and gcc),
    the number the scenario's solvers use, the wall time, the workers that failed, and whether the
    scenario's stamp showed every library present (nothing built)."""

    built: tuple[tuple[str, float], ...] = ()
    used: int = 0
    wall_s: float = 0.0
    failed: int = 0
    stamped: bool = False


def build(scenario_path: str, *, jobs: int | None = None,
          report: Callable[[str, int, int, str, float], None] | None = None) -> Precompiled:
    """Build every vehicle's solvers of a resolved scenario file once, so that the cache
    holds them before the vehicles start: ``jobs`` (default ``os.cpu_count()``) forked workers each construct
    the :class:`~vehicle.core.VehicleCore` of a share of the vehicles and exit; what they compile stays in the
    cache, nothing else of theirs is kept. ``report(vehicle, i, n, library, seconds)`` is called in a
    worker after each library it compiles (vehicle i of n). A stamp keyed by the file's text (with the CasADi
    version, compiler and flags) lists the libraries the scenario needed: when they are all still there and
    intact, nothing is built (a warm cache costs no second construction of every vehicle). A vehicle that
    cannot be built fails its worker (it says so itself when it starts). Nothing to do when compilation is
    off or no compiler works (the latter said once, on stderr)."""
    root = solver_cache.cache_dir()
    if root is None:
        return Precompiled()
    missing = solver_cache.compiler_missing()
    if missing is not None:
        solver_cache.warn_once(missing)
        return Precompiled()
    t0 = time.monotonic()
    stamp = root / f"scenario-{solver_cache.key_of(Path(scenario_path).read_text(encoding='utf-8'))}.json"
    with contextlib.suppress(OSError, ValueError):
        libs = json.loads(stamp.read_text())
        if libs and all(solver_cache.valid(root / name) for name in libs):
            return Precompiled(used=len(libs), stamped=True, wall_s=time.monotonic() - t0)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        solver_cache.warn_once(f"cache directory {root}: {exc.strerror}")
        return Precompiled()
    from fleet.bus.session import read_scenario_arg  # here: a warm stamp imports neither CasADi nor the vehicle
    from vehicle.core import VehicleCore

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
                    i = ids.index(vid) + 1
                    if report is not None:
                        solver_cache.set_reporter(lambda lib, s, vid=vid, i=i: report(vid, i, len(ids), lib, s))
                    VehicleCore(sc, vid)
                lists[w].write_text(json.dumps({"used": solver_cache.libraries_used(),
                                                "built": solver_cache.libraries_built()}))
                code = 2 if solver_cache.warned() else 0  # a warning: no stamp (the next run tries again)
            except BaseException:  # the vehicle reports it when it starts
                code = 1
            finally:
                with contextlib.suppress(Exception):
                    sys.stderr.flush()
                os._exit(code)
        pids.append(pid)
    failed = sum(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) != 0 for pid in pids)
    used: set[str] = set()
    built: list[tuple[str, float]] = []
    for p in lists:
        with contextlib.suppress(OSError, ValueError):
            got = json.loads(p.read_text())
            used.update(got["used"])
            built += [(name, float(s)) for name, s in got["built"]]
    with contextlib.suppress(OSError):
        if not failed and used:
            tmp = stamp.with_name(f".{stamp.name}.{os.getpid()}")
            tmp.write_text(json.dumps(sorted(used)) + "\n")
            os.replace(tmp, stamp)
    for p in lists:
        with contextlib.suppress(OSError):
            p.unlink()
    return Precompiled(built=tuple(built), used=len(used), wall_s=time.monotonic() - t0, failed=failed)


def precompile(scenario_path: str, jobs: int | None = None) -> int:
    """The fork server's precompile: :func:`build` for the run's scenario file; the number of workers that
    failed."""
    return build(scenario_path, jobs=jobs).failed


def main(argv: list[str] | None = None) -> int:
    """``python -m vehicle.precompile SCENARIO_FILE [-q]``: :func:`build` with one line on stderr per library
    compiled and one at the end saying how long the whole took and that later runs of these problems start
    at once; silent when nothing is built; ``-q``: no lines. Exit 1 if a worker failed."""
    ap = argparse.ArgumentParser(prog="python -m vehicle.precompile", description=main.__doc__.splitlines()[0])
    ap.add_argument("scenario", help="a resolved scenario file (fleet run writes the run's)")
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)

    def say(vid: str, i: int, n: int, lib: str, s: float) -> None:
        print(f"solvers: vehicle {i}/{n} ({vid}): compiled {lib.split('-')[0]} in {s:.1f} s", file=sys.stderr,
              flush=True)

    res = build(a.scenario, report=None if a.quiet else say)
    if res.built and not a.quiet:
        gcc = sum(s for _, s in res.built)
        print(f"solvers: {len(res.built)} compiled in {res.wall_s:.1f} s ({gcc:.1f} s of code generation and gcc; "
              f"cached in {solver_cache.cache_dir()}): later runs of these problems start at once", file=sys.stderr,
              flush=True)
    return 1 if res.failed else 0


if __name__ == "__main__":
    sys.exit(main())
